"""Tests that can fail: break the code each rewritten test guards, one deliberate mutation at a time,
run the tests that guard it, and record whether they fail (they must). The code is restored after each.

    python benchmarks/bench_mutants.py [--out benchmarks/out/mutants.json] [--only SUBSTRING]

First every row is checked: its text must be in its file exactly once and its tests must exist
(a stale row is an error naming the row), and the guarding tests must pass on the unmutated tree.
Then each row: the mutation, the file, the tests run, pytest's exit status, whether it killed the
mutant (exit 1: a test failed; a collection error is not a kill) and pytest's last line; the count
and the runtime at the end. Exit 1 if a row is stale, a guard fails unmutated, or a mutation
survives (its tests pass on the broken copy).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (what is broken, file, the original text, the broken text, the tests that must fail)
MUTATIONS = [
    (
        "policy_views: the view's up turned over (the image shown upside down)",
        "xspine_model/xray/views.py",
        "up = -im.camera.world_to_camera[1, :3]",
        "up = im.camera.world_to_camera[1, :3]",
        "tests/test_xray.py::test_policy_views_against_an_independent_resampling",
    ),
    (
        "read_pixels: a DICOM's rows and columns swapped",
        "xspine_model/xray/images.py",
        "            a = ds.pixel_array.astype(np.float64)\n",
        "            a = ds.pixel_array.astype(np.float64).T\n",
        "tests/test_xray.py::test_run_xray_drives_an_image_reading_policy_to_a_bead_drawn_in_the_images",
    ),
    (
        "warp_into: the homography's rotations swapped",
        "xspine_model/xray/views.py",
        "H = real.K @ real.world_to_camera[:3, :3] @ view.world_to_camera[:3, :3].T",
        "H = real.K @ view.world_to_camera[:3, :3] @ real.world_to_camera[:3, :3].T",
        "tests/test_xray.py::test_policy_views_against_an_independent_resampling "
        "tests/test_xray.py::test_run_xray_drives_an_image_reading_policy_to_a_bead_drawn_in_the_images",
    ),
    (
        "the training loader silently skips augmentation",
        "xspine_model/datasets/windows.py",
        "augment_views(ep.images_at(t)[self.view_index], self.augment, self._augment_rng)",
        "augment_views(ep.images_at(t)[self.view_index], None, self._augment_rng)",
        "tests/test_augment.py::test_loaders_augment_deterministically_and_keep_the_windows",
    ),
    (
        "landmarks: view rejection never drops a view",
        "xspine_model/policies/landmarks/policy.py",
        "if tri.residual_px[worst] <= self.cfg.reject_px:",
        "if True:",
        "tests/test_landmarks.py::test_the_control_law_with_perfect_landmarks_grades_a",
    ),
    (
        "controller: a one-ray tip placed nearest the entry, not where the ray enters the other views",
        "xspine_model/policies/landmarks/controller.py",
        "        if not len(inside):\n            return source",
        "        if True:\n            return source",
        "tests/test_landmarks.py::test_the_controller_finds_a_tip_no_view_sees_or_one_sees_along_a_ray",
    ),
    (
        "controller: no probe while no view sees the tip",
        "xspine_model/policies/landmarks/controller.py",
        "self.tip is None and entry is not None and self.probed < self.cfg.probe_mm",
        "False",
        "tests/test_landmarks.py::test_the_controller_finds_a_tip_no_view_sees_or_one_sees_along_a_ray",
    ),
    (
        "lerobot: LeRobot v2.1's data path",
        "xspine_data/export/lerobot.py",
        'DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"',
        'DATA_PATH = "data/chunk-{chunk_index:03d}/episode_{file_index:06d}.parquet"',
        "tests/test_lerobot.py",
    ),
    (
        "lerobot: the tone map truncates",
        "xspine_data/export/lerobot.py",
        "np.floor(255.0 * np.clip(p / p_max, 0.0, 1.0) + 0.5)",
        "np.floor(255.0 * np.clip(p / p_max, 0.0, 1.0))",
        "tests/test_lerobot.py::test_tone_map_by_hand",
    ),
    (
        "verse: lumbar ids one off",
        "xspine_data/anatomy/levels.py",
        "VERSE_IDS: dict[str, int] = _verse_ids()",
        "VERSE_IDS: dict[str, int] = {k: (v + 1 if k.startswith('L') else v) for k, v in _verse_ids().items()}",
        "tests/test_verse.py::test_a_verse_file_written_by_hand_gives_the_totalseg_vertebrae",
    ),
    (
        "corrections: windows read the executed actions, not the expert's chunks",
        "xspine_data/dataset.py",
        "        if self.chunks is not None:\n            chunks, steps = self.chunks",
        "        if False:\n            chunks, steps = self.chunks",
        "tests/test_corrections.py::test_training_on_the_union_reads_the_expert_chunks_of_the_corrections",
    ),
    (
        "training: statistics from every split",
        "xspine_model/training/train.py",
        '    expert_eps = Episodes(store, split="train")\n',
        "    expert_eps = Episodes(store, split=None)\n",
        "tests/test_training.py",
    ),
    (
        "architecture: a policy module imports the evaluation",
        "xspine_model/policies/ensemble.py",
        "from xspine_data.motion import ACTION_DIM",
        "from xspine_data.motion import ACTION_DIM\nfrom ..evaluation import grading  # noqa: F401",
        "tests/test_architecture.py::test_imports_run_one_way_between_and_inside_the_packages",
    ),
    (
        "grading: complete whenever acceptable (the depth not looked at)",
        "xspine_model/evaluation/grading.py",
        "complete = ok and abs(depth_error) <= COMPLETE_MM",
        "complete = ok",
        "tests/test_grading.py",
    ),
    (
        "splits: hold_out tags ignored",
        "xspine_data/stages/splits.py",
        'by_subject = {s: "test" if s in held else split',
        "by_subject = {s: split",
        "tests/test_episodes.py::test_subjects_tagged_hold_out_are_test_whatever_their_draw",
    ),
    (
        "controller: a tip the LAT views alone see put on the LAT source's side, not the pedicle's",
        "xspine_model/policies/landmarks/controller.py",
        "return first if (first - entry) @ approach >= (last - entry) @ approach else last",
        "return first",
        "tests/test_landmarks.py::test_the_controller_finds_a_tip_no_view_sees_or_one_sees_along_a_ray",
    ),
    (
        "phantom: the body's shell as thick as the posterior elements'",
        "xspine_data/anatomy/phantom.py",
        "np.where(in_body, v.body_cortex, v.cortex)",
        "v.cortex",
        "tests/test_phantom_anatomy.py::test_the_vertebral_body_has_a_thin_shell",
    ),
    (
        "landmark controller: no motion check",
        "xspine_model/policies/landmarks/controller.py",
        '        if self.phase != "navigation" or tip_tri is None or len(self.trail) <= GHOST_STEPS:\n',
        "        if True:\n",
        "tests/test_landmarks.py::test_a_tip_detection_that_ignores_the_commands_is_dropped_for_the_probe",
    ),
    (
        "landmark controller: the motion check in every phase",
        "xspine_model/policies/landmarks/controller.py",
        '        if self.phase != "navigation" or tip_tri is None or len(self.trail) <= GHOST_STEPS:\n',
        "        if tip_tri is None or len(self.trail) <= GHOST_STEPS:\n",
        "tests/test_landmarks.py::test_a_tip_detection_that_ignores_the_commands_is_dropped_for_the_probe",
    ),
    (
        "landmark read-out: no level prior",
        "xspine_model/policies/landmarks/policy.py",
        "            heat = heat + self._prior[key]\n",
        "",
        "tests/test_landmarks.py::test_the_level_prior_picks_the_pedicle_of_the_framed_level",
    ),
    (
        "phantom: no ribs",
        "xspine_data/anatomy/phantom.py",
        "    _ribs(axes_1d, verts, torso, hu, best, rng)\n",
        "",
        "tests/test_phantom_anatomy.py::test_ribs_lie_beside_the_thoracic_vertebrae_unmasked",
    ),
    (
        "phantom: the context levels masked like the requested ones",
        "xspine_data/anatomy/phantom.py",
        "        if not v.context:\n            labels[sl]",
        "        if True:\n            labels[sl]",
        "tests/test_phantom_anatomy.py::test_the_column_continues_unmasked_beyond_the_requested_levels",
    ),
    (
        "phantom: cancellous bone without texture",
        "xspine_data/anatomy/phantom.py",
        "TRABECULAR_SPREAD = 0.3",
        "TRABECULAR_SPREAD = 0.0",
        "tests/test_phantom_anatomy.py::test_cancellous_bone_is_textured_and_anisotropic",
    ),
    (
        "phantom: transverse processes from the old fixed length, not the level's span",
        "xspine_data/anatomy/phantom.py",
        "length = max(3.0, (self.span / 2 - r - abs(root[0])) / np.cos(sweep))",
        "length = 16.0 + 8.0 * lum",
        "tests/test_phantom_anatomy.py::test_whole_vertebra_extents_within_published_ranges",
    ),
    (
        "import: context_mm ignored",
        "xspine_data/ctmesh.py",
        "params.margin_mm + params.context_mm])",
        "params.margin_mm])",
        "tests/test_phantom_anatomy.py::test_import_context_reaches_head_and_footwards",
    ),
    (
        "viscera: the lungs stop in front of the vertebral bodies (no paravertebral gutters)",
        "xspine_data/anatomy/viscera.py",
        "back = ys - D / 2 - 22.0",
        "back = ys + D / 2",
        "tests/test_viscera.py::test_lungs_fill_the_paravertebral_gutters_not_the_mediastinum",
    ),
    (
        "viscera: a flat diaphragm at the dome's height (no posterior recess)",
        "xspine_data/anatomy/viscera.py",
        "floor = recess + (dome - recess) * np.exp(-1.2 * (u**2 + v**2))",
        "floor = dome + 0.0 * u",
        "tests/test_viscera.py::test_the_lungs_reach_down_behind_the_diaphragm",
    ),
    (
        "viscera: the aorta on the right of the bodies",
        "xspine_data/anatomy/viscera.py",
        "path.append([xs - lateral * (W / 2 + 0.6 * r)",
        "path.append([xs + lateral * (W / 2 + 0.6 * r)",
        "tests/test_viscera.py::test_the_descending_aorta_runs_left_of_the_body_at_its_size",
    ),
    (
        "viscera: the trachea without its air",
        "xspine_data/anatomy/viscera.py",
        "_tube(axes_1d, hu, np.array([a, c]).astype(np.float32), [r - 1.5] * 2, HU_AIR)",
        "_tube(axes_1d, hu, np.array([a, c]).astype(np.float32), [r - 1.5] * 2, HU_BLOOD)",
        "tests/test_viscera.py::test_the_trachea_is_an_air_tube_in_front_of_the_upper_column",
    ),
    (
        "viscera: the cava at the other veins' HU (no bolus)",
        "xspine_data/anatomy/viscera.py",
        "cava = bolus if bolus is not None else value",
        "cava = value",
        "tests/test_viscera.py::test_the_superior_vena_cava_holds_the_injected_arms_bolus",
    ),
    (
        "viscera: the heart at the aorta's HU whatever its share",
        "xspine_data/anatomy/viscera.py",
        "heart_share * blood + (1.0 - heart_share) * HU_BLOOD",
        "blood",
        "tests/test_viscera.py::test_the_heart_enhances_by_its_share_of_the_aortas_contrast",
    ),
    (
        "phantom: the posterior elements' wall at the body's cortical HU whatever the share",
        "xspine_data/anatomy/phantom.py",
        "cortex = np.where(in_body, v.hu_cortical, v.posterior_cortex * v.hu_cortical)",
        "cortex = np.where(in_body, v.hu_cortical, v.hu_cortical)",
        "tests/test_phantom_anatomy.py::test_the_posterior_elements_wall_shows_its_share_of_the_cortical_hu",
    ),
    (
        "import: box_mm ignored",
        "xspine_data/ctmesh.py",
        "half = np.maximum((hi - lo) / 2, [params.box_mm / 2, params.box_mm / 2, 0.0])",
        "half = (hi - lo) / 2",
        "tests/test_phantom_anatomy.py::test_import_box_widens_the_crop_in_plane_only",
    ),
    (
        "phantom: the posterior elements' core as the body's marrow",
        "xspine_data/anatomy/phantom.py",
        "core = np.where(in_body, marrow[inside], marrow[inside] + v.posterior_core * (cortex - marrow[inside]))",
        "core = marrow[inside]",
        "tests/test_phantom_anatomy.py::test_the_posterior_elements_core_is_denser_than_the_body_marrow",
    ),
    (
        "bench_realism: the isthmus wall read as the mean, not the peak",
        "benchmarks/bench_realism.py",
        "_sample(ct, inv, c + ts * (np.cos(a) * half_w * u + np.sin(a) * half_h * v)).max()",
        "_sample(ct, inv, c + ts * (np.cos(a) * half_w * u + np.sin(a) * half_h * v)).mean()",
        "tests/test_realism.py::test_isthmus_wall_and_core_on_a_hand_built_tube",
    ),
    (
        "augment: the tissue layer without its gradient",
        "xspine_model/datasets/augment.py",
        "y = y + t * (1.0 + TISSUE_GRADIENT * ramp)",
        "y = y + t",
        "tests/test_augment.py::test_tissue_adds_a_water_layer_thicker_on_one_side",
    ),
    (
        "rollout: the oracle stop at the planned depth back",
        "xspine_model/evaluation/rollout.py",
        "            reached = True\n",
        "            reached = True\n            break\n",
        "tests/test_rollout.py::test_a_policy_that_never_stops_runs_to_the_budget_and_is_graded_past_the_target",
    ),
    (
        "ACT's stop: a moving action does not reset the count",
        "xspine_model/policies/act/model.py",
        "self.still = self.still + 1 if standing(action, self.cfg.stop_mm, self.cfg.stop_deg) else 0",
        "self.still = self.still + 1",
        "tests/test_act.py::test_act_stops_itself_on_its_own_executed_stops_only",
    ),
    (
        "ensembler: the newest predictions weigh most whatever m says",
        "xspine_model/policies/ensemble.py",
        "w = np.exp(-self.m * self.count[:n])",
        "w = np.exp(self.m * self.count[:n])",
        "tests/test_rollout.py::test_online_ensembling_equals_the_offline_formula",
    ),
    (
        "ACT camera tokens: the isocentre as the sources' mean",
        "xspine_model/policies/act/tokens.py",
        'iso = np.linalg.solve(proj.sum(0), np.einsum("vij,vj->i", proj, centres))',
        "iso = centres.mean(axis=0)",
        "tests/test_act_backbone.py::test_camera_features_mean_the_same_in_every_scan_and_find_the_isocentre",
    ),
    (
        "ACT geometry token: the entry seen from the tip in the scan's axes, not the cannula's",
        "xspine_model/policies/act/geometry.py",
        "    to_entry = local(entry - tip)\n",
        "    to_entry = entry - tip\n",
        "tests/test_act_geometry.py::test_geometry_features_are_the_cannula_frame_vectors_in_any_scan_frame_and_matrix_scale",
    ),
    (
        "ACT action frames: the turn's axis reversed",
        "xspine_model/policies/act/geometry.py",
        "    turn = torch.linalg.cross(e_z, axis)\n    return",
        "    turn = torch.linalg.cross(axis, e_z)\n    return",
        "tests/test_act_geometry.py::test_action_frames_point_along_the_step_to_the_entry_and_the_turns_axis",
    ),
    (
        "ACT motion check: the commands' lengths summed, not the commands (back and forth counts as motion)",
        "xspine_model/policies/act/sightings.py",
        "np.linalg.norm(np.sum(self.moves, axis=0)) >= GHOST_MM",
        "np.sum(np.linalg.norm(self.moves, axis=1)) >= GHOST_MM",
        "tests/test_act_sightings.py::test_a_detection_that_stays_put_while_the_cannula_is_driven_is_a_ghost",
    ),
    (
        "DAgger corrections: the expert's label starts from rest (the first phase not linear)",
        "xspine_data/episode_scene.py",
        "first_linear=True, profile=ep.profile)",
        "first_linear=False, profile=ep.profile)",
        "tests/test_corrections.py::test_the_corrective_expert_reaches_the_plan_from_any_pose_at_the_given_pace",
    ),
    (
        "landmark level FiLM: the treated level ignored",
        "xspine_model/policies/landmarks/detector.py",
        "low = self.film_low(cond) + self.level_low(level)",
        "low = self.film_low(cond)",
        "tests/test_presets.py::test_a_detector_trained_before_the_level_film_reads_as_trained",
    ),
    (
        "landmark level prior: the pooled prior whatever the level",
        "xspine_model/policies/landmarks/config.py",
        "mine = self.level_prior.get(level_name(level), {}).get(SIDES[int(side)], {})",
        "mine = {}",
        "tests/test_landmarks.py::test_the_level_prior_overrides_the_pooled_one_where_the_level_has_it",
    ),
    (
        "augment densities: a paraboloid, not an ellipsoid's projection",
        "xspine_model/datasets/augment.py",
        "return peak * np.sqrt(np.clip(1.0 - r2, 0.0, None))",
        "return peak * np.clip(1.0 - r2, 0.0, None)",
        "tests/test_augment.py::test_a_density_is_an_ellipsoids_projection_of_the_given_peak",
    ),
]


def stale(rows) -> list[str]:
    """The rows whose original text is not in their file exactly once (the code moved on), or whose
    tests do not exist: each named, with what was found."""
    out = []
    for name, file, old, _, tests in rows:
        path = REPO / file
        n = path.read_text().count(old) if path.is_file() else 0
        if n != 1:
            out.append(f"row {name!r}: expected its text in {file} once. Got {n} instead.")
        for t in tests.split():
            test_file, _, test = t.partition("::")
            text = (REPO / test_file).read_text() if (REPO / test_file).is_file() else ""
            if not text or (test and f"def {test}(" not in text):
                out.append(f"row {name!r}: expected the test {t}. Got none.")
    return out


#: the tests' phantom atlas, shared by every run of this benchmark (tests/conftest.py)
ATLAS = REPO / "benchmarks" / "out" / "mutants-atlas"


def pytest(tests: list[str], *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *extra, *tests]
    env = {**os.environ, "XSPINE_TEST_ATLAS_CACHE": str(ATLAS)}
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env)


def last_line(r: subprocess.CompletedProcess) -> str:
    return ([line for line in r.stdout.splitlines() if line.strip()] or [""])[-1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "out" / "mutants.json"))
    ap.add_argument("--only", default="", help="run the mutations whose name contains this")
    args = ap.parse_args()
    t0 = time.perf_counter()
    chosen = [m for m in MUTATIONS if args.only in m[0]]
    problems = stale(chosen)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return 1
    # the guarding tests must pass on the code as it is, or a failure would say nothing of a mutation
    guards = sorted({t for m in chosen for t in m[4].split()})
    base = pytest(guards)
    if base.returncode != 0:
        print(f"the guarding tests fail on the unmutated tree: {last_line(base)}", file=sys.stderr)
        return 1
    rows = []
    for name, file, old, new, tests in chosen:
        path = REPO / file
        original = path.read_text()
        path.write_text(original.replace(old, new))
        try:
            r = pytest(tests.split(), "-n", "0")
        finally:
            path.write_text(original)
        # killed: pytest ran the tests and one failed (exit 1); 2 (interrupted, a collection error),
        # 4 (usage) or 5 (no tests) say nothing of the tests and count as survivors to look at
        rows.append({"mutation": name, "file": file, "tests": tests, "exit": r.returncode, "killed": r.returncode == 1,
                     "summary": last_line(r)})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    seconds = time.perf_counter() - t0
    killed = sum(r["killed"] for r in rows)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"killed": killed, "mutations": len(rows), "seconds": seconds,
                                          "baseline": last_line(base), "rows": rows}, indent=1))  # fmt: skip
    print(f"{killed} of {len(rows)} mutations killed, {seconds:.0f} s (guarding tests on the unmutated tree: "
          f"{last_line(base)})")  # fmt: skip
    return 0 if killed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
