"""``xspine-model dagger``: train, roll out, correct, retrain on the union, round after round.

Round 0 is a policy trained on the expert episodes of the train split (or
a given checkpoint, ``start``). Round k >= 1 builds the corrections of
round k-1's best checkpoint (the ``corrections`` stage: the policy's own
rollouts on the train subjects from fresh starts, each visited pose
labelled with the expert's chunk), then trains on the expert episodes plus
the corrections of every earlier round, starting from round k-1's weights
(``round_epochs`` epochs; ``warm = False`` trains each round from scratch
for the config's epochs). Every round is evaluated on the val split. The
corrections' rollouts and the val evaluations run with the run config's
rollout settings (ACT's ``[model] ensemble_m`` and ``probe_mm``), in every
round, a given start too: its copy as round 0 takes them.

    RUN/dagger.json       the settings (a resumed run must be given the same)
    RUN/round-K/          round K's run folder (``train``), its val eval (val.parquet)
    RUN/rounds.parquet    one row per finished round (docs/tables.md, "DAgger rounds")

Resumable at any point: a finished round is reused, a killed training
resumes from its last epoch, built corrections are store objects (reused
by key), and an interrupted eval continues its table.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from xspine_data.errors import ConfigError, XspineError
from xspine_data.store.tables import table_schema, to_table

from ..config import RunConfig
from ..training import checkpoint

ROUNDS_SCHEMA = table_schema(
    "dagger_rounds",
    [
        ("round", pa.int32(), "0: trained on the expert episodes; k: plus the corrections of rounds 0..k-1"),
        ("policy_digest", pa.string(), "sha256 of the round's best checkpoint"),
        ("corrections", pa.int32(), "correction episodes it trained on (all earlier rounds)"),
        ("correction_steps", pa.int32(), "their labelled poses"),
        ("beta", pa.float64(), "the expert's share in the rollouts of the corrections this round added"),
        ("epochs", pa.int32(), "epochs trained this round"),
        ("samples", pa.int64(), "training samples drawn this round"),
        ("train_seconds", pa.float64(), "wall time of the round's training (0 for a given start)"),
        ("corrections_seconds", pa.float64(), "wall time of building the corrections it added"),
        ("val_rollouts", pa.int32(), "rollouts of its val evaluation"),
        ("val_acceptable_pct", pa.float64(), "acceptable (grade A or B) on val, %"),
        ("val_complete_pct", pa.float64(), "complete on val (acceptable, at the planned depth), % (nan: not graded)"),
        ("val_entry_mm", pa.float64(), "mean entry error on val, mm (rollouts that entered)"),
        ("val_angle_deg", pa.float64(), "mean angle error on val, degrees"),
        ("val_not_inserted_pct", pa.float64(), "val rollouts that never entered the bone, %"),
    ],
    "one row per finished DAgger round (xspine-model dagger)",
)


@dataclasses.dataclass(frozen=True)
class DaggerSettings:
    """rounds : the last round (0..rounds); repeats : correction rollouts per train trajectory
    and round; beta : the expert's share in those rollouts; round_epochs : epochs per round
    after the first (warm start); round_lr : their learning rate (0: the config's; a trained
    policy is fine-tuned, so lower is safer); warm : start each round from the last one's weights;
    eval_repeats : val rollouts per trajectory; seed : of the corrections' and eval's cases;
    start : a checkpoint to take as round 0 instead of training it (""); round_keep : which
    epoch of a round after the first is its policy ("val": the lowest loss on the val split's
    expert windows, "last": the final epoch; those windows are the expert's states, which a
    round's corrections are trained away from); shots : the shot budget of the corrections'
    rollouts and of the val evaluations (0: unlimited), to train with the budget evaluated at."""

    rounds: int = 3
    repeats: int = 1
    beta: float = 0.0
    round_epochs: int = 5
    round_lr: float = 0.0
    warm: bool = True
    eval_repeats: int = 1
    seed: int = 0
    start: str = ""
    round_keep: str = "val"
    shots: int = 0

    def __post_init__(self):
        whole = (("rounds", 0), ("repeats", 1), ("round_epochs", 1), ("eval_repeats", 1), ("seed", 0), ("shots", 0))
        for name, lo in whole:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"Expected a whole number >= {lo} for {name}. Got {v!r} instead.", option=name)
        if not 0.0 <= float(self.beta) <= 1.0:
            raise ConfigError(f"Expected beta in [0, 1]. Got {self.beta!r} instead.", option="beta")
        if self.round_keep not in ("val", "last"):
            raise ConfigError(
                f'Expected round_keep "val" or "last". Got {self.round_keep!r} instead.', option="round_keep"
            )
        if isinstance(self.round_lr, bool) or not isinstance(self.round_lr, (int, float)) or self.round_lr < 0:
            raise ConfigError(f"Expected round_lr >= 0. Got {self.round_lr!r} instead.", option="round_lr")


def round_config(cfg: RunConfig, s: DaggerSettings, k: int, digests: list[str], previous: Path | None) -> RunConfig:
    """Round k's run config: the corrections of ``digests``, warm-started from ``previous``."""
    train = dataclasses.replace(cfg.train, corrections=tuple(digests))
    if k > 0:
        train = dataclasses.replace(train, keep=s.round_keep)
    if k > 0 and s.warm:
        train = dataclasses.replace(train, init_from=str(previous), epochs=s.round_epochs)
        if s.round_lr:
            train = dataclasses.replace(train, lr=float(s.round_lr), backbone_lr=float(s.round_lr))
    return dataclasses.replace(cfg, name=f"{cfg.name}-round-{k}", train=train)


def dagger(
    store_root: str,
    cfg: RunConfig,
    out: str,
    settings: DaggerSettings,
    workers: int | None = None,
    progress: bool = False,
    log=print,
) -> list[dict]:
    """Run (or resume) the rounds; returns the rounds table's rows."""
    from ..evaluation.evaluate import evaluate
    from ..training.train import train
    from . import corrections as corr

    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    _check_settings(run / "dagger.json", cfg, settings)
    rows = _read_rows(run / "rounds.parquet")
    done = {r["round"] for r in rows}
    digests: list[str] = []
    previous: Path | None = None
    m = getattr(cfg.model, "ensemble_m", None)  # the run config's, for every round (None: each policy's own)
    for k in range(settings.rounds + 1):
        folder = run / f"round-{k}"
        best = folder / "checkpoints" / "best.safetensors"
        added_seconds, beta = 0.0, settings.beta if k else 1.0
        if k > 0:  # the corrections of the last round's policy
            t0 = time.perf_counter()
            res = corr.build(
                store_root, previous, workers=workers, round=k, beta=settings.beta, repeats=settings.repeats,
                seed=settings.seed, m=m, shots=settings.shots,
            )  # fmt: skip
            added_seconds = time.perf_counter() - t0
            failed = [u for u in res.plan.units if u.status == "failed"]
            if failed:
                raise XspineError(
                    f"round {k}: {len(failed)} correction rollouts failed, e.g. {failed[0].name}: {failed[0].error}"
                )
            digests.append(res.plan.params_of(corr.NAME).policy_digest)
            log(
                f"round {k}: corrections of round {k - 1}: {len(res.plan.units)} rollouts "
                f"({sum(u.status == 'cached' for u in res.plan.units)} reused) in {added_seconds:.0f} s"
            )
        rcfg = round_config(cfg, settings, k, digests, previous)
        if k == 0 and settings.start:
            _adopt(Path(settings.start), folder, cfg.model)
        elif not (folder / "summary.json").exists():
            log(f"round {k}: training {rcfg.train.epochs} epochs" + (f" from round {k - 1}" if previous else ""))
            train(store_root, str(folder), rcfg, resume=True, progress=progress)
        train_seconds = _train_seconds(folder)
        if k not in done:
            evals = evaluate(
                store_root, None, split="val", run=str(folder), seed=settings.seed, repeats=settings.eval_repeats,
                m=m, out=str(folder / "val.parquet"), resume=True, progress=progress, shots=settings.shots or None,
                params={"split": "val", "repeats": settings.eval_repeats, "seed": settings.seed}
                | ({"shots": settings.shots} if settings.shots else {}),
            )  # fmt: skip
            rows.append(_round_row(k, best, digests, store_root, beta, rcfg, train_seconds, added_seconds, evals))
            rows.sort(key=lambda r: r["round"])
            _write_rows(rows, run / "rounds.parquet")
            r = rows[-1]
            log(
                f"round {k}: val {r['val_acceptable_pct']:.1f} % acceptable, {r['val_complete_pct']:.1f} % complete "
                f"of {r['val_rollouts']} "
                f"(not inserted {r['val_not_inserted_pct']:.1f} %)"
            )
        previous = best
    return rows


def _adopt(start: Path, folder: Path, model_cfg) -> None:
    """Take a trained checkpoint (or run folder) as round 0, with the run config's rollout-only
    model settings (``checkpoint.replace_rollout_settings``); a start whose network differs from
    the config's is refused by round 1's warm start."""
    path = start / "checkpoints" / "best.safetensors" if start.is_dir() else start
    if not path.is_file():
        raise ConfigError(f"Expected a checkpoint or run folder to start from. Got {start}.", option="start")
    best = folder / "checkpoints" / "best.safetensors"
    if not best.exists():
        best.parent.mkdir(parents=True, exist_ok=True)
        tmp = best.with_name("adopted.tmp")
        shutil.copyfile(path, tmp)
        if getattr(model_cfg, "ROLLOUT_ONLY", ()):
            checkpoint.replace_rollout_settings(tmp, model_cfg)
        tmp.replace(best)
        (folder / "summary.json").write_text(json.dumps({"adopted": str(path.resolve())}))


def _train_seconds(folder: Path) -> float:
    log = folder / "log.csv"
    if not log.exists():
        return 0.0
    import pandas as pd

    return float(pd.read_csv(log)["seconds"].sum())


def _round_row(k, best, digests, store_root, beta, rcfg, train_seconds, corr_seconds, evals) -> dict:
    from xspine_data.dataset import Episodes

    from .corrections import file_digest

    eps = Episodes(store_root, split="train", corrections=digests) if digests else None
    corr_rows = [r for r in eps.rows.values() if r["stage"] == "corrections"] if eps else []
    n = len(evals)
    entered = [e for e in evals if e["inserted"]]
    adopted = k == 0 and train_seconds == 0.0
    return {
        "round": k,
        "policy_digest": file_digest(best),
        "corrections": len(corr_rows),
        "correction_steps": sum(int(r["steps"]) for r in corr_rows),
        "beta": beta,
        "epochs": 0 if adopted else rcfg.train.epochs,
        "samples": 0 if adopted else rcfg.train.epochs * rcfg.train.samples_per_epoch,
        "train_seconds": train_seconds,
        "corrections_seconds": corr_seconds,
        "val_rollouts": n,
        "val_acceptable_pct": 100.0 * sum(e["acceptable"] for e in evals) / max(n, 1),
        "val_complete_pct": 100.0 * sum(e["complete"] for e in evals) / max(n, 1),
        "val_entry_mm": sum(e["entry_mm"] for e in entered) / max(len(entered), 1) if entered else float("nan"),
        "val_angle_deg": sum(e["angle_deg"] for e in entered) / max(len(entered), 1) if entered else float("nan"),
        "val_not_inserted_pct": 100.0 * (n - len(entered)) / max(n, 1),
    }


def _check_settings(path: Path, cfg: RunConfig, s: DaggerSettings) -> None:
    """Record the run's settings, or refuse other ones than those recorded (naming them, dotted).
    A setting the record lacks (one a newer xspine added) is taken as given; ``rounds`` may change
    (more rounds extend the run, the finished ones reused), and the record then says the new one."""
    record = {"config": cfg.to_dict(), "settings": dataclasses.asdict(s)}
    text = json.dumps(record, indent=1, sort_keys=True)
    if path.exists():
        earlier, now = _flat(json.loads(path.read_text())), _flat(json.loads(text))
        changed = sorted(
            k for k in earlier if k != "settings.rounds" and (earlier[k] != now.get(k, earlier[k]) or k not in now)
        )
        if changed:
            raise ConfigError(
                f"{path}: this DAgger run was started with other settings ({', '.join(changed)}); "
                "give the same ones to resume, or a new --out"
            )
        if earlier.get("settings.rounds") == s.rounds:
            return
    path.write_text(text)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _read_rows(path: Path) -> list[dict]:
    """The finished rounds; those of a table written before complete insertions were graded get nan."""
    return [{"val_complete_pct": float("nan"), **r} for r in pq.read_table(path).to_pylist()] if path.exists() else []


def _write_rows(rows: list[dict], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(to_table(ROUNDS_SCHEMA, rows), tmp)
    tmp.replace(path)
