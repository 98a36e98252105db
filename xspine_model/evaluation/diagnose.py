"""``xspine-model diagnose``: where a trained policy stands, open loop, on stored episodes.

On seeded random frames of the train split and of a held-out split (each row names the frame's
subject and level). The train frames and the baseline come from the run's own training store:
the store diagnosed when it has a train split, else ``train_store`` or the store the run's
``config.json`` records. So a store of held-out CTs (the real example CT's own store, whose one
subject is test by its ``hold_out`` tag) is diagnosed beside the run's training data whatever
split its subjects drew (``--split all``: every subject of the store):

- **actions** (any kind): the policy's first action for the frame (a fresh
  rollout state: stateful policies such as the landmark policy answer as at
  their first step) against the stored expert action, as the mean absolute
  error per action dimension and phase, beside the predict-the-phase's-mean
  baseline (the train split's mean action in that frame's phase). Error at
  or above the baseline means that dimension was not learnt beyond knowing
  the phase. ``actions.parquet``,
  ``actions.png``.
- **landmarks** (kind ``landmarks``): pixel error per landmark and view
  where the landmark is visible, the share of views whose visibility was
  called right, and the triangulated 3-D error in mm (with the residual
  the policy takes for its confidence). ``landmarks.parquet``,
  ``landmarks.png``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.dataset import LANDMARKS, Episodes
from xspine_data.errors import InputError
from xspine_data.motion import ACTION_NAMES, PHASES
from xspine_data.store import Store

from ..policies import Observation


def _frames(eps: Episodes, n: int, seed: int) -> list[tuple[str, int]]:
    if not len(eps):
        raise InputError(
            "no episodes in this split (see the store's splits table)", file=eps.store.table_path("episodes")
        )
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        eid = eps.ids[int(rng.integers(len(eps)))]
        out.append((eid, int(rng.integers(int(eps.rows[eid]["steps"])))))
    return out


def diagnose(
    run: str,
    store: str,
    split: str = "val",
    out: str = "diagnose",
    frames: int = 200,
    seed: int = 0,
    train_store: str | None = None,
) -> dict[str, pd.DataFrame]:
    """Write the tables and figures into ``out``; returns the tables. ``split`` "all": every
    episode of ``store``; ``train_store``: the store whose train split the policy is compared
    with (see the module docstring for the default)."""
    from .evaluate import make_policy

    policy = make_policy(None, run)
    held = Episodes(store, split=None if split == "all" else split)
    if not len(held):
        raise InputError(f"diagnose needs episodes in the split {split!r}", file=held.store.table_path("episodes"))
    train_root = training_store(run, store, train_store)
    train = Episodes(train_root, split="train")
    if not len(train):
        raise InputError(
            "diagnose needs the train split the run is compared with (give --train-store, the run's own store)",
            file=train.store.table_path("episodes"),
        )
    mean = phase_means(train)
    action_rows, mark_rows = [], []
    same = train_root == store and split == "train"
    for name, eps in [("train", train)] + ([] if same else [(split, held)]):
        for eid, t in _frames(eps, frames, seed):
            ep = eps.open(eid)
            where = {"subject": str(ep.attrs["subject"]), "level": str(ep.attrs["level"])}
            sel = [ep.views.index(v) for v in policy.views]
            side = int(ep.actions[0, 10])
            obs = Observation(t, ep.images_at(t)[sel], ep.projections[sel], tuple(policy.views), side, where["level"])
            policy.reset()
            a = policy.chunk(obs)[0]
            truth = ep.actions[t]
            phase = PHASES[int(ep.phase[t])]
            for d, dim in enumerate(ACTION_NAMES[:7]):
                action_rows.append(
                    {
                        "split": name,
                        **where,
                        "phase": phase,
                        "dim": dim,
                        "error": abs(a[d] - truth[d]),
                        "baseline": abs(mean[int(ep.phase[t])][d] - truth[d]),
                    }
                )
            if policy.cfg.kind == "landmarks":
                mark_rows += [{**r, **where} for r in _landmark_rows(policy, ep, t, sel, obs, name)]
    tables = {"actions": pd.DataFrame(action_rows)}
    if mark_rows:
        tables["landmarks"] = pd.DataFrame(mark_rows)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    for key, df in tables.items():
        df.to_parquet(folder / f"{key}.parquet", index=False)
    _plot(tables, folder)
    return tables


def training_store(run: str, store: str, given: str | None) -> str:
    """The store whose train split ``run`` is diagnosed beside: ``given``; else ``store`` when it has
    train episodes; else the store the run's ``config.json`` records, when it still exists."""
    if given:
        return given
    if len(Episodes(store, split="train")):
        return store
    folder = Path(run) if Path(run).is_dir() else Path(run).parent
    try:
        recorded = json.loads((folder / "config.json").read_text()).get("store")
    except (OSError, ValueError):
        recorded = None
    if recorded and Store(recorded).exists():
        return recorded
    raise InputError(
        "no train split to compare with: the store has none and the run records no store that exists "
        "(give --train-store, the run's own store)",
        file=str(Path(store) / "manifests" / "episodes.parquet"),
    )


