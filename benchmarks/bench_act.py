"""ACT speed on this machine: training samples/s and inference latency (issue 6).

For both configs (pipelines/act-tiny.toml, act-paper.toml) at 128 and 256 px:
training samples per second (forward + backward + AdamW step, batch from the
config, synthetic images: the model's cost alone), and inference latency of
one query (4 images, z = 0). Also the data side: windows per second that
``data.ChunkDataset`` reads from an episode store (default: the demo store
``bench_noop.py`` builds). Peak RSS at the end.

    python benchmarks/bench_act.py [--store /tmp/demo-store] [--steps 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from xspine_model.config import load_config
from xspine_model.policies import parameter_count
from xspine_model.policies.act import ACT, act_loss

REPO = Path(__file__).resolve().parents[1]


def model_figures(cfg, px: int, steps: int) -> dict:
    torch.manual_seed(0)
    m = ACT(cfg.model)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-5)
    b, v, h = cfg.train.batch, len(cfg.model.views), cfg.model.chunk
    x, side = torch.randn(b, v, px, px), torch.zeros(b, dtype=torch.long)
    a, mask = torch.randn(b, h, 11), torch.ones(b, h, dtype=torch.bool)
    times = []
    for i in range(steps + 1):
        t = time.perf_counter()
        pred, mu, lv = m(x, side, a, mask)
        loss, _ = act_loss(pred, a, mask, mu, lv, 5.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t)
    m.eval()
    lat = []
    with torch.no_grad():
        for i in range(steps + 2):
            t = time.perf_counter()
            m(x[:1], side[:1])
            if i:
                lat.append(time.perf_counter() - t)
    return {
        "parameters": parameter_count(m),
        "train_samples_per_s": b / float(np.median(times)),
        "inference_ms": 1000 * float(np.median(lat)),
    }


def data_figures(store: str, cfg, n: int) -> dict:
    from xspine_data.dataset import Episodes
    from xspine_model.datasets.windows import ChunkDataset, compute_stats

    eps = Episodes(store)
    stats = compute_stats(eps, 1e-2, frames=8)
    ds = ChunkDataset(store, None, cfg.model.views, cfg.model.chunk, stats, n, 0, eps.ids)
    ds[0]
    t = time.perf_counter()
    for i in range(n):
        ds[i]
    return {
        "store": store,
        "windows_per_s_one_process": n / (time.perf_counter() - t),
        "image_px": int(next(iter(eps.rows.values()))["image_px"]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="/tmp/demo-store")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/out/act.json")
    args = ap.parse_args()
    out = {"threads": torch.get_num_threads()}
    for name in ("act-tiny", "act-paper"):
        cfg = load_config(REPO / "pipelines" / f"{name}.toml")
        for px in (128, 256):
            out[f"{name}@{px}"] = model_figures(cfg, px, args.steps)
            print(name, px, out[f"{name}@{px}"], flush=True)
    if Path(args.store, "manifests", "episodes.parquet").exists():
        out["data"] = data_figures(args.store, load_config(REPO / "pipelines" / "act-paper.toml"), 200)
        print(out["data"])
    out["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(json.dumps(out, indent=1))
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
