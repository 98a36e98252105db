"""Geometry of planning against analytic cases: clearance, breach, isthmus, SSM fit, markups."""

import json

import numpy as np
import pytest
import trimesh
from skimage import measure

from xspine_data.anatomy.markups import read_trajectories, write_trajectories
from xspine_data.errors import InputError
from xspine_data.geometry.corridor import BoneSurface, CorridorRules, candidate_bundle, evaluate_exact, evaluate_fast
from xspine_data.geometry.pedicle import find_isthmus
from xspine_data.geometry.ssm import AtlasShape, apply, build_ssm, fit_ssm, kabsch
from xspine_data.geometry.voxels import cylinder_outside_mask


def _rod(radius=5.0, height=60.0, spacing=0.5):
    """A closed cylinder along z centred at the origin (the 'bone'), meshed by
    marching cubes of its signed distance, as vertebra meshes are."""
    g = np.arange(-radius - 2, radius + 2 + 1e-9, spacing)
    gz = np.arange(-height / 2 - 2, height / 2 + 2 + 1e-9, spacing)
    x, y, z = np.meshgrid(g, g, gz, indexing="ij")
    sdf = np.maximum(np.hypot(x, y) - radius, np.abs(z) - height / 2)
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(spacing,) * 3)
    mesh = trimesh.Trimesh(v + [g[0], g[0], gz[0]], f)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def test_clearance_matches_the_analytic_distance():
    rod = BoneSurface(*(lambda m: (m.vertices, m.faces))(_rod()))
    rng = np.random.default_rng(0)
    r = rng.uniform(0, 4.5, 200)
    phi = rng.uniform(0, 2 * np.pi, 200)
    z = rng.uniform(-20, 20, 200)
    pts = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    truth = np.minimum(5.0 - r, 30.0 - np.abs(z))  # inside: distance to the mantle or the caps
    exact = rod.clearance_exact(pts)
    # chords of a 0.5 mm mesh lie within e^2 / (8 R) = 0.006 mm of the true mantle
    assert np.allclose(exact, truth, atol=0.02)
    fast = rod.clearance_fast(pts)
    assert np.all(fast >= exact - 1e-9) and np.all(fast - exact < 0.25)  # nearest vertex: a tight upper bound
    outside = np.array([[7.0, 0, 0], [0, 0, 33.0]])
    assert np.allclose(rod.clearance_exact(outside), [-2.0, -3.0], atol=0.02)
    assert np.all(rod.clearance_fast(outside) < 0)


def test_cylinder_breach_is_exact_at_the_wall():
    m = _rod()
    rod = BoneSurface(m.vertices, m.faces)
    a, b = np.array([0.0, 0.0, -20.0]), np.array([0.0, 0.0, 20.0])
    off = lambda dx: (a + [dx, 0, 0], b + [dx, 0, 0])  # noqa: E731
    assert not rod.cylinder_hits(*off(0.0), 1.0)
    assert not rod.cylinder_hits(*off(3.9), 1.0)  # 0.1 mm short of the wall
    assert rod.cylinder_hits(*off(4.1), 1.0)  # 0.1 mm through it
    assert rod.cylinder_hits(np.array([0.0, 0, 25.0]), np.array([0.0, 0, 31.0]), 1.0)  # through the cap


def test_corridor_through_a_rod_along_its_axis():
    """A line entering the rod's end cap: entry on the cap, full clearance once docked."""
    m = _rod(radius=4.0, height=60.0)
    rod = BoneSurface(m.vertices, m.faces)
    rules = CorridorRules(step_mm=0.25)
    entry0, d = np.array([0.0, 0.0, 30.0]), np.array([0.0, 0.0, -1.0])
    pts, dirs, offs, _ = candidate_bundle(entry0, d, 2.0, 0.5, 0.0, 1.0)
    assert np.allclose(pts[0], entry0) and len(pts) == len(offs)
    entry_s, dock_s, mean, mn, score, reason = evaluate_fast(rod, pts, dirs, 0.0, 40.0, rules)
    assert np.array_equal(score, mean)  # uncapped: the plain mean
    assert reason[0] == 0 and abs(entry_s[0]) <= 0.25 and dock_s[0] == pytest.approx(1.0, abs=0.3)
    c = evaluate_exact(rod, pts[0], dirs[0], 0.0, 40.0, rules)
    assert not c.breach and c.reason == "" and c.depth_in_mm == pytest.approx(1.0, abs=0.26)
    # along the axis, clearance = the distance to the nearer of mantle (4 mm) and cap
    depth = np.arange(c.depth_in_mm, 40.0 + 1e-9, 0.25)
    assert c.mean_wall_mm == pytest.approx(np.minimum(4.0, depth).mean(), abs=0.02)  # chord sag of the mesh
    # the best-ranked candidate is the centred one: every offset loses wall distance
    assert np.all(reason == 0) and int(np.argmax(mean)) == 0
    r = np.hypot(offs[:, 0], offs[:, 1])
    assert np.all(np.diff(mean[np.argsort(r)]) <= 1e-6 + 0.02)


