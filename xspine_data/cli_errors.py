"""The one error decorator of both CLIs (``xspine-data``, ``xspine-model``).

xspine's own errors become one red line, ``error: <message>``, and exit
status 1, with no traceback. An error about a parameter (``e.option``) that
the command takes as a flag gets that flag appended, so the library can
speak in its own terms while the user reads the flag to change.
"""

from __future__ import annotations

import functools
import inspect

import typer

from .errors import XspineError


def fail(msg: str) -> None:
    """Print ``error: msg`` in red on stderr and exit with status 1."""
    typer.secho(f"error: {msg}", fg="red", err=True)
    raise typer.Exit(1)


def flag_of(fn, option: str | None) -> str | None:
    """The flag of ``fn``'s typer parameter for ``option`` (named so, or declared as ``--option``), if any;
    for a positional argument, its metavar (``RUN``)."""
    if not option:
        return None
    wanted = f"--{option.replace('_', '-')}"
    for name, param in inspect.signature(fn).parameters.items():
        decls = [d for d in getattr(param.default, "param_decls", None) or () if d.startswith("--")]
        if name == option or wanted in decls:
            if isinstance(param.default, typer.models.ArgumentInfo):
                return name.upper()  # a positional argument: its metavar, as --help shows it
            return decls[0] if decls else wanted
    return None


def friendly(fn):
    """Turn xspine's own errors into one red line and exit status 1 (see the module docstring)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except XspineError as e:
            flag = flag_of(fn, e.option)
            fail(f"{e} [{flag}]" if flag else str(e))

    return wrapper
