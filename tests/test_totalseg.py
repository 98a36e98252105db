"""Reading CTs and TotalSegmentator outputs: formats, label maps, refusals."""

import nibabel as nib
import numpy as np
import pytest

from xspine_data.anatomy import totalseg
from xspine_data.anatomy.levels import LABEL_MAPS
from xspine_data.errors import InputError


def test_label_table_extension_roundtrip(tmp_path, small_phantom):
    p = tmp_path / "seg.nii.gz"
    totalseg.write_multilabel(p, small_phantom.labels, small_phantom.affine)
    img = nib.load(str(p))
    assert img.header.extensions[0].get_code() == 0  # TotalSegmentator writes code 0
    table = totalseg.parse_label_table(img)
    assert table[31] == "vertebrae_L1" and table[30] == "vertebrae_L2" and table[79] == "spinal_cord"


def test_single_label_table_parses(tmp_path, small_phantom):
    labels = np.where(small_phantom.labels == 31, 31, 0).astype(np.uint8)
    p = tmp_path / "one.nii.gz"
    totalseg.write_multilabel(p, labels, small_phantom.affine)
    assert totalseg.parse_label_table(nib.load(str(p))) == {0: "background", 31: "vertebrae_L1"}


def _to_v1(labels):
    v1, v2 = LABEL_MAPS["v1"], LABEL_MAPS["v2"]
    lut = np.zeros(256, np.uint8)
    for lv in v1:
        lut[v2[lv]] = v1[lv]
    return lut[labels]


@pytest.mark.parametrize("how", ["manifest", "inferred"])
def test_v1_file_reads_as_v2(tmp_path, write_subject, small_phantom, how):
    ph = small_phantom
    ct_p, seg_p = write_subject("v1", ph.ct, _to_v1(ph.labels), ph.affine, with_table=False)
    ct = totalseg.load_volume(ct_p, "v1")
    seg = totalseg.read_segmentation(seg_p, ct, "v1", "v1" if how == "manifest" else "auto")
    assert seg.label_map == "v1" and seg.map_source.startswith(how)
    expected = np.where(ph.labels == 79, 0, ph.labels)  # v1 has no spinal cord class
    np.testing.assert_array_equal(seg.labels, expected)


def test_v2_without_table_is_inferred(tmp_path, write_subject, small_phantom):
    ph = small_phantom
    ct_p, seg_p = write_subject("v2", ph.ct, ph.labels, ph.affine, with_table=False)
    seg = totalseg.read_segmentation(seg_p, totalseg.load_volume(ct_p, "v2"), "v2")
    assert seg.label_map == "v2" and "inferred" in seg.map_source
    np.testing.assert_array_equal(seg.labels, ph.labels)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist") as e:
        totalseg.load_volume(tmp_path / "nope.nii.gz", "s1")
    assert "s1" in str(e.value) and "nope.nii.gz" in str(e.value)


def test_truncated_gzip(tmp_path, small_phantom):
    p = tmp_path / "ct.nii.gz"
    totalseg.write_ct(p, small_phantom.ct, small_phantom.affine)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated or corrupt") as e:
        totalseg.load_volume(p, "s1")
    assert "\n" not in str(e.value)


def test_four_d_image_refused(tmp_path):
    p = tmp_path / "4d.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 2), np.int16), np.eye(4)), str(p))
    with pytest.raises(InputError, match="3-D"):
        totalseg.load_volume(p, "s1")


def test_trailing_singleton_dimension_accepted(tmp_path):
    p = tmp_path / "t.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 1), np.int16), np.eye(4)), str(p))
    assert totalseg.load_volume(p, "s1").data.shape == (4, 4, 4)


def test_nan_voxels_refused(tmp_path):
    p = tmp_path / "nan.nii.gz"
    data = np.zeros((4, 4, 4), np.float32)
    data[1, 2, 3] = np.nan
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(p))
    with pytest.raises(InputError, match="1 NaN"):
        totalseg.load_volume(p, "s1")


def test_grid_and_affine_mismatch_refused(tmp_path, write_subject, small_phantom):
    ph = small_phantom
    shifted = ph.affine.copy()
    shifted[0, 3] += 0.5
    ct_p, seg_p = write_subject("aff", ph.ct, ph.labels, ph.affine, seg_affine=shifted)
    ct = totalseg.load_volume(ct_p, "aff")
    with pytest.raises(InputError, match="affine"):
        totalseg.read_segmentation(seg_p, ct, "aff")
    ct_p, seg_p = write_subject("grid", ph.ct, ph.labels[:-1], ph.affine)
    with pytest.raises(InputError, match="grid"):
        totalseg.read_segmentation(seg_p, totalseg.load_volume(ct_p, "grid"), "grid")


def test_empty_folder_refused(tmp_path, small_phantom):
    ct_p = tmp_path / "ct.nii.gz"
    totalseg.write_ct(ct_p, small_phantom.ct, small_phantom.affine)
    (tmp_path / "segmentations").mkdir()
    with pytest.raises(InputError, match="vertebrae_"):
        totalseg.read_segmentation(tmp_path / "segmentations", totalseg.load_volume(ct_p, "s"), "s")


def test_v1_label_table_is_recognised_and_overrides_the_manifest(tmp_path, small_phantom):
    ph = small_phantom
    v1 = _to_v1(ph.labels)
    p = tmp_path / "seg.nii.gz"
    img = nib.Nifti1Image(v1, ph.affine)
    img.header.extensions.append(totalseg.label_table_extension({22: "vertebrae_L1", 21: "vertebrae_L2"}))
    nib.save(img, str(p))
    ct_p = tmp_path / "ct.nii.gz"
    totalseg.write_ct(ct_p, ph.ct, ph.affine)
    seg = totalseg.read_segmentation(p, totalseg.load_volume(ct_p, "s"), "s", label_map="v2")
    assert seg.label_map == "v1" and "overrides the manifest's v2" in seg.map_source
    np.testing.assert_array_equal(seg.labels, np.where(ph.labels == 79, 0, ph.labels))


def test_label_table_key_out_of_range_is_refused(tmp_path, small_phantom):
    ph = small_phantom
    p = tmp_path / "seg.nii.gz"
    img = nib.Nifti1Image(ph.labels, ph.affine)
    img.header.extensions.append(totalseg.label_table_extension({300: "vertebrae_L1"}))
    nib.save(img, str(p))
    ct_p = tmp_path / "ct.nii.gz"
    totalseg.write_ct(ct_p, ph.ct, ph.affine)
    with pytest.raises(InputError, match="0-255") as e:
        totalseg.read_segmentation(p, totalseg.load_volume(ct_p, "s"), "s")
    assert str(p) in str(e.value)