def test_offsets_that_bring_the_cannula_within_its_radius_of_the_wall_are_rejected():
    m = _rod(radius=2.2, height=60.0)
    rod = BoneSurface(m.vertices, m.faces)
    pts, dirs, offs, _ = candidate_bundle(np.array([0.0, 0.0, 30.0]), np.array([0.0, 0.0, -1.0]), 2.0, 0.25, 0.0, 1.0)
    *_, reason = evaluate_fast(rod, pts, dirs, 0.0, 40.0, CorridorRules(step_mm=0.25))
    r = np.hypot(offs[:, 0], offs[:, 1])
    assert np.all(reason[r < 1.1] == 0) and np.all(reason[r > 1.3] != 0)


def _slabs_mesh(gap_mm, spacing=0.5):
    """Two bars along z: a 2 mm plate (z 36..38) and, ``gap_mm`` below it, a long body."""
    g = np.arange(-8, 8 + 1e-9, spacing)
    gz = np.arange(-2, 42 + 1e-9, spacing)
    x, y, z = np.meshgrid(g, g, gz, indexing="ij")
    side = np.maximum(np.abs(x), np.abs(y)) - 5.0
    plate = np.maximum(side, np.abs(z - 37.0) - 1.0)
    body = np.maximum(side, np.abs(z - (18.0 - gap_mm / 2)) - (18.0 - gap_mm / 2))
    v, f, _, _ = measure.marching_cubes(np.minimum(plate, body), 0.0, spacing=(spacing,) * 3)
    mesh = trimesh.Trimesh(v + [g[0], g[0], gz[0]], f)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def test_a_line_that_crosses_bone_leaves_and_reenters_is_rejected():
    m = _slabs_mesh(gap_mm=3.0)
    s = BoneSurface(m.vertices, m.faces)
    rules = CorridorRules(step_mm=0.25)
    p, d = np.array([[0.0, 0.0, 38.0]]), np.array([[0.0, 0.0, -1.0]])  # propagated entry on the plate
    *_, reason = evaluate_fast(s, p, d, 0.0, 30.0, rules)
    assert reason[0] == 6
    # entering the body directly (the plate far behind, outside the search window) is fine
    *_, reason = evaluate_fast(s, p - [0, 0, 5.0], d, 0.0, 25.0, CorridorRules(step_mm=0.25, max_entry_shift_mm=2.0))
    assert reason[0] == 0


def test_each_rejection_reason_is_reported():
    m = _rod(radius=4.0, height=60.0)
    s = BoneSurface(m.vertices, m.faces)
    down = np.array([[0.0, 0.0, -1.0]])
    # target beyond the far cap
    assert evaluate_fast(s, np.array([[0.0, 0.0, 30.0]]), down, 0.0, 70.0, CorridorRules())[-1][0] == 1
    # reference entry 10 mm deep inside: the surface is 10 mm from where it should be
    assert evaluate_fast(s, np.array([[0.0, 0.0, 20.0]]), down, 0.0, 30.0, CorridorRules())[-1][0] == 2
    # grazing along the mantle, 3.5 mm off the axis: never 1 mm inside
    assert evaluate_fast(s, np.array([[3.5, 0.0, 30.0]]), down, 0.0, 30.0, CorridorRules())[-1][0] == 3
    # a wall requirement above what the rod offers
    assert (
        evaluate_fast(s, np.array([[0.0, 0.0, 30.0]]), down, 0.0, 30.0, CorridorRules(min_mean_wall_mm=4.5))[-1][0] == 4
    )
    c = evaluate_exact(s, np.array([3.5, 0.0, 30.0]), down[0], 0.0, 30.0, CorridorRules())
    assert c.reason.startswith("cannula not fully in the bone")


