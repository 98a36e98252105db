"""DRR speed on the real CT: anatomy of 4 views, one composited frame, projector samples/s.

Uses a built store holding the real example CT with its plan (e.g. the one
``bench_plan.py`` writes) through the API episodes and rollout use
(``xspine_data.scenes``): the target vertebra's AP / LAT views from its
planned pedicle axes, crops round its mesh, the cannula docked on the left
entry along the planned axis. Targets (issue 4, 2 cores): 4 views <= 0.5 s,
a frame <= 5 ms, peak memory <= 1.5 GB with the volume loaded. Also: one
512 x 512 view through the whole volume at 1 mm steps, the projector's
samples per second (counted exactly: every ray's stretch inside the volume
over the step), and what the step costs in accuracy.

    python benchmarks/bench_drr.py [--store benchmarks/out/plan-store] [--level T8] [--figure docs/drr-cxr-T8.png]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from xspine_data.config import SimParams
from xspine_data.scenes import VIEWS, cameras, load_volume, open_scene, vertebra_frame
from xspine_data.sim.carm import CarmParams, view_camera
from xspine_data.sim.projector import Camera, Volume
from xspine_data.sim.scene import Scene
from xspine_data.store import Store


def count_samples(shape, affine: np.ndarray, cam: Camera, step: float) -> int:
    """Samples the kernel takes for this view: per ray, its stretch inside the
    padded volume box (index [-1, N]) over the step (the kernel's own clipping)."""
    inv = np.linalg.inv(affine)
    src = inv[:3, :3] @ cam.source + inv[:3, 3]
    d = cam.ray_directions().reshape(-1, 3) @ inv[:3, :3].T
    lo, hi = np.full(3, -1.0), np.asarray(shape, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - src) / d, (hi - src) / d
    t0 = np.maximum(np.nanmax(np.minimum(a, b), axis=1), 0.0)
    t1 = np.nanmin(np.maximum(a, b), axis=1)
    return int(np.maximum(np.floor(t1 / step - 0.5) - np.floor(t0 / step - 0.5), 0).sum())


def docked_pose(entry: np.ndarray, direction: np.ndarray) -> np.ndarray:
    z = direction / np.linalg.norm(direction)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = entry
    return pose


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="benchmarks/out/plan-store")
    ap.add_argument("--subject", default="cxr")
    ap.add_argument("--level", default="T8")
    ap.add_argument("--px", type=int, default=256)
    ap.add_argument("--step", type=float, default=1.0)
    ap.add_argument("--out", default="benchmarks/out/drr.json")
    ap.add_argument("--figure", "--out-png", dest="out_png", default="benchmarks/out/drr.png", help="PNG of the views")
    args = ap.parse_args()
    st = Store(args.store)
    sim = SimParams(image_px=args.px, crop_px=args.px, step_mm=args.step)
    rows = {
        r["side"]: r
        for r in st.read_table("trajectories").to_pylist()
        if r["subject"] == args.subject and r["level"] == args.level
    }
    import_key = rows["left"]["import_key"]
    g = st.open_object("import", import_key)
    shape, affine = tuple(g["ct"].shape), np.asarray(g.attrs["affine"])
    Volume.from_ct(
        np.zeros((8, 8, 8), np.int16), np.zeros((8, 8, 8), np.uint8), affine
    )  # numba compile / cache load, not timed
    t = time.perf_counter()
    vol = load_volume(st, args.subject, import_key)
    volume_s = time.perf_counter() - t
    frame = vertebra_frame(st, args.subject, args.level)
    Scene(
        vol, {"warm": cameras(frame, sim)["ap"]}, sim.spectrum(), step_mm=args.step
    )  # numba compile / cache load, not timed
    t = time.perf_counter()
    scene = open_scene(st, args.subject, args.level, sim, volume=vol)
    open_s = time.perf_counter() - t
    views = []  # the anatomy pass alone (projection + spectrum of 4 views), median of 3
    for _ in range(3):
        t = time.perf_counter()
        Scene(vol, scene.cameras, sim.spectrum(), sim.cannula, step_mm=args.step)
        views.append(time.perf_counter() - t)
    views_s = float(np.median(views))
    left = rows["left"]
    cpose = docked_pose(np.array(left["entry_mm"]), np.array(left["direction"]))
    scene.render(cpose)
    t = time.perf_counter()
    n = 50
    for _ in range(n):
        imgs = scene.render(cpose)
    frame_ms = (time.perf_counter() - t) / n * 1000
    samples = sum(count_samples(shape, affine, c, args.step) for c in scene.cameras.values())
    # one 512 x 512 AP view whose field just holds the whole volume (its 8 corners), 1 mm steps
    corners = np.array([[i, j, k, 1.0] for i in (0, shape[0]) for j in (0, shape[1]) for k in (0, shape[2])]) @ affine.T
    centre = corners[:, :3].mean(axis=0)
    trial = view_camera(frame.ap_beam, centre, frame.superior, CarmParams(image_px=512, detector_mm=1000.0))
    reach = np.abs(trial.project(corners[:, :3]) - (512 - 1) / 2).max() * 2 * 1000.0 / 512
    whole = view_camera(
        frame.ap_beam, centre, frame.superior, CarmParams(image_px=512, detector_mm=float(reach) * 1.01)
    )
    vol.line_integrals(whole, 1.0)
    t = time.perf_counter()
    vol.line_integrals(whole, 1.0)
    whole_s = time.perf_counter() - t
    whole_samples = count_samples(shape, affine, whole, 1.0)
    # what the step costs in accuracy: the same views at half the step
    fine = Scene(vol, scene.cameras, sim.spectrum(), step_mm=args.step / 2)
    step_err = {k: float(np.abs(scene.anatomy(k) - fine.anatomy(k)).mean() / np.ptp(fine.anatomy(k))) for k in VIEWS}
    out = {
        "volume": list(shape),
        "spacing_mm": float(abs(affine[0, 0])),
        "views": list(VIEWS),
        "px": args.px,
        "step_mm": args.step,
        "load_volume_s": volume_s,
        "volume_gib": vol.nbytes / 2**30,
        "anatomy_4_views_s": views_s,
        "open_scene_s": open_s,
        "frame_ms": frame_ms,
        "samples_4_views": samples,
        "projector_samples_per_s_4_views": samples / views_s,
        "mean_abs_change_at_half_step_share_of_range": step_err,
        "whole_volume_512_view_s": whole_s,
        "whole_volume_512_samples": whole_samples,
        "projector_samples_per_s_whole": whole_samples / whole_s,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    print(json.dumps(out, indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    if args.out_png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        # the planned path ahead of the docked tip, as the study's Fig. 3 draws it
        path = np.linspace(np.array(left["entry_mm"]), np.array(left["target_mm"]), 12)
        uv = scene.project(path)
        fig, axs = plt.subplots(1, 4, figsize=(16, 4.4), dpi=100)
        for a, name in zip(axs, VIEWS):
            img = imgs[name]
            lo, hi = np.percentile(scene.anatomy(name), [0.5, 99.5])  # window on the anatomy; the steel saturates
            a.imshow(img, cmap="gray", vmin=lo, vmax=hi)  # attenuation bright: bone and steel white, as on a radiograph
            a.scatter(uv[name][:, 0], uv[name][:, 1], s=6, c=np.linspace(0, 1, len(path)), cmap="autumn")
            a.set_xlim(-0.5, img.shape[1] - 0.5)
            a.set_ylim(img.shape[0] - 0.5, -0.5)
            a.set_title(f"{args.subject} {args.level} {name}")
            a.axis("off")
        fig.tight_layout()
        fig.savefig(args.out_png)


if __name__ == "__main__":
    main()
