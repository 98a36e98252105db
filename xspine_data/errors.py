"""One error hierarchy for xspine (data and model).

Messages follow "Expected X. Got Y instead." and name the subject, the file,
the key and the value where there are ones, so that a build log line is
enough to fix the input. They speak in the library's terms: an error about a
parameter that a CLI takes as a flag names the parameter in ``option``, and
the CLIs (``cli_errors.friendly``) add the flag.

    XspineError
      ConfigError        a pipeline or run config, a parameter, an option
        SchedulerError   the Dask scheduler
      ManifestError      the input manifest itself
      InputError         one subject's input files (names the subject and file)
      StoreError         the store: locked, damaged, not a store
        StoreLockedError
      NotFoundError      an id or name that does not exist (also a KeyError)
"""

from __future__ import annotations

import difflib


class XspineError(Exception):
    """Base class of every error xspine raises on purpose.

    option: the parameter the error is about, as the library names it (``until``, ``split``)."""

    option: str | None = None

    def __init__(self, *args, option: str | None = None):
        super().__init__(*args)
        if option is not None:
            self.option = option


def closest(word: str, choices) -> str:
    """' Did you mean X?' for the choice closest to a misspelt ``word`` ('' when none is close)."""
    hit = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" Did you mean {hit[0]!r}?" if hit else ""


class ConfigError(XspineError):
    """A pipeline config, parameter or CLI option is wrong."""


class ManifestError(XspineError):
    """The input manifest itself is wrong (columns, ids, duplicates)."""


class InputError(XspineError):
    """One subject's input files are missing, unreadable or inconsistent."""

    def __init__(self, message: str, *, subject: str | None = None, file: str | None = None, option: str | None = None):
        self.subject = subject
        self.file = file
        self.cause = message
        parts = []
        if subject:
            parts.append(f"subject {subject!r}")
        if file:
            parts.append(f"file {file}")
        prefix = ", ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message, option=option)


class StoreError(XspineError):
    """The artifact store is locked, damaged or not a store."""


class StoreLockedError(StoreError):
    """Another build holds the store's lock."""


class SchedulerError(ConfigError):
    """The ``--scheduler`` is malformed, unreachable, or Dask is not installed."""


class NotFoundError(XspineError, KeyError):
    """An id or name that does not exist (an episode id, a level, a material).

    Also a ``KeyError`` for callers that look things up; unlike ``KeyError`` its message is not quoted."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
