"""DRR speed on the real CT: anatomy of 4 views, one composited frame, projector samples/s.

Uses a built store holding the real example CT with its plan (e.g. the one
``bench_plan.py`` writes): the target vertebra's AP / LAT views from its
planned pedicle axes, crops round its mesh, the cannula docked on the left
entry. Targets (issue 4, 2 cores): 4 views <= 0.5 s, a frame <= 5 ms, peak
memory <= 1.5 GB with the volume loaded. Also: one 512 x 512 view through
the whole volume at 1 mm steps, and the projector's samples per second
(counted exactly: every ray's stretch inside the volume over the step).

    python benchmarks/bench_drr.py [--store benchmarks/out/plan-store] [--level T8] [--px 256] [--out-png x.png]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from xspine_data.sim.carm import CarmParams, carm_views, crop_camera, view_axes, view_camera
from xspine_data.sim.physics import tube_spectrum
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="benchmarks/out/plan-store")
    ap.add_argument("--subject", default="cxr")
    ap.add_argument("--level", default="T8")
    ap.add_argument("--px", type=int, default=256)
    ap.add_argument("--step", type=float, default=1.0)
    ap.add_argument("--out", default="benchmarks/out/drr.json")
    ap.add_argument("--out-png", default="benchmarks/out/drr.png")
    args = ap.parse_args()
    st = Store(args.store)
    rows = [r for r in st.read_table("trajectories").to_pylist() if r["subject"] == args.subject and r["level"] == args.level]
    by_side = {r["side"]: r for r in rows}
    g = st.open_object("import", rows[0]["import_key"])
    t = time.perf_counter()
    hu, mat, affine = np.asarray(g["ct"][...]), np.asarray(g["materials"][...]), np.asarray(g.attrs["affine"])
    load_s = time.perf_counter() - t
    Volume.from_ct(hu[:8, :8, :8], mat[:8, :8, :8], affine)  # numba compile / cache load, not timed
    t = time.perf_counter()
    vol = Volume.from_ct(hu, mat, affine)
    volume_s = time.perf_counter() - t
    shape = hu.shape
    del hu, mat
    pose = np.asarray(st.open_object("plan", rows[0]["key"])["pose"][...])
    verts = np.asarray(g[f"meshes/{args.level}/vertices"][...])
    ap_b, lat_b = view_axes(np.array(by_side["left"]["direction"]), np.array(by_side["right"]["direction"]), pose[:3, 0])
    p = CarmParams(image_px=args.px, crop_px=args.px)
    cams = carm_views(verts.mean(axis=0), ap_b, lat_b, pose[:3, 2], p)
    cams.update({f"{k}-crop": crop_camera(c, verts, p.crop_px, p.crop_margin_mm, p.sid_mm) for k, c in list(cams.items())})
    spec = tube_spectrum(100.0, 3.0)
    t = time.perf_counter()
    Scene(vol, {"warm": cams["ap"]}, spec, step_mm=args.step)  # numba compile / cache load, not timed
    t = time.perf_counter()
    scene = Scene(vol, cams, spec, step_mm=args.step)
    views_s = time.perf_counter() - t
    # cannula docked on the left entry, along the planned axis
    d = np.array(by_side["left"]["direction"])
    z = d / np.linalg.norm(d)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    cpose = np.eye(4)
    cpose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    cpose[:3, 3] = by_side["left"]["entry_mm"]
    scene.render(cpose)
    t = time.perf_counter()
    n = 50
    for _ in range(n):
        imgs = scene.render(cpose)
    frame_ms = (time.perf_counter() - t) / n * 1000
    samples = sum(count_samples(shape, affine, c, args.step) for c in cams.values())
    # one 512 x 512 AP view whose field just holds the whole volume (its 8 corners), 1 mm steps
    corners = np.array([[i, j, k, 1.0] for i in (0, shape[0]) for j in (0, shape[1]) for k in (0, shape[2])]) @ affine.T
    centre = corners[:, :3].mean(axis=0)
    trial = view_camera(ap_b, centre, pose[:3, 2], CarmParams(image_px=512, detector_mm=1000.0))
    reach = np.abs(trial.project(corners[:, :3]) - (512 - 1) / 2).max() * 2 * 1000.0 / 512
    whole = view_camera(ap_b, centre, pose[:3, 2], CarmParams(image_px=512, detector_mm=float(reach) * 1.01))
    vol.line_integrals(whole, 1.0)
    t = time.perf_counter()
    vol.line_integrals(whole, 1.0)
    whole_s = time.perf_counter() - t
    whole_samples = count_samples(shape, affine, whole, 1.0)
    # what the step costs in accuracy: the same views at half the step
    fine = Scene(vol, cams, spec, step_mm=args.step / 2)
    step_err = {k: float(np.abs(scene.anatomy(k) - fine.anatomy(k)).mean() / np.ptp(fine.anatomy(k))) for k in cams}
    out = {
        "volume": list(shape),
        "spacing_mm": float(abs(affine[0, 0])),
        "views": list(cams),
        "px": args.px,
        "step_mm": args.step,
        "load_s": load_s,
        "volume_layout_s": volume_s,
        "volume_gib": vol.nbytes / 2**30,
        "anatomy_4_views_s": views_s,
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

        fig, axs = plt.subplots(1, 4, figsize=(16, 4.4), dpi=100)
        for a, (name, img) in zip(axs, imgs.items()):
            lo, hi = np.percentile(img, [1, 99.5])
            a.imshow(img, cmap="gray", vmin=lo, vmax=hi)  # attenuation bright: bone and steel white, as on a radiograph
            a.set_title(f"{args.subject} {args.level} {name}")
            a.axis("off")
        fig.tight_layout()
        fig.savefig(args.out_png)


if __name__ == "__main__":
    main()
