"""Realism: phantom and real-CT DRRs of the same levels and views, side by side, and image statistics
that compare as numbers (how far the phantoms are from patients, where the landmarks are).

    python benchmarks/bench_realism.py --real xspine-store-cxr --phantoms xspine-store-cohort \
        [--levels T6,T9,T11] [--split train] [--subjects 4] [--out benchmarks/out/realism]

Both stores must be built to the plan stage with the same [sim] settings (the cohort's, say, with
``manifests/example-ct.csv`` for the real one). Per level (by default every level the real CT has an
accepted plan for and the phantoms have too), the real CT's vertebra and up to
``--subjects`` phantoms of ``--split`` (train by default: the held-out subjects are not looked at)
that have the level are rendered at the nominal C-arm views (no offsets, no cannula), exactly as the
episodes render them. Per view (ap, lat, ap-crop, lat-crop):

- ``focal_px`` : the view's focal length; a crop is framed round the vertebra's projected mesh, so
  a larger vertebra gives a less magnified crop;
- ``extent_w_mm``, ``extent_h_mm`` : the projected mesh's width and height at the isocentre, mm;
- ``p5``, ``p50``, ``p95`` : line-integral quantiles over the view; ``w1`` (phantoms only): the
  Wasserstein-1 distance of their line integrals to the real CT's in the same view;
- ``slope`` : the radially averaged power spectrum's log-log slope between 0.05 and 0.5 cycles/mm
  (at the isocentre; mean removed, Hann window): texture and edges (white noise 0, smooth < -3);
- ``contrast`` : median p inside the projected vertebra (its mesh's convex hull) minus the median in
  a 10 px ring round it: bone against what surrounds it;
- ``air_pct`` : pixels whose ray meets (almost) nothing, p < 0.05: where a phantom's volume ends
  (no patient's view has them).

Per planned pedicle, in the imported CT (what the views are rendered from), at the plan's isthmus:

- ``wall_hu`` : the median over 24 directions round the isthmus of the peak HU from 0.3 to 1.6 of
  its half-width and half-height out (the cortical wall, as the CT shows it);
- ``core_hu`` : the median HU within 0.3 of them from its centre.

Writes ``realism.parquet`` (one row per source, subject, level and view), ``isthmus.parquet`` (one
row per source and trajectory), ``realism.png`` (the crops side by side, with the line-integral
histograms and spectra) and prints a Markdown table of the phantom-to-real gaps per level and view
and the isthmus HU per source.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.scenes import cameras, load_volume, vertebra_frame
from xspine_data.sim.scene import Scene
from xspine_data.store import Store
from xspine_data.threads import cap_threads
from xspine_model.evaluation.evaluate import store_settings

VIEWS = ("ap", "lat", "ap-crop", "lat-crop")
BAND = (0.05, 0.5)  # cycles/mm at the isocentre, where the slope is fitted


def radial_spectrum(p: np.ndarray, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies in cycles/mm, radially averaged power) of a view, mean removed, Hann-windowed."""
    h, w = p.shape
    win = np.outer(np.hanning(h), np.hanning(w))
    f = np.fft.fftshift(np.abs(np.fft.fft2((p - p.mean()) * win)) ** 2)
    fy, fx = np.meshgrid(np.fft.fftshift(np.fft.fftfreq(h)), np.fft.fftshift(np.fft.fftfreq(w)), indexing="ij")
    r = np.hypot(fx, fy) / pixel_mm  # cycles/mm
    edges = np.linspace(0.0, 0.5 / pixel_mm, min(h, w) // 2 + 1)
    idx = np.digitize(r.ravel(), edges) - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    power = np.bincount(idx[ok], f.ravel()[ok], len(edges) - 1) / np.maximum(
        np.bincount(idx[ok], None, len(edges) - 1), 1
    )
    return 0.5 * (edges[1:] + edges[:-1]), power


def slope(freq: np.ndarray, power: np.ndarray) -> float:
    sel = (freq >= BAND[0]) & (freq <= BAND[1]) & (power > 0)
    if sel.sum() < 3:
        return float("nan")
    return float(np.polyfit(np.log(freq[sel]), np.log(power[sel]), 1)[0])


def hull_mask(cam, points: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels inside the convex hull of the projected points."""
    import cv2

    uv = cam.project(points)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))  # 4 fractional bits
    mask = np.zeros((cam.height, cam.width), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def view_stats(p: np.ndarray, cam, points: np.ndarray, sid_mm: float) -> dict:
    from scipy import ndimage

    pixel_mm = sid_mm / cam.K[0, 0]  # at the isocentre
    freq, power = radial_spectrum(p, pixel_mm)
    inside = hull_mask(cam, points)
    ring = ndimage.binary_dilation(inside, iterations=10) & ~inside
    uv = cam.project(points)
    return {
        "focal_px": float(cam.K[0, 0]),
        "extent_w_mm": float(np.ptp(uv[:, 0]) * pixel_mm),
        "extent_h_mm": float(np.ptp(uv[:, 1]) * pixel_mm),
        "p5": float(np.percentile(p, 5)),
        "p50": float(np.percentile(p, 50)),
        "p95": float(np.percentile(p, 95)),
        "slope": slope(freq, power),
        "contrast": float(np.median(p[inside]) - np.median(p[ring])) if inside.any() and ring.any() else float("nan"),
        "air_pct": float(100.0 * np.mean(p < 0.05)),
        "_freq": freq,
        "_power": power,
        "_p": p,
    }


def render(store: Store, subject: str, level: str, sim) -> dict[str, tuple]:
    """name -> (camera, anatomy line integrals) of the nominal views of ``subject``'s ``level``."""
    vf = vertebra_frame(store, subject, level)
    rows = store.read_table("trajectories").to_pylist()
    import_key = next(r["import_key"] for r in rows if r["subject"] == subject and r["level"] == level)
    cams = cameras(vf, sim, None)
    scene = Scene(load_volume(store, subject, import_key), cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm)
    return {n: (cams[n], scene.anatomy(n), vf.points) for n in VIEWS}


def _sample(ct: np.ndarray, inv: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Trilinear HU of ``ct`` (world-to-index ``inv``) at world points (n, 3)."""
    from scipy import ndimage

    return ndimage.map_coordinates(ct, (points @ inv[:3, :3].T + inv[:3, 3]).T, order=1)


def isthmus_hu(store: Store, rows: pd.DataFrame) -> pd.DataFrame:
    """Wall and core HU at each trajectory's isthmus (``rows``: accepted trajectories with one found)."""
    out, cached = [], (None, None, None)
    for r in rows.sort_values("import_key").itertuples():
        if cached[0] != r.import_key:
            g = store.open_object("import", r.import_key)
            affine = np.asarray(g.attrs["affine"], float)
            cached = (r.import_key, np.asarray(g["ct"][...], np.float32), np.linalg.inv(affine))
        _, ct, inv = cached
        c, d = np.asarray(r.isthmus_centre_mm, float), np.asarray(r.direction, float)
        d = d / np.linalg.norm(d)
        u = np.cross(d, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        half_w, half_h = r.isthmus_width_mm / 2, r.isthmus_height_mm / 2
        ts = np.linspace(0.3, 1.6, 40)[:, None]
        peaks = [
            _sample(ct, inv, c + ts * (np.cos(a) * half_w * u + np.sin(a) * half_h * v)).max()
            for a in np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
        ]
        grid = np.linspace(-0.3, 0.3, 5)
        core = _sample(ct, inv, np.array([c + x * half_w * u + y * half_h * v for x in grid for y in grid]))
        out.append({"subject": r.subject, "level": r.level, "side": r.side, "wall_hu": float(np.median(peaks)),
                    "core_hu": float(np.median(core)), "width_mm": float(r.isthmus_width_mm)})  # fmt: skip
    return pd.DataFrame(out)


def planned(store: Store, split: str | None) -> pd.DataFrame:
    t = store.read_table("trajectories").to_pandas()
    t = t[t["accepted"]]
    if split:
        t = t[t["split"] == split]
    return t.drop_duplicates(["subject", "level"])[["subject", "level"]].astype(str)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", required=True, help="store with the real CT, built to the plan stage")
    ap.add_argument("--phantoms", required=True, help="store of phantoms with the same [sim] settings")
    ap.add_argument("--levels", default="", help="comma-separated (default: every level both stores planned)")
    ap.add_argument("--split", default="train", help="phantom subjects from this split ('' for all)")
    ap.add_argument("--subjects", type=int, default=4, help="phantoms per level")
    ap.add_argument("--out", default="benchmarks/out/realism")
    ap.add_argument("--figure", default=None, help="PNG of the crops (default OUT/realism.png; docs/realism.png)")
    args = ap.parse_args()
    cap_threads()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    real, ph = Store(args.real), Store(args.phantoms)
    sim_r, _ = store_settings(real)
    sim_p, _ = store_settings(ph)
    if sim_r != sim_p:
        raise SystemExit("the two stores' [sim] settings differ: build them with the same pipeline's [sim]")
    real_have, ph_have = planned(real, None), planned(ph, args.split or None)
    levels = [lv.strip() for lv in args.levels.split(",") if lv.strip()]
    if not levels:
        from xspine_data.anatomy.levels import ALL_LEVELS

        both = set(real_have["level"]) & set(ph_have["level"])
        levels = [lv for lv in ALL_LEVELS if lv in both]
    rows, shown = [], {}
    t0 = time.perf_counter()
    for level in levels:
        r_subj = real_have[real_have["level"] == level]["subject"].tolist()
        p_subj = sorted(ph_have[ph_have["level"] == level]["subject"].tolist())[: args.subjects]
        if not r_subj or not p_subj:
            print(f"{level}: skipped (real planned: {len(r_subj)}, phantoms planned: {len(p_subj)})")
            continue
        for source, store, subjects in (("real", real, r_subj[:1]), ("phantom", ph, p_subj)):
            for subject in subjects:
                for name, (cam, p, points) in render(store, subject, level, sim_r).items():
                    s = view_stats(p, cam, points, sim_r.sid_mm)
                    shown.setdefault((level, name, source), s)
                    rows.append({"source": source, "subject": subject, "level": level, "view": name, **s})
    df = pd.DataFrame(rows)
    from scipy.stats import wasserstein_distance

    real_p = {(r["level"], r["view"]): r["_p"].ravel() for r in rows if r["source"] == "real"}
    df["w1"] = [
        wasserstein_distance(r["_p"].ravel(), real_p[(r["level"], r["view"])]) if r["source"] == "phantom" else 0.0
        for r in rows
    ]
    table = df.drop(columns=["_freq", "_power", "_p"])
    table.to_parquet(out / "realism.parquet", index=False)
    plot(shown, [lv for lv in levels if (lv, "ap-crop", "real") in shown], out / "realism.png")
    gap = summarise(table)
    print(f"{len(table)} views rendered in {time.perf_counter() - t0:.0f} s; wrote {out}/realism.parquet, realism.png")
    print(markdown(gap))
    parts = []
    for source, store, split in (("real", real, None), ("phantom", ph, args.split or None)):
        t = store.read_table("trajectories").to_pandas()
        t = t[t["accepted"] & t["isthmus_found"] & t["level"].isin(levels)]
        if split:
            t = t[t["split"] == split]
        parts.append(isthmus_hu(store, t).assign(source=source))
    ist = pd.concat(parts, ignore_index=True)
    ist.to_parquet(out / "isthmus.parquet", index=False)
    ist["wall_minus_core"] = ist["wall_hu"] - ist["core_hu"]
    print("isthmus HU (medians):")
    print(ist.groupby("source")[["wall_hu", "core_hu", "wall_minus_core", "width_mm"]].median().round(0).to_string())


def summarise(table: pd.DataFrame) -> pd.DataFrame:
    """Per level and view: the real CT's value and the phantoms' mean of each statistic."""
    cols = ["focal_px", "extent_w_mm", "extent_h_mm", "p50", "p95", "slope", "contrast", "air_pct"]
    real = table[table["source"] == "real"].set_index(["level", "view"])[cols]
    ph = table[table["source"] == "phantom"].groupby(["level", "view"], sort=False)[cols + ["w1"]].mean()
    return real.add_suffix(" real").join(ph.add_suffix(" phantom"), how="inner")


def markdown(gap: pd.DataFrame) -> str:
    head = ["level", "view", *gap.columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (level, view), r in gap.iterrows():
        lines.append("| " + " | ".join([level, view, *(f"{v:.2f}" for v in r.values)]) + " |")
    return "\n".join(lines)


def plot(shown: dict, levels: list[str], path: Path) -> None:
    """Per level: the real and one phantom's AP and LAT crops (one gray window per pair), then the
    line-integral histograms and the power spectra of the crops."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(levels), 6, figsize=(15, 2.6 * len(levels)), dpi=80, squeeze=False)
    for i, level in enumerate(levels):
        for j, view in enumerate(("ap-crop", "lat-crop")):
            r, p = shown[(level, view, "real")], shown[(level, view, "phantom")]
            lo, hi = np.percentile(np.concatenate([r["_p"].ravel(), p["_p"].ravel()]), [1, 99.5])
            for k, (src, s) in enumerate((("real CT", r), ("phantom", p))):
                ax = axes[i, 2 * j + k]
                ax.imshow(s["_p"], cmap="gray_r", vmin=lo, vmax=hi)  # dark = attenuating, as on a film
                ax.set_title(f"{level} {view}: {src}\nf = {s['focal_px']:.0f} px", fontsize=8)
                ax.axis("off")
        ax = axes[i, 4]
        for view, style in (("ap-crop", "-"), ("lat-crop", "--")):
            for src, colour in (("real", "k"), ("phantom", "#d62728")):
                ax.hist(shown[(level, view, src)]["_p"].ravel(), 60, histtype="step", density=True, color=colour,
                        ls=style, label=f"{src} {view}")  # fmt: skip
        ax.set_xlabel("line integral p", fontsize=8)
        ax.legend(fontsize=6)
        ax = axes[i, 5]
        for view, style in (("ap-crop", "-"), ("lat-crop", "--")):
            for src, colour in (("real", "k"), ("phantom", "#d62728")):
                s = shown[(level, view, src)]
                ax.loglog(s["_freq"][1:], s["_power"][1:], color=colour, ls=style, label=f"{src} {view}")
        ax.axvspan(*BAND, color="0.9")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("cycles / mm at the isocentre", fontsize=8)
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
