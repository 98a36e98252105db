"""No-op rebuild of the demo manifest (target <= 2 s).

Builds the embedded demo into a store (once), then times a second build that
has nothing to do: through the library call and through the CLI (the whole
command, interpreter start included).

    python benchmarks/bench_noop.py [--store xspine-store] [--out benchmarks/out/noop.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="xspine-store")
    ap.add_argument("--out", default="benchmarks/out/noop.json")
    args = ap.parse_args()

    from xspine_data.pipeline import build

    t = time.perf_counter()
    first = build(None, None, args.store)
    first_s = time.perf_counter() - t
    assert first.ok, first.record
    t = time.perf_counter()
    again = build(None, None, args.store)
    lib_s = time.perf_counter() - t
    assert again.record["stages"]["import"]["built"] == []
    exe = shutil.which("xspine-data")
    t = time.perf_counter()
    subprocess.run([exe, "build", "--store", args.store], check=True, capture_output=True)
    cli_s = time.perf_counter() - t
    out = {
        "benchmark": "demo build and no-op rebuild",
        "first_build_seconds": round(first_s, 2),
        "first_build_built": len(first.record["stages"]["import"]["built"]),
        "noop_library_seconds": round(lib_s, 3),
        "noop_cli_seconds": round(cli_s, 3),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
