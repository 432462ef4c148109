"""Benchmark: `segprep synth` wall time for a 2-scan nuScenes dataset, on one core.

Targets (issue 2): full resolution (1600x900) <= 60 s, --image-scale 0.25 <= 10 s.
Run: taskset -c 0 python benchmarks/bench_synth.py [--repeats 3]
Each run is a fresh process with one thread per library, so the figures are one-core figures.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import statistics
import subprocess
import sys
import tempfile
import time
from machine import ONE_THREAD, machine_line  # benchmarks/machine.py

CASES = [("nuscenes", 1.0, 60.0), ("nuscenes", 0.25, 10.0), ("semantickitti", 1.0, None), ("scribblekitti", 1.0, None)]



def time_synth(fmt: str, scale: float) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "segprep", "synth", "--format", fmt, "--out", f"{tmp}/d", "--scans", "2",
               "--image-scale", str(scale)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, env={**os.environ, **ONE_THREAD})
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"machine: {machine_line('numpy ' + importlib.metadata.version('numpy'))}")
    print(f"{'format':<14} {'scale':>5} {'median s':>9} {'min s':>7} {'target s':>9}  ok")
    for fmt, scale, target in CASES:
        runs = [time_synth(fmt, scale) for _ in range(args.repeats)]
        med = statistics.median(runs)
        ok = "-" if target is None else ("yes" if med <= target else "NO")
        print(f"{fmt:<14} {scale:>5} {med:>9.2f} {min(runs):>7.2f} {target or '':>9}  {ok}")


if __name__ == "__main__":
    main()
