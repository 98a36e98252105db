"""``xspine-data segment`` against TotalSegmentator's masks on the two real val CTs.

For each CT (diffdrr's chest CT ``cxr``, T1-L3 at 0.7 x 0.7 x 2.5 mm; TotalSegmentator's lumbar
test CT, T11-L5 at 3 mm), anchored on one level by a point (the centroid of TotalSegmentator's mask
of that level, what a click near its centre gives):

1. per level: Dice and mean surface distance (symmetric, mm, between the masks' boundary voxels)
   of the produced mask against TotalSegmentator's;
2. per pedicle: the default pipeline's plans (``--until plan``) from the produced masks against
   those from TotalSegmentator's: entry distance (mm), angle (deg), accepted by both;
3. a figure (``docs/segment-cxr.png``): sagittal and coronal slices through the column with both
   masks' outlines.

Writes benchmarks/out/segment.json and prints Markdown tables.

    python benchmarks/bench_segment.py [--cases cxr,lumbar] [--anchor cxr=T12,lumbar=L3] [--figure docs/segment-cxr.png]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.spatial import cKDTree

from xspine_data.anatomy import totalseg
from xspine_data.anatomy.levels import STORE_IDS, parse_levels
from xspine_data.config import load_pipeline
from xspine_data.example import fetch_example_ct
from xspine_data.pipeline import build
from xspine_data.segment import Anchor, segment
from xspine_data.stages.ssm import model_for
from xspine_data.store import Store

CASES = {  # ct, TotalSegmentator's mask, levels
    "cxr": ("cxr.nii.gz", "mask.nii.gz", "T1-L3"),
    "lumbar": ("ct.nii.gz", "mask.nii.gz", "T11-L5"),
}


def boundary_world(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    ijk = np.argwhere(mask & ~ndimage.binary_erosion(mask))
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def mask_figures(truth: np.ndarray, produced: np.ndarray, affine: np.ndarray) -> tuple[float, float]:
    """Dice and the symmetric mean surface distance (mm) of two masks on one grid."""
    dice = 2 * np.count_nonzero(truth & produced) / max(np.count_nonzero(truth) + np.count_nonzero(produced), 1)
    if not produced.any() or not truth.any():
        return float(dice), float("nan")
    a, b = boundary_world(truth, affine), boundary_world(produced, affine)
    return float(dice), float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)


def plan_agreement(name: str, ct: Path, truth: Path, produced: Path, folder: Path) -> pd.DataFrame:
    """The default pipeline's plans from both masks, one store (shared shape models), per pedicle."""
    manifest = folder / f"segment-{name}.csv"
    rows = [
        {"subject": f"{name}-totalseg", "ct": str(ct.resolve()), "seg": str(truth.resolve()), "dataset": "totalseg"},
        {"subject": f"{name}-xspine", "ct": str(ct.resolve()), "seg": str(produced.resolve()), "dataset": "xspine"},
    ]
    pd.DataFrame(rows).to_csv(manifest, index=False)
    root = folder / f"segment-{name}-store"
    build(str(manifest), None, str(root), until="plan", workers=2)
    t = Store(root).read_table("trajectories").to_pandas()
    t["level"] = t["level"].astype(str)
    a = t[t.subject == f"{name}-totalseg"].set_index(["level", "side"])
    b = t[t.subject == f"{name}-xspine"].set_index(["level", "side"])
    out = []
    for key in a.index:
        ra = a.loc[key]
        rb = b.loc[key] if key in b.index else None
        row = {"level": key[0], "side": key[1], "accepted_totalseg": bool(ra.accepted)}
        row["accepted_xspine"] = bool(rb.accepted) if rb is not None else False
        if rb is not None and ra.accepted and rb.accepted:
            row["entry_mm"] = float(np.linalg.norm(np.asarray(ra.entry_mm) - np.asarray(rb.entry_mm)))
            cos = float(np.clip(np.dot(ra.direction, rb.direction), -1.0, 1.0))
            row["angle_deg"] = float(np.degrees(np.arccos(cos)))
        out.append(row)
    return pd.DataFrame(out)


