"""A first domain-gap figure: a trained policy on "foreign" X-rays (DRRs rendered with other physics, written as
DICOM with their projection matrices, run through ``xspine-model run-xray``) against the same policy in the
simulator, on the same cases.

Cases: the test split's accepted trajectories x ``--repeats``, seeded as ``eval`` seeds them (seed 0): the
in-simulator eval and every foreign variant share each case's C-arm poses and cannula start, so the grades
differ by the imaging alone. Variants (``foreign.Physics``; the store's simulator is 100 kVp, 3 mm Al, no
blur, noise or gamma):

- ``same-physics``: the store's spectrum at twice the pixels, no blur, noise or gamma: what the real-image path
  itself costs (resampling, the water-equivalent cannula);
- ``80kVp-1Al``: another spectrum;
- ``blur+noise``: 1 px detector blur and Poisson noise at 2e4 photons per pixel;
- ``gamma-0.8``: a display gamma on the intensity;
- ``all``: all of them.

Resumable: each variant's rows go to OUT/<variant>.parquet after every case, and a rerun skips the cases
done. Prints the markdown table and writes OUT/domain-gap.parquet (one row per variant).

    XSPINE_THREADS=2 python benchmarks/bench_domain_gap.py --store cohort-store --run runs/landmarks \\
        --out bench-domain-gap
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.episode_scene import Target, Volumes, draw_start
from xspine_data.scenes import vertebra_frame
from xspine_data.store import Store
from xspine_data.threads import cap_threads
from xspine_model.evaluation.evaluate import _seed, evaluate, store_settings
from xspine_model.xray import run_xray
from xspine_model.xray.foreign import Physics, render_case


def variants(sim) -> dict[str, Physics]:
    px = 2 * sim.image_px
    same = Physics(kvp=sim.kvp, al_mm=sim.al_mm, image_px=px, blur_px=0.0, photons=0.0, gamma=1.0)
    return {
        "same-physics": same,
        "80kVp-1Al": dataclasses.replace(same, kvp=80.0, al_mm=1.0),
        "blur+noise": dataclasses.replace(same, blur_px=1.0, photons=2e4),
        "gamma-0.8": dataclasses.replace(same, gamma=0.8),
        "all": Physics(kvp=80.0, al_mm=1.0, image_px=px, blur_px=1.0, photons=2e4, gamma=0.8),
    }


def summary(name: str, df: pd.DataFrame) -> dict:
    ins = df[df["inserted"]]
    return {
        "variant": name,
        "rollouts": len(df),
        "acceptable_pct": 100.0 * df["acceptable"].mean(),
        "complete_pct": 100.0 * df["complete"].mean(),
        "grade_a_pct": 100.0 * (df["grade"] == "A").mean(),
        "entry_mm": float(ins["entry_mm"].mean()) if len(ins) else float("nan"),
        "angle_deg": float(ins["angle_deg"].mean()) if len(ins) else float("nan"),
        "not_inserted_pct": 100.0 * (~df["inserted"]).mean(),
    }


def plot(summ: pd.DataFrame, path: str, title: str) -> None:
    """Grades (acceptable, A) and errors (entry, angle) per variant, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2), dpi=120)
    x = np.arange(len(summ))
    left.bar(x - 0.2, summ["acceptable_pct"], 0.4, label="acceptable (A + B)", color="#3a7")
    left.bar(x + 0.2, summ["grade_a_pct"], 0.4, label="grade A", color="#27c")
    left.set_ylabel("% of rollouts")
    left.set_ylim(0, 105)
    right.bar(x - 0.2, summ["entry_mm"], 0.4, label="entry error, mm", color="#c84")
    right.bar(x + 0.2, summ["angle_deg"], 0.4, label="angle error, deg", color="#a5c")
    right.set_ylabel("mean over inserted rollouts")
    for ax in (left, right):
        ax.set_xticks(x, summ["variant"], rotation=20, fontsize=8)
        ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store")
    ap.add_argument("--run", help="trained run folder (its best checkpoint)")
    ap.add_argument("--out")
    ap.add_argument("--split", default="test")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--variants", default="", help="comma-separated subset of the variants (default all)")
    ap.add_argument("--limit", type=int, default=0, help="first N trajectories only (a quick look)")
    ap.add_argument("--figure", default="", help="write the bar chart here (e.g. docs/domain-gap.png)")
    ap.add_argument("--replot", nargs=2, metavar=("SUMMARY", "FIGURE"), help="redraw from OUT/domain-gap.parquet")
    a = ap.parse_args()
    if a.replot:
        plot(pd.read_parquet(a.replot[0]), a.replot[1], "the same cases in every pair of bars")
        return
    cap_threads()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    st = Store(a.store)
    sim, ep = store_settings(st)
    table = st.read_table("trajectories").to_pylist()
    rows = [r for r in table if r["accepted"] and r["split"] == a.split]
    rows = rows[: a.limit] if a.limit else rows
    by_vertebra: dict = {}
    for r in table:
        by_vertebra.setdefault((r["subject"], r["level"]), {})[r["side"]] = r
    sim_table = out / "simulator.parquet"
    t0 = time.time()
    evaluate(
        a.store,
        None,
        split=a.split,
        run=a.run,
        repeats=a.repeats,
        limit=a.limit or None,
        out=str(sim_table),
        resume=True,
    )
    print(f"simulator: {time.time() - t0:.0f} s", flush=True)
    chosen = variants(sim)
    if a.variants:
        chosen = {k: chosen[k] for k in a.variants.split(",")}
    volumes = Volumes()
    results = {"simulator": pd.read_parquet(sim_table)}
    for name, physics in chosen.items():
        path = out / f"{name}.parquet"
        done = pd.read_parquet(path).to_dict("records") if path.exists() else []
        finished = {(d["trajectory"], d["repeat"]) for d in done}
        t0 = time.time()
        for r in rows:
            vf = vertebra_frame(st, r["subject"], r["level"], by_vertebra[(r["subject"], r["level"])])
            for rep in range(a.repeats):
                if (r["trajectory"], rep) in finished:
                    continue
                seed = _seed(0, r["trajectory"], rep)
                start = draw_start(np.random.default_rng(seed), Target.of(r, vf), sim, ep, ep.init)
                case_dir = out / "cases" / name / r["trajectory"].replace("/", "_") / str(rep)
                vol = volumes.get(st, r["subject"], r["import_key"])
                images, matrices = render_case(st, r, start.offsets, sim, physics, seed, case_dir, volume=vol)
                res = run_xray(
                    a.run, images, matrices, str(r["level"]), r["side"], str(case_dir / "rollout"),
                    store=a.store, subject=r["subject"], seed=0, repeat=rep, gif=False,
                )  # fmt: skip
                done.append({k: v for k, v in res.items() if not isinstance(v, list)} | {"variant": name})
                pd.DataFrame(done).to_parquet(path)
        print(f"{name}: {time.time() - t0:.0f} s", flush=True)
        results[name] = pd.DataFrame(done)
    summ = pd.DataFrame([summary(k, v) for k, v in results.items()])
    summ.to_parquet(out / "domain-gap.parquet")
    if a.figure:
        plot(summ, a.figure, f"{Path(a.run).name}, {a.split} split, {len(rows) * a.repeats} rollouts per bar")
    print(f"\npolicy {a.run}, split {a.split}, {len(rows)} trajectories x {a.repeats}, seed 0\n")
    print("| images | rollouts | acceptable % | A % | entry mm | angle deg | not inserted % |")
    print("|---|---|---|---|---|---|---|")
    for s in summ.to_dict("records"):
        print(
            f"| {s['variant']} | {s['rollouts']} | {s['acceptable_pct']:.1f} | {s['grade_a_pct']:.1f} | "
            f"{s['entry_mm']:.2f} | {s['angle_deg']:.2f} | {s['not_inserted_pct']:.1f} |"
        )


if __name__ == "__main__":
    main()
