"""Test helpers (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TINY_MANIFEST = REPO / "manifests" / "tiny.csv"
TINY_PIPELINE = REPO / "pipelines" / "tiny.toml"


def write_manifest(path: Path, rows: list[dict]) -> Path:
    import csv

    cols = ["subject", "ct", "seg", "dataset", "label_map", "tags"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in cols})
    return path


def flip_to_ras(data: np.ndarray, affine: np.ndarray):
    """Re-store an LPS-ordered volume in RAS order (flip axes 0, 1): same world content."""
    f = np.diag([-1.0, -1.0, 1.0, 1.0])
    f[0, 3], f[1, 3] = data.shape[0] - 1, data.shape[1] - 1
    return data[::-1, ::-1].copy(), affine @ f