def phase_means(eps: Episodes) -> np.ndarray:
    """(phases, action dim) the mean stored action of each phase over ``eps`` (the baseline; a
    phase no episode has gets the overall mean)."""
    actions, phases = zip(*((ep.actions, ep.phase) for ep in map(eps.open, eps.ids)))
    a, ph = np.concatenate(actions), np.concatenate(phases)
    return np.stack([a[ph == k].mean(axis=0) if (ph == k).any() else a.mean(axis=0) for k in range(len(PHASES))])


def _landmark_rows(policy, ep, t: int, sel: list[int], obs: Observation, split: str) -> list[dict]:
    uv_true, vis_true = ep.landmarks(t, policy.cfg.shaft_mm)
    uv_true, vis_true = uv_true[sel], vis_true[sel]
    uv, p = policy.detect(obs.images, obs.side, obs.level)
    located = policy.locate(obs)
    points = ep.landmark_points(t, policy.cfg.shaft_mm)
    rows = []
    for k, mark in enumerate(LANDMARKS):
        tri = located[k].tri
        for v, view in enumerate(policy.views):
            rows.append(
                {
                    "split": split,
                    "landmark": mark,
                    "view": view,
                    "visible": bool(vis_true[v, k]),
                    "visibility_right": bool((p[v, k] > policy.cfg.vis_threshold) == vis_true[v, k]),
                    "pixel_error": float(np.linalg.norm(uv[v, k] - uv_true[v, k])) if vis_true[v, k] else np.nan,
                    "error_mm": float(np.linalg.norm(tri.point - points[k])) if tri is not None else np.nan,
                    "residual_mm": tri.residual_mm if tri is not None else np.nan,
                }
            )
    return rows


def summaries(tables: dict[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
    """The tables as a person reads them: mean errors per split, phase and dimension (and per landmark and view)."""
    out = {
        "actions": tables["actions"]
        .groupby(["split", "phase", "dim"], observed=True)[["error", "baseline"]]
        .mean()
        .unstack("dim")
    }
    if "landmarks" in tables:
        lm = tables["landmarks"]
        px = lm.groupby(["split", "landmark", "view"], observed=True)["pixel_error"].mean().unstack("view")
        mm = (
            lm.drop_duplicates(["split", "landmark", "error_mm", "residual_mm"])
            .groupby(["split", "landmark"], observed=True)[["error_mm", "residual_mm"]]
            .mean()
        )
        out["landmarks"] = px.join(mm)
    return out


def _plot(tables: dict[str, pd.DataFrame], folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = tables["actions"]
    splits = list(dict.fromkeys(df["split"]))
    fig, axes = plt.subplots(1, len(splits), figsize=(5 * len(splits), 3.2), dpi=100, squeeze=False)
    for ax, name in zip(axes[0], splits):
        g = df[df["split"] == name].groupby("dim", sort=False)[["error", "baseline"]].mean()
        x = np.arange(len(g))
        ax.bar(x - 0.2, g["error"], 0.4, label="policy")
        ax.bar(x + 0.2, g["baseline"], 0.4, label="predict the phase's mean")
        ax.set_xticks(x, g.index, rotation=45)
        ax.set_title(f"open-loop |error|, {name}")
        ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "actions.png")
    plt.close(fig)
    if "landmarks" in tables:
        lm = tables["landmarks"]
        fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
        g = lm.groupby(["landmark", "split"], sort=False)["pixel_error"].mean().unstack("split")
        g.plot.bar(ax=ax, rot=0)
        ax.set_ylabel("mean pixel error (visible)")
        fig.tight_layout()
        fig.savefig(folder / "landmarks.png")
        plt.close(fig)
