"""Import of the real example CT (diffdrr's cxr.nii.gz + TotalSegmentator mask).

Runs the import stage in a child process and reports its wall time and peak
resident memory (targets at 0.5 mm isotropic on 2 cores: <= 60 s, <= 3 GB).

    python benchmarks/bench_import.py [--spacing 0.5] [--out benchmarks/out/import.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = """
import sys, time
from xspine_data.pipeline import build
t = time.perf_counter()
res = build(sys.argv[1], sys.argv[2], sys.argv[3], workers=1)
assert res.ok, res.record
print(time.perf_counter() - t)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing", type=float, default=0.5)
    ap.add_argument("--out", default="benchmarks/out/import.json")
    args = ap.parse_args()

    from xspine_data.example import fetch_example_ct

    files = fetch_example_ct(Path.home() / ".cache" / "xspine" / "example-ct")
    with tempfile.TemporaryDirectory() as tmp:
        manifest = Path(tmp, "m.csv")
        manifest.write_text(f"subject,ct,seg\ncxr,{files['cxr.nii.gz']},{files['mask.nii.gz']}\n")
        pipe = Path(tmp, "p.toml")
        pipe.write_text(f"[import]\nspacing_mm = {args.spacing}\n")
        t = time.perf_counter()
        res = subprocess.run(
            [sys.executable, "-c", CHILD, str(manifest), str(pipe), str(Path(tmp, "store"))],
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t
        if res.returncode:
            sys.exit(res.stderr)
        peak_gb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024**2  # KiB -> GiB
        from xspine_data.store import Store

        st = Store(Path(tmp, "store"))
        subj = st.read_table("subjects").to_pylist()[0]
        vert = st.read_table("vertebrae").to_pandas()
        size_mb = sum(f.stat().st_size for f in Path(tmp, "store", "objects").rglob("*") if f.is_file()) / 1e6
    out = {
        "benchmark": "import of the real CT",
        "spacing_mm": args.spacing,
        "build_seconds": round(float(res.stdout.strip().splitlines()[-1]), 2),
        "process_wall_seconds": round(wall, 2),
        "peak_rss_gib": round(peak_gb, 2),
        "output_shape": subj["shape"],
        "vertebrae": len(vert),
        "faces_total": int(vert["n_faces"].sum()),
        "store_mb": round(size_mb, 1),
        "cpus": os.cpu_count(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
