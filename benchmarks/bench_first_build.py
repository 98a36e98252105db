"""A user's first builds, timed from empty: the embedded demo, and the default pipeline's first real CT.

Targets: the demo (``xspine-data build`` alone) in at most 120 s on 2 cores, numba's compilation
included; the real example chest CT through the default pipeline (``xspine-data build --manifest
manifests/example-ct.csv``) in at most 5 min. Each build runs as a user runs it, the whole CLI
command in a fresh process, into an empty store, with an empty numba cache (``NUMBA_CACHE_DIR``
pointed at an empty folder: what a fresh venv has, since numba writes its cache beside the
package's sources) and no ``XSPINE_ATLAS_CACHE``: the shape models come from the package
(``xspine_data/recipes/ssm``) or are built. The demo is timed again with numba's cache warm, to
tell the compilation apart. Each stage's time is read off the build record.

    python benchmarks/bench_first_build.py [--skip-real] [--out benchmarks/out/first-build.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed_build(args: list[str], store: Path, numba_cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XSPINE_ATLAS_CACHE"}
    env["NUMBA_CACHE_DIR"] = str(numba_cache)
    exe = shutil.which("xspine-data")
    t0 = time.perf_counter()
    r = subprocess.run([exe, "build", *args, "--store", str(store)], env=env, cwd=REPO, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"build {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    record = json.loads(sorted((store / "builds").glob("*.json"))[-1].read_text())
    stages = {}
    for stage, s in record["stages"].items():
        units = [*s.get("built", [])]
        stages[stage] = {
            "built": len(units),
            "reused": len(s.get("reused", [])),
            "unit_cpu_s": round(sum(float(u.get("seconds", 0.0)) for u in units if isinstance(u, dict)), 1),
        }
    size = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
    return {"args": args, "seconds": round(seconds, 1), "store_mb": round(size / 2**20, 1), "stages": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-real", action="store_true", help="time the demo only")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "out" / "first-build.json"))
    a = ap.parse_args()
    out: dict = {"cores": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        numba = tmp / "numba"
        numba.mkdir()
        out["demo"] = timed_build([], tmp / "demo", numba)
        print(f"demo from empty, numba cold: {out['demo']['seconds']} s", flush=True)
        out["demo_numba_warm"] = timed_build([], tmp / "demo-2", numba)
        print(f"demo from empty, numba warm: {out['demo_numba_warm']['seconds']} s", flush=True)
        if not a.skip_real:
            from xspine_data.example import fetch_example_ct

            fetch_example_ct(REPO / "data" / "example-ct")  # what manifests/example-ct.csv reads (downloaded once)
            cold = tmp / "numba-real"
            cold.mkdir()
            out["real_ct"] = timed_build(["--manifest", "manifests/example-ct.csv"], tmp / "ct", cold)
            print(f"real chest CT, default pipeline, from empty: {out['real_ct']['seconds']} s", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
