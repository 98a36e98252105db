"""Planning figures: accuracy on phantoms (truth known), the real CT per level, timings.

Builds, with the default pipeline (0.5 mm import, 8-member phantom atlas),

1. phantoms: N subjects x a spread of levels (one single-level phantom each,
   seeds far from the atlas's), plus the same levels with a grade-2 wedge
   fracture as a separate dataset; per pedicle the planned entry and
   direction are compared with the phantom's ground truth, and every
   accepted trajectory's 2 mm cylinder is checked densely against the voxel
   mask (``geometry.voxels``), independently of the mesh and of fcl;
2. the two real val CTs (diffdrr's chest CT ``cxr``, T1-L3; TotalSegmentator's lumbar test CT,
   T11-L5), each in a store of its own: pedicles accepted per level (the figure
   ``tests/test_atlas_shapes.py`` keeps from moving with the phantoms), planned length, wall
   distances and the transverse / sagittal angles beside the published morphometry
   (anatomy/morphometry.py).

Timings (SSM build per level, planning per vertebra) come from the build
records. Writes benchmarks/out/plan.json and prints Markdown tables.

    python benchmarks/bench_plan.py [--subjects 6] [--levels T2,T5,T8,T11,L1,L3,L5] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.anatomy.morphometry import morphometry
from xspine_data.anatomy.phantom import PhantomSpec, make_phantom
from xspine_data.example import fetch_example_ct
from xspine_data.geometry.voxels import cylinder_outside_mask
from xspine_data.pipeline import build
from xspine_data.store import Store

REPO = Path(__file__).resolve().parents[1]


def phantom_manifest(path: Path, subjects: int, levels: list[str]) -> None:
    rows = []
    for i in range(subjects):
        for lv in levels:
            seed = 101 + i
            rows.append(
                {"subject": f"ph{seed}-{lv}", "ct": f"phantom:seed={seed},levels={lv}", "seg": "", "dataset": "phantom"}
            )
        lv = levels[i % len(levels)]
        rows.append(
            {
                "subject": f"fx{201 + i}-{lv}",
                "ct": f"phantom:seed={201 + i},levels={lv},fracture={lv}:wedge:2",
                "seg": "",
                "dataset": "fractured",
            }
        )
    pd.DataFrame(rows).to_csv(path, index=False)


def truth_errors(store: Store) -> pd.DataFrame:
    traj = store.read_table("trajectories").to_pandas()
    subjects = store.read_table("subjects").to_pandas().set_index("subject")
    vert = store.read_table("vertebrae").to_pandas()
    out = []
    for sid, rows in traj.groupby("subject", observed=True):
        src = subjects.loc[sid, "source"]
        if not str(src).startswith("phantom:"):
            continue
        truth = make_phantom(PhantomSpec.from_uri(src)).truth
        g = store.open_object("import", subjects.loc[sid, "key"])
        labels, affine = np.asarray(g["labels"][...]), np.asarray(g.attrs["affine"])
        for r in rows.itertuples():
            tr = truth["levels"][r.level]["pedicles"][r.side]
            label = int(vert[(vert.subject == sid) & (vert.level == r.level)].label.iloc[0])
            outside = np.nan
            if r.accepted:
                d = np.asarray(r.direction)
                start = np.asarray(r.entry_mm) + r.dock_depth_mm * d
                outside = cylinder_outside_mask(labels == label, affine, start, np.asarray(r.target_mm), 1.0)
            out.append(
                {
                    "subject": sid,
                    "dataset": r.dataset,
                    "level": r.level,
                    "side": r.side,
                    "accepted": bool(r.accepted),
                    "entry_err_mm": float(np.linalg.norm(np.asarray(r.entry_mm) - tr["entry"])),
                    "angle_err_deg": float(np.degrees(np.arccos(np.clip(np.dot(r.direction, tr["direction"]), -1, 1)))),
                    "isthmus_width_err_mm": float(r.isthmus_width_mm - tr["isthmus_width_mm"]),
                    "cylinder_outside_share": outside,
                    "mean_wall_mm": r.mean_wall_mm,
                    "reason": r.reason,
                }
            )
    return pd.DataFrame(out)


def stage_seconds(store: Store, stage: str, last_only: bool = False) -> pd.DataFrame:
    rows = []
    records = store.build_records()
    for rec in records[-1:] if last_only else records:
        for e in store.read_json(rec)["stages"].get(stage, {}).get("built", []):
            rows.append({"unit": e["unit"], "level": e["level"], "seconds": e["seconds"]})
    return pd.DataFrame(rows, columns=["unit", "level", "seconds"])


REAL_SUBJECTS = {"cxr": ("cxr.nii.gz", "mask.nii.gz", "diffdrr"), "lumbar": ("ct.nii.gz", "mask.nii.gz", "totalseg")}


def real_per_level(traj: pd.DataFrame) -> pd.DataFrame:
    """Per level of one real CT: pedicles accepted, and the plans beside the published morphometry."""
    traj = traj.assign(level=traj["level"].astype(str))
    per = traj.groupby("level", sort=False).agg(
        accepted=("accepted", "sum"),
        pedicles=("accepted", "size"),
        length_mm=("length_mm", "mean"),
        mean_wall_mm=("mean_wall_mm", "mean"),
        transverse_deg=("transverse_deg", "mean"),
        sagittal_deg=("sagittal_deg", "mean"),
        isthmus_width_mm=("isthmus_width_mm", "mean"),
        ssm_rmse_mm=("ssm_rmse_mm", "mean"),
    )
    per["ref_transverse_deg"] = [morphometry(lv).transverse_deg for lv in per.index]
    per["ref_sagittal_deg"] = [morphometry(lv).sagittal_deg for lv in per.index]
    per["ref_pedicle_width_mm"] = [morphometry(lv).pedicle_width for lv in per.index]
    return per


def real_ct(name: str, store_root: Path, workers: int) -> dict:
    """Plan one of the two real val CTs with the default pipeline (in a store of its own beside the
    phantoms'; the shape models are the packaged ones) and report it per level."""
    files = fetch_example_ct(None, name)  # data/example-ct, data/example-lumbar (or $XSPINE_EXAMPLE_DIR)
    ct, seg, dataset = REAL_SUBJECTS[name]
    manifest = store_root.parent / f"plan-{name}.csv"
    # absolute: a manifest's relative paths are read from its own folder
    row = {"subject": name, "ct": str(files[ct].resolve()), "seg": str(files[seg].resolve()), "dataset": dataset}
    pd.DataFrame([row]).to_csv(manifest, index=False)
    root = store_root.parent / f"plan-{name}-store"
    t = time.perf_counter()
    build(str(manifest), None, str(root), until="plan", workers=workers)
    seconds = time.perf_counter() - t
    st = Store(root)
    traj = st.read_table("trajectories").to_pandas()
    per = real_per_level(traj)
    print(f"\n## real CT {name}: {int(traj.accepted.sum())} of {len(traj)} pedicles accepted\n")
    print(per.round(1).to_string())
    reasons = traj.loc[~traj.accepted, ["level", "side", "reason"]]
    print(reasons.to_string())
    rp = stage_seconds(st, "plan", last_only=True)
    return {
        "per_level": per.round(2).reset_index().to_dict("records"),
        "accepted": int(traj.accepted.sum()),
        "pedicles": int(len(traj)),
        "rejections": reasons.astype(str).to_dict("records"),
        "build_s": seconds,
        "plan_seconds_per_vertebra": {"median": float(rp.seconds.median()), "max": float(rp.seconds.max())},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--levels", default="T2,T5,T8,T11,L1,L3,L5")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--store", default="benchmarks/out/plan-store")
    ap.add_argument("--out", default="benchmarks/out/plan.json")
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args()
    store_root = Path(args.store)
    store_root.mkdir(parents=True, exist_ok=True)
    levels = args.levels.split(",")
    manifest = store_root.parent / "plan-phantoms.csv"
    phantom_manifest(manifest, args.subjects, levels)
    t = time.perf_counter()
    res = build(str(manifest), None, str(store_root), until="plan", workers=args.workers)
    wall_ph = time.perf_counter() - t
    st = Store(store_root)
    err = truth_errors(st)
    normal = err[err.dataset == "phantom"]
    within = normal.accepted & (normal.entry_err_mm <= 1.5) & (normal.angle_err_deg <= 3.0)
    summary = {
        "phantom_pedicles": int(len(normal)),
        "planned_within_1.5mm_3deg": float(within.mean()),
        "accepted": float(normal.accepted.mean()),
        "entry_err_mm": {
            "median": float(normal.entry_err_mm.median()),
            "p95": float(normal.entry_err_mm.quantile(0.95)),
            "max": float(normal.entry_err_mm.max()),
        },
        "angle_err_deg": {
            "median": float(normal.angle_err_deg.median()),
            "p95": float(normal.angle_err_deg.quantile(0.95)),
            "max": float(normal.angle_err_deg.max()),
        },
        "accepted_with_cylinder_outside_mask": int((err.accepted & (err.cylinder_outside_share > 0)).sum()),
        "fractured": {
            "pedicles": int((err.dataset == "fractured").sum()),
            "accepted": float(err[err.dataset == "fractured"].accepted.mean()),
            "entry_err_mm_median": float(err[err.dataset == "fractured"].entry_err_mm.median()),
            "angle_err_deg_median": float(err[err.dataset == "fractured"].angle_err_deg.median()),
        },
        "build_ok": res.ok,
        "build_s": wall_ph,
    }
    print("## phantoms\n")
    print(
        normal.groupby("level", observed=True)[["accepted", "entry_err_mm", "angle_err_deg", "isthmus_width_err_mm"]]
        .mean()
        .round(2)
        .to_string()
    )
    print(json.dumps(summary, indent=1))
    ssm_s = stage_seconds(st, "ssm")
    plan_s = stage_seconds(st, "plan")
    out = {
        "phantoms": summary,
        "ssm_seconds_per_level": ssm_s.set_index("level")["seconds"].to_dict(),
        "plan_seconds_per_vertebra": {"median": float(plan_s.seconds.median()), "max": float(plan_s.seconds.max())},
    }
    if not args.skip_real:
        out["real"] = {name: real_ct(name, store_root, args.workers) for name in ("cxr", "lumbar")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=float))
    err.to_csv(Path(args.out).with_suffix(".phantoms.csv"), index=False)
    print(json.dumps({k: v for k, v in out.items() if k != "real"}, indent=1, default=float))


if __name__ == "__main__":
    main()
