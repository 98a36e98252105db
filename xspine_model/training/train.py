"""Training ACT on an episode store: a run folder a person can read.

    RUN/config.json          the RunConfig (and the store it trained on)
    RUN/stats.json           normalisation statistics (train split only)
    RUN/log.csv              per epoch: step, train and val loss and the kind's loss parts
                             (ACT: l1, kl; landmarks: px, ce, vis), lr, seconds
    RUN/tensorboard/        the same scalars, when tensorboard is installed
    RUN/loss.png             the curves
    RUN/checkpoints/last.safetensors, best.safetensors (lowest val loss; [train] keep = "last": the last epoch)
    RUN/checkpoints/state.pt weights, optimizer, scheduler, epoch, rngs in one file (read with
                             weights_only=True): a crash between writes cannot mix epochs

AdamW with its own backbone learning rate, gradient clipping, a cosine (or
constant) schedule with warmup, validation each epoch, seeded. Data come
from the kind's ``dataset`` through a DataLoader (workers, prefetch); the
loss, the parameter groups and the statistics come from the kind too.
Several processes (``torchrun --nproc_per_node N``) train data-parallel
through DistributedDataParallel (gloo on CPU, NCCL on CUDA); each rank
takes every N-th sample and rank 0 writes the run folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import torch

from xspine_data.dataset import Episodes
from xspine_data.errors import NotFoundError
from xspine_data.store import Store

from ..config import RunConfig
from ..datasets.windows import ChunkDataset, dataset_digest, subject_share
from ..policies import build, kind_module, parameter_count
from . import checkpoint


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class _Shard(torch.utils.data.Sampler):
    """Every world-th window of the epoch starting at rank (the DDP share), as
    ``ChunkDataset`` indices that carry the epoch: persistent workers hold
    their own copy of the dataset, so the epoch must travel with the index."""

    def __init__(self, n: int, rank: int, world: int):
        per = -(
            -n // world
        )  # every rank the same count (wrapping round, as DistributedSampler pads): DDP steps pair up
        self.n, self.idx, self.epoch = n, [(rank + world * k) % n for k in range(per)], 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):
        return iter(self.epoch * self.n + i for i in self.idx)

    def __len__(self) -> int:
        return len(self.idx)


def _loader(ds: ChunkDataset, cfg: RunConfig, rank: int, world: int) -> torch.utils.data.DataLoader:
    workers = cfg.train.workers
    return torch.utils.data.DataLoader(
        ds,
        batch_size=cfg.train.batch,
        sampler=_Shard(len(ds), rank, world),
        num_workers=workers,
        persistent_workers=workers > 0,
        prefetch_factor=4 if workers > 0 else None,
        # spawn, not fork: this process already runs zarr's event-loop thread, which fork would copy half-alive
        multiprocessing_context="spawn" if workers > 0 else None,
        generator=torch.Generator().manual_seed(
            cfg.train.seed
        ),  # its seed draws leave the global rng (the CVAE's noise) alone
        drop_last=False,
    )


def train(
    store_root: str,
    out: str,
    cfg: RunConfig,
    resume: bool = False,
    episodes: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Train; returns the final summary (also in RUN/summary.json). ``episodes``
    restricts the train split to those ids (and validates on them too: overfitting tests)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = _device(cfg.train.device)
    if device.type == "cuda" and world > 1:  # one GPU per local process
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
    run = Path(out)
    ckpt_dir = run / "checkpoints"
    if rank == 0:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.train.seed)
    kind = kind_module(cfg.model.kind)
    store = Store(store_root)
    if episodes is None:
        expert_eps, train_eps, digest = train_split(store, cfg)
    else:
        expert_eps = Episodes(store)
        train_eps = Episodes(store, corrections=list(cfg.train.corrections))
        unknown = sorted(set(episodes) - set(train_eps.ids))
        if unknown:
            raise NotFoundError(f"Expected episode ids of this store. Got {unknown} instead.")
        train_eps.ids = expert_eps.ids = sorted(episodes)
        digest = "episodes:" + ",".join(sorted(episodes))
    resuming = resume and (ckpt_dir / "state.pt").exists()
    start = None  # a warm start: the weights and statistics of cfg.train.init_from
    if resuming:  # the run's own statistics, and only on the data it started on
        _, stats, meta = checkpoint.load(ckpt_dir / "last.safetensors", views=cfg.model.views)
        if meta.get("dataset_digest") != digest:
            raise checkpoint.CheckpointError(
                f"{ckpt_dir / 'last.safetensors'}: trained on dataset {meta.get('dataset_digest', '?')[:12]}, "
                f"the store's train split is now {digest[:12]}; start a new run"
            )
    elif cfg.train.init_from:
        start, stats, _ = checkpoint.load(cfg.train.init_from, views=cfg.model.views)
        if _network(start.cfg) != _network(cfg.model):
            raise checkpoint.CheckpointError(f"{cfg.train.init_from}: another model than this run's [model]")
    else:  # from the expert episodes only: every DAgger round normalises alike
        stats = kind.train_stats(expert_eps, cfg)
    train_ds = kind.dataset(
        store_root,
        "train" if episodes is None else None,
        cfg,
        stats,
        cfg.train.samples_per_epoch,
        cfg.train.seed,
        train_eps.ids,
        training=True,  # the run config's [augment] and corrections, if any; validation data never has them
    )
    val_ids = Episodes(store, split="val").ids if episodes is None else train_eps.ids
    val_ds = (
        kind.dataset(
            store_root,
            "val" if episodes is None else None,
            cfg,
            stats,
            cfg.train.val_samples,
            cfg.train.seed + 1,
            val_ids,
        )
        if val_ids
        else None
    )

    model = build(cfg.model, stats)
    if start is not None:
        model.load_state_dict(start.state_dict())
    elif not resuming and hasattr(kind, "initialise"):  # a fresh run's pretrained parts (ACT's backbone)
        kind.initialise(model, cfg)
    if hasattr(kind, "prepare"):  # what the kind computes once before its first epoch (ACT's backbone cache)
        kind.prepare(model, cfg, train_ds, val_ds, progress=progress and rank == 0)
    model = model.to(device)
    opt = torch.optim.AdamW(model.parameter_groups(cfg.train), weight_decay=cfg.train.weight_decay)
    steps_per_epoch = math.ceil(cfg.train.samples_per_epoch / (cfg.train.batch * world))
    total = steps_per_epoch * cfg.train.epochs

    def factor(step: int) -> float:
        if step < cfg.train.warmup_steps:
            return (step + 1) / cfg.train.warmup_steps
        if cfg.train.schedule == "constant":
            return 1.0
        return 0.5 * (1 + math.cos(math.pi * min(1.0, step / max(total, 1))))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    start_epoch, best, step = 0, float("inf"), 0
    if resuming:  # everything from state.pt, written in one piece after each epoch
        state = torch.load(ckpt_dir / "state.pt", weights_only=True, map_location=device)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start_epoch, best, step = int(state["epoch"]) + 1, float(state["best"]), int(state["step"])
        torch.set_rng_state(state["rng"].cpu())
        if device.type == "cuda" and "cuda_rng" in state:
            torch.cuda.set_rng_state(state["cuda_rng"].cpu(), device)
    net = _Loss(model, cfg.train)  # the loss through forward, so that DDP's hooks see it
    net = torch.nn.parallel.DistributedDataParallel(net) if world > 1 else net
    if rank == 0:
        (run / "config.json").write_text(
            json.dumps(
                {
                    **cfg.to_dict(),
                    "store": str(store_root),
                    "dataset_digest": digest,
                    "parameters": parameter_count(model),
                    "world_size": world,
                },
                indent=1,
            )
        )
        (run / "stats.json").write_text(json.dumps(stats.to_dict(), indent=1))
    log_path = run / "log.csv"
    parts = ("loss", *model.loss_parts)
    fields = ["epoch", "step", *[f"train_{k}" for k in parts], *[f"val_{k}" for k in parts], "lr", "seconds"]
    if rank == 0 and not (resuming and log_path.exists()):
        with open(log_path, "w", newline="") as f:
            csv.writer(f).writerow(fields)
    train_loader = _loader(train_ds, cfg, rank, world)
    board = None
    if rank == 0:
        try:  # TensorBoard when installed (optional): the same numbers as log.csv
            from torch.utils.tensorboard import SummaryWriter

            board = SummaryWriter(str(run / "tensorboard"))
        except ImportError:
            board = None
    bar = None
    if progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=(cfg.train.epochs - start_epoch) * steps_per_epoch, desc="train", unit="step")
    last = _last_logged(log_path) if resuming else {}
    for epoch in range(start_epoch, cfg.train.epochs):
        started = time.perf_counter()
        train_loader.sampler.set_epoch(epoch)
        net.train()
        sums = dict.fromkeys(parts, 0.0)
        n = 0
        for batch in train_loader:
            batch = {k: v.to(device) for k, v in batch.items()}
            loss, got = net(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            opt.step()
            sched.step()
            step += 1
            n += 1
            for k in sums:
                sums[k] += got[k]
            if bar is not None:
                bar.update(1)
                bar.set_postfix({k: f"{got[k]:.3f}" for k in parts[:2]})
        val = evaluate(model, val_ds, cfg, device) if val_ds is not None else dict.fromkeys(parts, float("nan"))
        last = {
            "epoch": epoch,
            "step": step,
            **{f"train_{k}": sums[k] / max(n, 1) for k in parts},
            **{f"val_{k}": val[k] for k in parts},
            "lr": sched.get_last_lr()[0],
            "seconds": time.perf_counter() - started,
        }
        if rank == 0:
            with open(log_path, "a", newline="") as f:
                csv.writer(f).writerow([last[k] for k in fields])
            if board is not None:
                for k in fields[2:]:
                    board.add_scalar(k, last[k], step)
            score = val["loss"] if math.isfinite(val["loss"]) else last["train_loss"]
            checkpoint.save(ckpt_dir / "last.safetensors", model, stats, digest, {"epoch": epoch, "step": step})
            if score < best or cfg.train.keep == "last":
                best = score
                checkpoint.save(
                    ckpt_dir / "best.safetensors",
                    model,
                    stats,
                    digest,
                    {"epoch": epoch, "step": step, "val_loss": score},
                )
            state = {
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "epoch": epoch,
                "best": best,
                "step": step,
                "rng": torch.get_rng_state(),
            }
            if device.type == "cuda":
                state["cuda_rng"] = torch.cuda.get_rng_state(device)
            torch.save(state, ckpt_dir / "state.pt.tmp")
            os.replace(ckpt_dir / "state.pt.tmp", ckpt_dir / "state.pt")
    if bar is not None:
        bar.close()
    if board is not None:
        board.close()
    summary = {**last, "best_val_loss": best, "parameters": parameter_count(model), "dataset_digest": digest}
    if rank == 0:
        (run / "summary.json").write_text(json.dumps(summary, indent=1))
        plot_losses(log_path, run / "loss.png")
    if world > 1:
        torch.distributed.barrier()
    return summary


def _last_logged(log_csv: Path) -> dict:
    """The last epoch's row of a run's log (a resumed run with nothing left to do reports it)."""
    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: (int(v) if k in ("epoch", "step") else float(v)) for k, v in rows[-1].items()}


class _Loss(torch.nn.Module):
    """The policy's loss as a module's forward (what DistributedDataParallel wraps)."""

    def __init__(self, policy, train):
        super().__init__()
        self.policy, self.train_cfg = policy, train

    def forward(self, batch: dict):
        return self.policy.loss(batch, self.train_cfg)


@torch.no_grad()
def evaluate(model, ds: ChunkDataset, cfg: RunConfig, device: torch.device) -> dict:
    """Mean loss and its parts over the val windows (dropout off; ACT's z from the CVAE posterior, seeded)."""
    model.eval()
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.train.batch, num_workers=0)
    parts = ("loss", *model.loss_parts)
    sums, n = dict.fromkeys(parts, 0.0), 0
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(
        devices=devices
    ):  # the posterior's noise is seeded and leaves training's rngs (CPU and GPU) alone
        torch.manual_seed(cfg.train.seed)
        for batch in loader:
            batch = {k: v.to(device) for k, v in batch.items()}
            _, got = model.loss(batch, cfg.train)
            k = len(batch["side"])
            for name in parts:
                sums[name] += got[name] * k
            n += k
    model.train()
    return {name: sums[name] / max(n, 1) for name in parts}


