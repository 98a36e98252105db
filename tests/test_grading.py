"""Gertzbein-Robbins grading against hand-built meshes with known breaches, and on planned phantoms."""

import numpy as np
import pytest
import trimesh

from xspine_data.geometry.corridor import BoneSurface
from xspine_data.motion import frame
from xspine_model.evaluation.grading import grade, grade_of

BOX = BoneSurface(*(lambda m: (m.vertices, m.faces))(trimesh.creation.box(extents=[20.0, 40.0, 20.0])))
EYE = np.eye(4)


def _pose(x0, tip_y=5.0, z0=0.0, axis=(0.0, 1.0, 0.0)):
    return frame(np.array([x0, tip_y, z0]), np.array(axis), np.array([1.0, 0.0, 0.0]))


@pytest.mark.parametrize("b, expected", [(0.0, "A"), (0.5, "B"), (1.5, "B"), (3.0, "C"), (5.0, "D"), (7.0, "E")])
def test_a_cylinder_leaving_a_box_breaches_by_the_known_depth(b, expected):
    """The 2 mm cylinder enters the box's -y face at its centre and runs, tilted, towards
    the +x wall; its tip axis point sits 1 - b mm inside (b > 1: b - 1 outside) that wall,
    so the cylinder reaches exactly b mm through it (b = 0: a straight, central path)."""
    entry = np.array([0.0, -20.0, 0.0])
    tip = np.array([10.0 - 1.0 + b if b > 0 else 0.0, 5.0, 0.0])
    r = grade(BOX, frame(tip, tip - entry, np.array([1.0, 0.0, 0.0])), "left", EYE, entry, tip)
    assert r.inserted and r.grade == expected
    assert r.breach_mm == pytest.approx(b, abs=0.01)
    assert r.direction == ("" if b == 0 else "medial")  # +x is medial for a left pedicle
    assert r.acceptable == (expected in "AB")
    assert r.entry_mm == pytest.approx(0.0, abs=0.01) and r.angle_deg == pytest.approx(0.0, abs=1e-6)
    assert r.depth_mm == pytest.approx(np.linalg.norm(tip - entry), abs=0.01)


def test_directions_sides_and_reference_offsets():
    entry = np.array([0.0, -20.0, 0.0])
    tip = np.array([10.0 - 1.0 + 3.0, 5.0, 0.0])
    r = grade(BOX, frame(tip, tip - entry, np.array([1.0, 0.0, 0.0])), "right", EYE, entry + [0.0, 0.0, 4.0], tip)
    assert r.direction == "lateral" and r.entry_mm == pytest.approx(4.0, abs=0.01)  # +x is lateral for a right pedicle
    low = np.array([0.0, 5.0, -(10.0 - 1.0 + 2.5)])
    r = grade(BOX, frame(low, low - entry, np.array([1.0, 0.0, 0.0])), "left", EYE, entry, low)
    assert r.direction == "inferior" and r.grade == "C"
    through = grade(BOX, _pose(0.0, tip_y=26.0), "left", EYE, np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0]))
    assert (
        through.direction == "anterior" and through.grade == "E" and through.breach_mm == pytest.approx(7.0, abs=0.01)
    )  # 6 mm out of the far wall
    tilted = grade(
        BOX,
        _pose(0.0, axis=(np.sin(0.1), np.cos(0.1), 0.0)),
        "left",
        EYE,
        np.array([0.0, -20.0, 0.0]),
        np.array([0.0, 5.0, 0.0]),
    )
    assert tilted.angle_deg == pytest.approx(np.rad2deg(0.1), abs=1e-6)


def test_boundaries_are_half_open_and_a_cannula_outside_is_not_inserted():
    assert [grade_of(v) for v in (0.0, 0.0999, 0.1, 1.999, 2.0, 3.999, 4.0, 5.999, 6.0, 50.0)] == list("AABBCCDDEE")
    outside = grade(BOX, _pose(0.0, tip_y=-25.0), "left", EYE, np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0]))
    assert not outside.inserted and outside.grade == "E" and not outside.acceptable
    shallow = grade(BOX, _pose(0.0, tip_y=-18.0), "left", EYE, np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0]))
    assert not shallow.inserted and shallow.depth_mm == pytest.approx(2.0, abs=0.01)  # docked not yet reached


@pytest.mark.parametrize(
    "tip_y, complete",
    [(-5.0, False), (-0.5, False), (0.5, True), (5.0, True), (9.5, True), (10.5, False), (15.0, False)],
)
def test_complete_only_at_the_planned_depth(tip_y, complete):
    """The plan enters the box's -y face at y = -20 and ends at y = 5 (25 mm); a straight, central cannula
    graded A whatever its depth. It is complete only with its tip within 5 mm of y = 5: one that stops
    10 mm early in the bone, or runs 10 mm past its target while its tip stays in bone, is not."""
    entry, target = np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0])
    r = grade(BOX, _pose(0.0, tip_y=tip_y), "left", EYE, entry, target)
    assert r.grade == "A" and r.acceptable and r.inserted
    assert r.depth_error_mm == pytest.approx(tip_y - 5.0, abs=1e-9)  # along the planned axis
    assert r.target_mm == pytest.approx(abs(tip_y - 5.0), abs=1e-9)
    assert r.complete == complete


