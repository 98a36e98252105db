"""The store's compression codecs, chosen here only: writers name one, ``Store.write_object`` applies it.

- ``default``: Blosc zstd level 5 with bit shuffle, for volumes, meshes and the small arrays;
- ``frames``: plain zstd level 5, for episode images chunked many steps at a time: its window
  spans consecutive frames, where only the cannula changes (98.7 % of the pixels are identical),
  so a real-CT episode takes about 1/15 of its raw size, against 1/1.6 with per-frame Blosc chunks.
"""

from __future__ import annotations

import zarr

CODECS = {
    "default": zarr.codecs.BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle"),
    "frames": zarr.codecs.ZstdCodec(level=5),
}


def compressor(name: str):
    if name not in CODECS:
        raise ValueError(f"Expected a codec in {sorted(CODECS)}. Got {name!r} instead.")
    return CODECS[name]