def plot_losses(log_csv: Path, out: Path) -> None:
    """Write ``loss_figure`` of the run log ``log_csv`` to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    fig = loss_figure(pd.read_csv(log_csv))
    fig.savefig(out)
    plt.close(fig)


def loss_figure(log):
    """The training curves of a run log (``log.csv`` as a DataFrame): the loss and each of its
    unweighted parts per epoch against the optimizer step, train solid and val dashed in one
    colour per quantity, on a log scale; the legend right of the axes."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.8), dpi=100)
    cols = [c for c in log.columns if c.startswith(("train_", "val_"))]
    names = list(dict.fromkeys(c.split("_", 1)[1] for c in cols))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, name in enumerate(names):
        for split, ls in (("train", "-"), ("val", "--")):
            col = f"{split}_{name}"
            if col in log and log[col].notna().any() and (log[col] > 0).any():
                ax.plot(
                    log["step"],
                    log[col],
                    ls,
                    marker="o" if len(log) < 3 else None,
                    ms=3,
                    color=colours[i % len(colours)],
                    lw=2.0 if name == "loss" else 1.2,
                    label=f"{split} {name}",
                )
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step (one point per epoch)")
    ax.set_ylabel("loss and its parts (log scale)")
    ax.set_title("Training and validation loss")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8)
    fig.tight_layout()
    return fig


