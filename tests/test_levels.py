"""Label maps and level parsing against TotalSegmentator's published ids."""

import pytest

from xspine_data.anatomy.levels import LABEL_MAPS, level_from_structure, parse_levels
from xspine_data.errors import ConfigError


@pytest.mark.parametrize(
    "level,v2,v1",
    [("L5", 27, 18), ("L1", 31, 22), ("T12", 32, 23), ("T1", 43, 34), ("C7", 44, 35), ("C1", 50, 41)],
)
def test_label_ids_match_totalsegmentator(level, v2, v1):
    assert LABEL_MAPS["v2"][level] == v2
    assert LABEL_MAPS["v1"][level] == v1


def test_v2_has_s1_and_v1_does_not():
    assert LABEL_MAPS["v2"]["S1"] == 26
    assert "S1" not in LABEL_MAPS["v1"]


def test_maps_are_one_to_one():
    for ids in LABEL_MAPS.values():
        assert len(set(ids.values())) == len(ids)


def test_parse_levels_ranges_and_lists():
    assert parse_levels("T11-L2") == ("T11", "T12", "L1", "L2")
    assert parse_levels("L1,T4,T5") == ("T4", "T5", "L1")
    assert len(parse_levels("T1-L5")) == 17


@pytest.mark.parametrize("bad", ["L2-T11", "C5-T2", "X9", "", "T1-T2-T3", "L6"])
def test_parse_levels_refuses(bad):
    with pytest.raises(ConfigError):
        parse_levels(bad)


def test_structure_names():
    assert level_from_structure("vertebrae_L1") == "L1"
    assert level_from_structure("vertebrae_T12") == "T12"
    assert level_from_structure("spinal_cord") is None
    assert level_from_structure("vertebrae_L9") is None
