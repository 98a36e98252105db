"""One error hierarchy for xspine_data.

Messages follow "Expected X. Got Y instead." and name the subject and the
file when there is one, so that a build log line is enough to fix the input.
"""

from __future__ import annotations


class XspineError(Exception):
    """Base class of every error xspine_data raises on purpose."""


class ConfigError(XspineError):
    """A pipeline config, parameter or CLI option is wrong."""


class ManifestError(XspineError):
    """The input manifest itself is wrong (columns, ids, duplicates)."""


class InputError(XspineError):
    """One subject's input files are missing, unreadable or inconsistent."""

    def __init__(self, message: str, *, subject: str | None = None, file: str | None = None):
        self.subject = subject
        self.file = file
        self.cause = message
        parts = []
        if subject:
            parts.append(f"subject {subject!r}")
        if file:
            parts.append(f"file {file}")
        prefix = ", ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class StoreError(XspineError):
    """The artifact store is locked, damaged or not a store."""


class StoreLockedError(StoreError):
    """Another build holds the store's lock."""


class SchedulerError(ConfigError):
    """The ``--scheduler`` is malformed, unreachable, or Dask is not installed."""
