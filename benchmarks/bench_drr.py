"""DRR speed on the real CT: anatomy of 4 views, one composited frame, projector samples/s.

Uses a built store holding the real example CT with its plan (e.g. the one
``bench_plan.py`` writes): the target vertebra's AP / LAT views from its
planned pedicle axes, crops round its mesh, the cannula docked on the left
entry. Targets (issue 4, 2 cores): 4 views <= 0.5 s, a frame <= 5 ms.

    python benchmarks/bench_drr.py [--store benchmarks/out/plan-store] [--level T8] [--px 256] [--out-png x.png]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from xspine_data.sim.carm import CarmParams, carm_views, crop_camera, view_axes
from xspine_data.sim.physics import tube_spectrum
from xspine_data.sim.scene import Scene, material_densities
from xspine_data.store import Store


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
    dens = material_densities(hu, mat)
    load_s = time.perf_counter() - t
    pose = np.asarray(st.open_object("plan", rows[0]["key"])["pose"][...])
    verts = np.asarray(g[f"meshes/{args.level}/vertices"][...])
    ap_b, lat_b = view_axes(np.array(by_side["left"]["direction"]), np.array(by_side["right"]["direction"]), pose[:3, 0])
    p = CarmParams(image_px=args.px, crop_px=args.px)
    cams = carm_views(verts.mean(axis=0), ap_b, lat_b, pose[:3, 2], p)
    cams.update({f"{k}-crop": crop_camera(c, verts, p.crop_px, p.crop_margin_mm, p.sid_mm) for k, c in list(cams.items())})
    spec = tube_spectrum(100.0, 3.0)
    t = time.perf_counter()
    scene = Scene(dens, affine, cams, spec, step_mm=args.step)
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
    samples = len(cams) * args.px * args.px * int(np.ceil(np.linalg.norm(np.array(hu.shape) * abs(affine[0, 0])) / args.step))
    out = {
        "volume": list(hu.shape),
        "spacing_mm": float(abs(affine[0, 0])),
        "views": list(cams),
        "px": args.px,
        "step_mm": args.step,
        "load_s": load_s,
        "anatomy_4_views_s": views_s,
        "frame_ms": frame_ms,
        "projector_samples_per_s_upper_bound": samples / views_s,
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
