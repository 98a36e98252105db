"""The artifact store: content-addressed Zarr objects, Parquet manifests, build records."""

from .objects import Store

__all__ = ["Store"]
