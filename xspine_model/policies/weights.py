"""A policy checkpoint file as written: its metadata (strings) and tensors, read with safetensors
and never unpickled. Below both ``training.checkpoint`` (which builds the policy a file holds) and
``act.backbone`` (which takes a landmark run's detector out of one)."""

from __future__ import annotations

from pathlib import Path

from xspine_data.errors import ConfigError


def read(path: str | Path) -> tuple[dict, dict]:
    """(metadata, tensors) of a safetensors file; a one-line ConfigError when it cannot be read."""
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        return meta, load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable safetensors checkpoint ({str(e).splitlines()[0]}).") from None
