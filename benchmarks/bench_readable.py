"""How much of the expert's next action a landmark read-out tells: a small MLP probe, per phase.

On seeded random frames of one phase (train split to fit, val split to score), the inputs are
what a landmark run reads in every view (each landmark's pixel and visibility, ``detected``)
or the true landmark pixels and visibility projected from the stored poses and plan
(``true``, the best any detector could give), and the same two as ACT's geometry token
(``geometry`` and ``geometry-true``: the landmarks triangulated through the views' matrices and
seen in the cannula's frame, ``policies.act.geometry``); the target is the stored expert action's motion
dims (dp, dw, dd). A two-layer MLP (256 units) is fitted with L1 on standardised targets; the
score is the mean absolute error per dimension on the val frames, beside the
predict-the-train-mean baseline. A dimension the probe cannot bring below the baseline is not
told by one frame's landmarks at all; the gap between ``true`` and the baseline is what a
perfect detector could give a single-frame policy. It compares label schemes
(``[episodes] profile``) on the same frames' geometry, and tells an ACT that stays at the
baseline (``xspine-model diagnose``) from one that lacks the information.

    XSPINE_THREADS=1 python benchmarks/bench_readable.py --store STORE --landmarks runs/landmarks \\
        --phase navigation --out benchmarks/out/readable-STORE.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from xspine_data.dataset import Episodes
from xspine_data.motion import ACTION_NAMES, PHASES
from xspine_data.threads import cap_threads
from xspine_model.policies.act import geometry
from xspine_model.training import checkpoint

INPUTS = ("detected", "true", "geometry", "geometry-true")


def _geometry(uv: np.ndarray, vis: np.ndarray, P: np.ndarray, views: tuple, shaft_mm: float) -> np.ndarray:
    lat = next(i for i, v in enumerate(views) if v.startswith("lat"))
    t = torch.from_numpy
    return geometry.features(t(uv)[None], t(np.asarray(vis, float))[None], t(P)[None], lat, shaft_mm)[0].numpy()


def frames(store: str, split: str, n: int, seed: int, phase: int, detector) -> dict[str, np.ndarray]:
    """n frames of ``phase``: detected and true read-outs (V K 2 pixels over the width, V K
    visibilities), their geometry features, and the expert's motion dims."""
    eps = Episodes(store, split=split)
    rng = np.random.default_rng([seed, phase])
    out: dict[str, list] = {k: [] for k in (*INPUTS, "action")}
    while len(out["action"]) < n:
        ep = eps.open(eps.ids[int(rng.integers(len(eps)))])
        idx = np.flatnonzero(ep.phase == phase)
        if not len(idx):
            continue
        t = int(rng.choice(idx))
        sel = [ep.views.index(v) for v in detector.views]
        width = ep.images_at(t).shape[-1]
        uv, vis = detector.detect(ep.images_at(t)[sel], int(ep.actions[0, 10]), str(ep.attrs["level"]))
        tuv, tvis = ep.landmarks(t, detector.cfg.shaft_mm)
        out["detected"].append(np.concatenate([uv.ravel() / width, vis.ravel()]))
        out["true"].append(np.concatenate([tuv[sel].ravel() / width, tvis[sel].ravel()]))
        P, shaft = ep.projections[sel], detector.cfg.shaft_mm
        out["geometry"].append(_geometry(uv, vis, P, detector.views, shaft))
        out["geometry-true"].append(_geometry(tuv[sel], tvis[sel], P, detector.views, shaft))
        out["action"].append(ep.actions[t, :7])
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def probe(x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray, iters: int, batch: int, seed: int):
    """Val MAE per dim of an MLP fitted on (x, y) with L1 on standardised targets."""
    torch.manual_seed(seed)
    mu, sd = y.mean(0), y.std(0) + 1e-9
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, y.shape[1]),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    tx, ty = torch.from_numpy(x), torch.from_numpy((y - mu) / sd)
    g = torch.Generator().manual_seed(seed)
    for _ in range(iters):
        i = torch.randint(0, len(tx), (batch,), generator=g)
        loss = (net(tx[i]) - ty[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(torch.from_numpy(xv)).numpy() * sd + mu
    return np.abs(pred - yv).mean(0), np.abs(y.mean(0) - yv).mean(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--landmarks", required=True, help="a landmark run folder (its detector reads the frames)")
    ap.add_argument("--phase", default="navigation", choices=PHASES)
    ap.add_argument("--frames", type=int, default=3000, help="train frames (val: a fifth)")
    ap.add_argument("--iters", default="2560x16,3000x128", help="comma-separated ITERSxBATCH budgets")
    ap.add_argument("--out", default=None, help="JSON of the figures")
    a = ap.parse_args()
    cap_threads()
    detector, _, _ = checkpoint.load(Path(a.landmarks) / "checkpoints" / "best.safetensors")
    phase = PHASES.index(a.phase)
    t0 = time.perf_counter()
    train = frames(a.store, "train", a.frames, 0, phase, detector)
    val = frames(a.store, "val", max(1, a.frames // 5), 1, phase, detector)
    result = {"store": a.store, "phase": a.phase, "frames": a.frames, "read_seconds": time.perf_counter() - t0,
              "dims": list(ACTION_NAMES[:7]), "rows": []}  # fmt: skip
    for budget in a.iters.split(","):
        iters, batch = (int(v) for v in budget.split("x"))
        for inputs in INPUTS:
            err, base = probe(train[inputs], train["action"], val[inputs], val["action"], iters, batch, 0)
            row = {"inputs": inputs, "iters": iters, "batch": batch, "mae": err.astype(float).round(4).tolist(),
                   "baseline": base.astype(float).round(4).tolist()}  # fmt: skip
            result["rows"].append(row)
            print(json.dumps(row), flush=True)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