def figure(path: Path, ct: totalseg.Volume, truth: np.ndarray, produced: np.ndarray, title: str) -> None:
    """Sagittal and coronal slices through the column: TotalSegmentator's outline and ours."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = ct.affine
    spacing = np.sqrt((a[:3, :3] ** 2).sum(axis=0))
    centre = np.argwhere(truth).mean(axis=0).round().astype(int)
    fig, axes = plt.subplots(1, 2, figsize=(10, 7))
    for ax, axis, name in ((axes[0], 0, "sagittal"), (axes[1], 1, "coronal")):
        sl = [slice(None)] * 3
        sl[axis] = centre[axis]
        img, t, p = (np.asarray(v[tuple(sl)], np.float32) for v in (ct.data, truth, produced))
        other = [i for i in range(3) if i != axis]  # rows: the in-plane axis, cols: z
        aspect = spacing[other[1]] / spacing[other[0]]
        ax.imshow(np.clip(img.T, -200, 1200), cmap="gray", origin="lower", aspect=aspect)
        ax.contour(t.T, levels=[0.5], colors="tab:orange", linewidths=1.2, origin="lower")
        ax.contour(p.T, levels=[0.5], colors="tab:cyan", linewidths=1.0, origin="lower", linestyles="--")
        ax.set_title(f"{name} (voxel {axis}={centre[axis]})")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(0.01, 0.99, "S", transform=ax.transAxes, va="top", color="w")
        bar = 20.0 / spacing[other[0]]  # 20 mm
        ax.plot([5, 5 + bar], [5, 5], color="w", lw=3)
        ax.text(5, 8, "20 mm", color="w")
    axes[0].plot([], [], color="tab:orange", label="TotalSegmentator")
    axes[0].plot([], [], color="tab:cyan", ls="--", label="xspine-data segment")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_case(name: str, anchor_level: str, folder: Path, fig_path: Path | None) -> dict:
    files = fetch_example_ct(None, name)
    ct_file, mask_file, levels = CASES[name]
    ct = totalseg.load_volume(files[ct_file], name)
    seg = totalseg.read_segmentation(files[mask_file], ct, name)
    wanted = tuple(parse_levels(levels))
    a = ct.affine
    centroid = np.argwhere(seg.labels == STORE_IDS[anchor_level]).mean(axis=0) @ a[:3, :3].T + a[:3, 3]
    anchor = Anchor(anchor_level, point=tuple(float(v) for v in centroid))
    models = {lv: model_for(load_pipeline("default"), lv) for lv in wanted}
    t0 = time.perf_counter()
    result = segment(ct, anchor, models, wanted)
    seconds = time.perf_counter() - t0
    produced = folder / f"segment-{name}.nii.gz"
    totalseg.write_multilabel(produced, result.labels, result.affine)
    rows = []
    for lv in wanted:
        truth = seg.labels == STORE_IDS[lv]
        if not truth.any():
            continue
        fit = result.fits.get(lv)
        dice, msd = mask_figures(truth, result.labels == STORE_IDS[lv], a)
        reason = "not reached" if fit is None else fit.reason
        rows.append({"level": lv, "dice": dice, "msd_mm": msd, "fit_error_mm": fit.rmse_mm if fit else np.nan,
                     "left_out": reason})  # fmt: skip
    levels_df = pd.DataFrame(rows)
    plans = plan_agreement(name, files[ct_file], files[mask_file], produced, folder)
    print(f"\n## {name}: anchored at {anchor_level} ({anchor.point[0]:.1f}, {anchor.point[1]:.1f}, "
          f"{anchor.point[2]:.1f}) mm; {seconds:.1f} s\n")  # fmt: skip
    print(levels_df.round(3).to_string(index=False))
    print()
    print(plans.round(2).to_string(index=False))
    if fig_path is not None:
        kept = np.isin(seg.labels, [STORE_IDS[lv] for lv in wanted])
        figure(fig_path, ct, kept, result.labels > 0, f"{name}: TotalSegmentator's vertebrae and xspine-data segment's "
               f"(anchored at {anchor_level})")  # fmt: skip
    both = plans[plans.accepted_totalseg & plans.accepted_xspine]
    return {
        "anchor": anchor_level,
        "anchor_point_mm": list(anchor.point),
        "seconds": seconds,
        "levels": levels_df.to_dict("records"),
        "plans": plans.to_dict("records"),
        "summary": {
            "dice_mean": float(levels_df.dice.mean()),
            "dice_min": float(levels_df.dice.min()),
            "msd_mm_mean": float(levels_df.msd_mm.mean()),
            "levels_dice_0.85": int((levels_df.dice >= 0.85).sum()),
            "levels": int(len(levels_df)),
            "pedicles_accepted_totalseg": int(plans.accepted_totalseg.sum()),
            "pedicles_accepted_xspine": int(plans.accepted_xspine.sum()),
            "pedicles_accepted_both": int(len(both)),
            "within_2mm_3deg": int(((both.entry_mm <= 2.0) & (both.angle_deg <= 3.0)).sum()),
            "entry_mm_median": float(both.entry_mm.median()) if len(both) else float("nan"),
            "angle_deg_median": float(both.angle_deg.median()) if len(both) else float("nan"),
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="cxr,lumbar")
    ap.add_argument("--anchor", default="cxr=T12,lumbar=L3")
    ap.add_argument("--figure", default="docs/segment-cxr.png", help="the cxr figure ('' for none)")
    ap.add_argument("--folder", default="benchmarks/out")
    ap.add_argument("--out", default="benchmarks/out/segment.json")
    a = ap.parse_args()
    from xspine_data.threads import cap_threads

    cap_threads()
    folder = Path(a.folder)
    folder.mkdir(parents=True, exist_ok=True)
    anchors = dict(kv.split("=") for kv in a.anchor.split(","))
    out = {}
    for name in a.cases.split(","):
        fig = Path(a.figure) if (a.figure and name == "cxr") else None
        out[name] = run_case(name, anchors[name], folder, fig)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps({k: v["summary"] for k, v in out.items()}, indent=1))


if __name__ == "__main__":
    main()
