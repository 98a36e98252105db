"""The shape models that ship with the package (``stages.ssm``): one per level of the packaged
pipelines in ``PACKAGED_LEVELS``, in ``xspine_data/recipes/ssm``. A release step: run this
module when a change moves their keys (``tests/test_ssm_packaged.py`` fails until it is)."""

from __future__ import annotations

from pathlib import Path

from .stages.ssm import PACKAGED, package

#: the packaged pipelines whose shape models ship with the package, and the levels they cover: the
#: demo's nine, and the default pipeline's seventeen (T1-L5, 8 members meshed at 0.5 mm: about 40 min
#: of CPU to build once, which a user's first real CT would otherwise spend).
PACKAGED_LEVELS = {"demo": "T6-T9,T11-L3", "default": "T1-L5"}


def main(argv: list[str] | None = None) -> None:
    """``python -m xspine_data.package_models [--pipeline demo] [--levels T6-T9,T11-L3]``: write the
    packaged pipelines' shape models into ``xspine_data/recipes/ssm`` (a release step: run it when a
    change moves their keys; ``tests/test_ssm_packaged.py`` fails until it is run)."""
    import argparse
    import time

    from .anatomy.levels import parse_levels
    from .config import load_pipeline
    from .threads import cap_threads

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("--pipeline", action="append", help="a packaged pipeline (default: all of them)")
    ap.add_argument("--levels", default=None, help="levels (default: the pipeline's own, PACKAGED_LEVELS)")
    ap.add_argument("--out", default=str(PACKAGED))
    a = ap.parse_args(argv)
    cap_threads()
    for name in a.pipeline or list(PACKAGED_LEVELS):
        levels = parse_levels(a.levels or PACKAGED_LEVELS.get(name, "T1-L5"))
        for level in levels:
            t0 = time.perf_counter()
            ((_, key, built),) = package(load_pipeline(name), [level], Path(a.out))
            print(f"{name} {level} {key[:12]} {'built' if built else 'kept'} ({time.perf_counter() - t0:.1f} s)",
                  flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