def test_target_distance_counts_the_sideways_offset_and_an_uninserted_cannula_is_never_complete():
    entry, target = np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0])
    r = grade(BOX, _pose(1.5, tip_y=3.0), "left", EYE, entry, target)  # 1.5 mm aside, 2 mm short
    assert r.target_mm == pytest.approx(2.5) and r.depth_error_mm == pytest.approx(-2.0) and r.complete
    outside = grade(BOX, _pose(0.0, tip_y=-25.0), "left", EYE, entry, target)
    assert not outside.inserted and not outside.complete and outside.depth_error_mm == pytest.approx(-30.0)
    breached = grade(BOX, _pose(0.0, tip_y=26.0), "left", EYE, entry, np.array([0.0, 24.0, 0.0]))
    assert breached.grade == "E" and not breached.complete  # at its planned depth, but out of the far wall


def test_a_path_outside_the_isthmus_is_extra_pedicular():
    square = np.array([[-3.0, -10.0, -3.0], [3.0, -10.0, -3.0], [3.0, -10.0, 3.0], [-3.0, -10.0, 3.0]])
    isthmus = (square, np.array([0.0, -10.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    ref = (np.array([0.0, -20.0, 0.0]), np.array([0.0, 5.0, 0.0]))
    assert grade(BOX, _pose(1.0), "left", EYE, *ref, isthmus=isthmus).grade == "A"
    r = grade(BOX, _pose(4.0), "left", EYE, *ref, isthmus=isthmus)
    assert r.breach_mm == 0.0 and r.extra_pedicular and r.grade == "E"


def test_planned_phantom_trajectories_grade_a(tiny_store):
    """Every accepted plan of the tiny phantoms, cannula at its target along its axis: grade A, on the plan."""
    from xspine_data.store import Store

    st = Store(tiny_store)
    rows = [r for r in st.read_table("trajectories").to_pylist() if r["accepted"]]
    assert len(rows) >= 6
    for r in rows:
        g = st.open_object("import", r["import_key"])
        surface = BoneSurface(
            np.asarray(g[f"meshes/{r['level']}/vertices"][...]), np.asarray(g[f"meshes/{r['level']}/faces"][...])
        )
        plan = st.open_object("plan", r["key"])
        vpose = np.asarray(plan["pose"][...])
        entry, target = np.array(r["entry_mm"]), np.array(r["target_mm"])
        outline = np.asarray(plan[f"isthmus/{r['side']}"][...]) if r["isthmus_found"] else None
        isthmus = (
            (outline, np.array(r["isthmus_centre_mm"]), np.array(r["isthmus_normal"])) if outline is not None else None
        )
        res = grade(
            surface, frame(target, target - entry, vpose[:3, 0]), r["side"], vpose, entry, target, isthmus=isthmus
        )
        assert res.grade == "A", (r["trajectory"], res)
        assert res.entry_mm < 0.3 and res.angle_deg < 1e-4 and not res.extra_pedicular


def test_a_path_beside_the_pedicle_into_the_body_is_extra_pedicular():
    """A 'pedicle' box in front of a 'body' box: a cannula passing beside the pedicle and
    entering bone only at the body crosses the isthmus plane outside its outline: E, even
    though the body holds it without breach."""
    body = trimesh.creation.box(extents=[20.0, 20.0, 20.0])
    ped = trimesh.creation.box(extents=[6.0, 14.0, 6.0])
    ped.apply_translation([0.0, -18.0, 0.0])  # y from -25 to -11, clear of the body's face at -10
    surface = BoneSurface(*(lambda m: (m.vertices, m.faces))(trimesh.util.concatenate([body, ped])))
    square = np.array([[-3.0, -13.0, -3.0], [3.0, -13.0, -3.0], [3.0, -13.0, 3.0], [-3.0, -13.0, 3.0]])
    isthmus = (square, np.array([0.0, -13.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    beside = grade(
        surface,
        _pose(4.5, tip_y=5.0),
        "left",
        EYE,
        np.array([4.5, -10.0, 0.0]),
        np.array([4.5, 5.0, 0.0]),
        isthmus=isthmus,
    )
    assert beside.inserted and beside.breach_mm == 0.0 and beside.extra_pedicular and beside.grade == "E"
    through = grade(
        surface,
        _pose(0.0, tip_y=5.0),
        "left",
        EYE,
        np.array([0.0, -25.0, 0.0]),
        np.array([0.0, 5.0, 0.0]),
        isthmus=isthmus,
    )
    assert not through.extra_pedicular


def test_a_cannula_whose_axis_never_enters_the_bone_is_not_inserted():
    """Lying along the outside of the cortex (axis 0.5 mm out, the wall grazing the bone): not inserted, E."""
    r = grade(BOX, _pose(10.5), "left", EYE, np.array([10.0, -20.0, 0.0]), np.array([10.0, 5.0, 0.0]))
    assert not r.inserted and r.grade == "E" and not r.acceptable


def test_in_out_in_is_graded_by_how_far_the_cannula_leaves_the_bone():
    """A thin plate (a stray process) 4 mm in front of the box: the axis enters the plate first,
    leaves it across the gap and re-enters the box. Across the gap the cylinder is outside the
    bone; the breach is its greatest distance there: 2 mm (mid gap) + 1 mm radius = 3 mm, C."""
    plate = trimesh.creation.box(extents=[20.0, 4.0, 20.0])
    plate.apply_translation([0.0, -26.0, 0.0])  # y in [-28, -24]; the box's face is at -20
    both = trimesh.util.concatenate([plate, trimesh.creation.box(extents=[20.0, 40.0, 20.0])])
    r = grade(
        BoneSurface(both.vertices, both.faces),
        _pose(0.0),
        "left",
        EYE,
        np.array([0.0, -20.0, 0.0]),
        np.array([0.0, 5.0, 0.0]),
    )
    assert r.inserted and r.entry_mm == pytest.approx(8.0, abs=0.01)  # entered at the plate's face, y = -28
    assert r.breach_mm == pytest.approx(3.0, abs=0.05) and r.grade == "C"