def _hourglass_mesh(spacing=0.25):
    """A bar along y whose circular section has radius 3 + 0.02 y^2 (narrowest, 6 mm wide, at y = 0)."""
    g = np.arange(-12, 12 + spacing / 2, spacing)
    gy = np.arange(-20, 20 + spacing / 2, spacing)
    x, y, z = np.meshgrid(g, gy, g, indexing="ij")
    sdf = np.hypot(x, z) - (3.0 + 0.02 * y**2)
    sdf = np.maximum(sdf, np.abs(y) - 18.0)
    v, f, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(spacing,) * 3)
    v += [g[0], gy[0], g[0]]
    mesh = trimesh.Trimesh(v, f[:, ::-1])
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def test_isthmus_of_an_hourglass():
    mesh = _hourglass_mesh()
    entry, d = np.array([0.0, -18.0, 0.0]), np.array([0.0, 1.0, 0.0])
    ist = find_isthmus(
        mesh, entry, d, 36.0, superior=np.array([0.0, 0.0, 1.0]), start_mm=2.0, stop_share=0.9, step_mm=0.5
    )
    assert ist is not None
    assert ist.depth_mm == pytest.approx(18.0, abs=0.6)  # at y = 0
    assert ist.width_mm == pytest.approx(6.0, abs=0.05) and ist.height_mm == pytest.approx(6.0, abs=0.05)
    assert ist.area_mm2 == pytest.approx(np.pi * 9.0, rel=0.01)
    assert np.allclose(ist.centre, 0.0, atol=0.3) and abs(ist.across @ [1.0, 0.0, 0.0]) > 0.999


def _ellipsoid(a, b, c):
    m = trimesh.creation.icosphere(subdivisions=4)
    m.vertices = m.vertices * [a, b, c]
    return m


def _marks(a, b, c):
    """Four landmarks defined by the semi-axes (two on the surface, two inside)."""
    return np.array([[-a, 0.0, 0.0], [0.0, b / 2, 0.0], [a, 0.0, 0.0], [0.0, 0.0, c / 2]])


def _ellipsoid_model():
    """A shape model of six seeded ellipsoids (semi-axes 17-23, 10-13 and 6-8 mm) with ``_marks``."""
    rng = np.random.default_rng(2)
    members = []
    for i in range(6):
        a, b, c = rng.uniform(17, 23), rng.uniform(10, 13), rng.uniform(6, 8)
        m = _ellipsoid(a, b, c)
        members.append(AtlasShape(f"e{i}", m.vertices, m.faces, _marks(a, b, c)))
    return build_ssm("L1", members, template_spacing_mm=2.0, variance_kept=0.99)


def test_kabsch_recovers_a_known_pose():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = q, [3.0, -2.0, 1.0]
    assert np.allclose(kabsch(src, apply(pose, src)), pose, atol=1e-10)


def test_ssm_of_ellipsoids_predicts_the_landmarks_of_a_new_one():
    model = _ellipsoid_model()
    assert 2 <= len(model.stdev) <= 5 and model.registration_rmse.max() < 0.3
    # a new ellipsoid, rotated 12 deg about z and shifted
    a, b, c = 21.0, 11.2, 7.3
    m = _ellipsoid(a, b, c)
    ang = np.deg2rad(12.0)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]]
    pose[:3, 3] = [40.0, -25.0, 310.0]
    fit = fit_ssm(model, apply(pose, m.vertices), m.faces, residual_sigma_mm=0.0)
    assert fit.rmse_mm < 0.3
    err = np.linalg.norm(fit.landmarks - apply(pose, _marks(a, b, c)), axis=1)
    assert err.max() < 0.6, err


def test_dense_voxel_check_sees_a_cylinder_leave_a_box_mask():
    mask = np.zeros((40, 40, 40), bool)
    mask[10:30, 10:30, 5:35] = True  # 1 mm voxels: the 0.5 level of the trilinear field is at x = 9.5 and 29.5
    aff = np.eye(4)
    inside = cylinder_outside_mask(mask, aff, np.array([20.0, 20.0, 8.0]), np.array([20.0, 20.0, 30.0]), 1.0)
    through = cylinder_outside_mask(mask, aff, np.array([29.0, 20.0, 8.0]), np.array([29.0, 20.0, 30.0]), 1.0)
    assert inside == 0.0 and 0.2 < through < 0.7


def test_slicer_markups_round_trip_lines_and_points(tmp_path):
    traj = {
        "left": (np.array([-20.0, -40.0, 5.0]), np.array([-10.0, 5.0, 0.0])),
        "right": (np.array([20.0, -40.0, 5.0]), np.array([10.0, 5.0, 0.0])),
    }
    write_trajectories(tmp_path / "lines.mrk.json", traj, system="LPS")
    raw = json.loads((tmp_path / "lines.mrk.json").read_text())
    assert raw["markups"][0]["controlPoints"][0]["position"] == [20.0, 40.0, 5.0]  # stored in LPS
    back = read_trajectories(tmp_path / "lines.mrk.json")
    for side in traj:
        assert np.allclose(back[side][0], traj[side][0]) and np.allclose(back[side][1], traj[side][1])
    points = {
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": "RAS",
                "controlPoints": [
                    {"label": "Left entry", "position": [-20.0, -40.0, 5.0]},
                    {"label": "left-target", "position": [-10.0, 5.0, 0.0]},
                ],
            }
        ]
    }
    (tmp_path / "pts.mrk.json").write_text(json.dumps(points))
    back = read_trajectories(tmp_path / "pts.mrk.json")
    assert list(back) == ["left"] and np.allclose(back["left"][1], [-10.0, 5.0, 0.0])