def train_split(store: Store, cfg: RunConfig) -> tuple[Episodes, Episodes, str]:
    """(the expert episodes, the episodes trained on with their corrections, the dataset digest) of
    the store's train split, or of a learning curve's share of its subjects (``[train] subjects``)."""
    expert_eps = Episodes(store, split="train")
    train_eps = Episodes(store, split="train", corrections=list(cfg.train.corrections))
    ids = None
    if cfg.train.subjects < 1.0:  # a learning curve's share of the subjects
        ids = train_eps.ids = subject_share(train_eps, cfg.train.subjects, cfg.train.seed)
        expert_eps.ids = [i for i in train_eps.ids if i in expert_eps.rows]
    return expert_eps, train_eps, dataset_digest(store, "train", cfg.train.corrections, ids)


def restat(run_dir: str | Path, store_root: str | Path | None = None) -> dict:
    """Recompute a run's train statistics (the kind's ``train_stats``) from its store's train split
    and write them into its checkpoints and ``stats.json``; the weights stay as they are. For runs
    trained before a statistic existed (the landmark policy's level prior). Refused unless the
    store's train split is the one the run was trained on (the same dataset digest). Returns the
    new statistics as a dict."""
    run = Path(run_dir)
    try:
        recorded = json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as e:
        raise NotFoundError(f"{run / 'config.json'}: not a readable run config ({e})") from None
    cfg = RunConfig.from_dict({k: recorded[k] for k in ("name", "model", "train", "augment") if k in recorded})
    expert_eps, _, digest = train_split(Store(store_root or recorded["store"]), cfg)
    if digest != recorded.get("dataset_digest"):
        raise checkpoint.CheckpointError(
            f"{run}: trained on dataset {str(recorded.get('dataset_digest', '?'))[:12]}, the store's train split "
            f"is {digest[:12]}; its statistics cannot be recomputed from this store"
        )
    stats = kind_module(cfg.model.kind).train_stats(expert_eps, cfg)
    for path in sorted((run / "checkpoints").glob("*.safetensors")):
        checkpoint.replace_stats(path, stats)
    (run / "stats.json").write_text(json.dumps(stats.to_dict(), indent=1))
    return stats.to_dict()


def _network(model_cfg) -> dict:
    """A ``[model]`` table less its rollout-only settings (the kind's ``ROLLOUT_ONLY``, e.g. ACT's
    ensembling weight): what a warm start's checkpoint must match."""
    skip = getattr(model_cfg, "ROLLOUT_ONLY", ())
    return {k: v for k, v in model_cfg.__dict__.items() if k not in skip}