@pytest.mark.parametrize(
    "doc, match",
    [
        (
            {"markups": [{"type": "Fiducial", "controlPoints": [{"label": "left_entry", "position": [0, 0, 0]}]}]},
            "no target",
        ),
        ({"markups": [{"type": "Line", "name": "middle", "controlPoints": []}]}, "named left or right"),
        ({"markups": [{"type": "Fiducial", "coordinateUnits": "um", "controlPoints": []}]}, "coordinateUnits mm"),
        (
            {"markups": [{"type": "Fiducial", "controlPoints": [{"label": "tip", "position": [0, 0, 0]}]}]},
            "point labels",
        ),
        ({"nodes": []}, "markups"),
    ],
)
def test_bad_markups_are_one_line_errors_naming_the_file(tmp_path, doc, match):
    p = tmp_path / "bad.mrk.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match) as e:
        read_trajectories(p, subject="case01")
    assert "bad.mrk.json" in str(e.value) and "case01" in str(e.value) and "\n" not in str(e.value)


def test_a_target_past_the_far_cortex_is_drawn_back_to_the_wall_clearance():
    """Along a rod's axis the clearance at depth s from its bottom face is min(s, 60 - s, 5) mm."""
    from xspine_data.planning import target_depth

    rod = BoneSurface(*(lambda m: (m.vertices, m.faces))(_rod()))
    entry, d = np.array([0.0, 0.0, -30.0]), np.array([0.0, 0.0, 1.0])
    assert target_depth(rod, entry, d, 65.0, 3.0, 0.5) in (56.5, 57.0)  # 60 - 3, on the 0.5 mm steps
    assert target_depth(rod, entry, d, 58.5, 3.0, 0.5) in (56.5, 57.0)  # in the bone but within 3 mm of it
    assert target_depth(rod, entry, d, 40.0, 3.0, 0.5) == 40.0  # 5 mm of bone round it: kept
    assert target_depth(rod, entry, d, 65.0, 0.0, 0.5) == 65.0  # the rule off
    assert target_depth(rod, entry, d, 65.0, 6.0, 0.5) == 65.0  # no point has 6 mm: nothing to draw back to


def test_field_of_view_is_the_image_box_less_a_voxel():
    from xspine_data.geometry.ssm import FieldOfView

    affine = np.diag([2.0, 2.0, 3.0, 1.0])
    affine[:3, 3] = [10.0, 0.0, -30.0]
    fov = FieldOfView(affine, (11, 11, 21))  # world x 10..30, y 0..20, z -30..30
    pts = np.array([[20.0, 10.0, 0.0], [12.5, 10.0, 0.0], [11.5, 10.0, 0.0], [20.0, 10.0, 26.9], [20.0, 10.0, 27.5]])
    assert fov.inside(pts).tolist() == [True, True, False, True, False]


def test_a_vertebra_cut_by_the_image_edge_is_fitted_on_what_was_scanned():
    """An ellipsoid scanned only up to z = 2.5 mm: its mesh has a flat cap there. Fitted on the
    scanned part, the model's surface error is what a whole one gets; compared everywhere (the
    cap against the model's dome above it), it is several times more."""
    from xspine_data.geometry.ssm import FieldOfView

    model = _ellipsoid_model()
    a, b, c, h = 21.0, 11.2, 7.3, 0.5
    x, y, z = np.arange(-24, 24.01, h), np.arange(-14, 14.01, h), np.arange(-10, 2.51, h)  # the image ends at 2.5
    gx, gy, gz = np.meshgrid(x, y, z, indexing="ij")
    mask = (gx / a) ** 2 + (gy / b) ** 2 + (gz / c) ** 2 <= 1.0
    v, f, _, _ = measure.marching_cubes(np.pad(mask, 1).astype(np.float32), 0.5, spacing=(h,) * 3)
    cut = trimesh.Trimesh(v - h + [x[0], y[0], z[0]], f)
    if cut.volume < 0:
        cut.invert()
    affine = np.diag([h, h, h, 1.0])
    affine[:3, 3] = [x[0], y[0], z[0]]
    seen = FieldOfView(affine, mask.shape)
    on_scan = fit_ssm(model, cut.vertices, cut.faces, residual_sigma_mm=0.0, seen=seen)
    blind = fit_ssm(model, cut.vertices, cut.faces, residual_sigma_mm=0.0)
    assert on_scan.rmse_mm < 0.4 and blind.rmse_mm > 2 * on_scan.rmse_mm, (on_scan.rmse_mm, blind.rmse_mm)
    err = np.linalg.norm(on_scan.landmarks - _marks(a, b, c), axis=1)
    assert err[:3].max() < 1.0, err  # the fourth lies in the part that was not scanned
