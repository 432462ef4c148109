"""Benchmark: segprep's SAM automatic masks (ONNX, onnxruntime) vs the official generator (PyTorch).

Same tiny random model (exported with `export_sam(tiny=True)`), same 1600x900 street image, same
parameters and thread count (torch.set_num_threads, onnxruntime intra-op threads and OpenCV threads
all = --threads). Timing: both methods alternate in one process, median of --repeats images after a
warm-up. Peak memory: each method once in a fresh subprocess, its VmHWM (peak RSS) before and after the image.

Run: python benchmarks/bench_masks.py [--threads N] [--points-per-side 16] [--repeats 3] [--variant sam|hq]
Target (issue 3): segprep >= 2x faster end to end.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from machine import machine_line  # benchmarks/machine.py

H, W = 900, 1600



def street_image():
    import numpy as np

    try:
        from segprep.synth.nuscenes import camera_K, sensor_T
        from segprep.synth.world import World
    except ImportError:
        return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    world = World(seed=0, duration_s=1.0)
    return world.render(world.ego_pose(0.0) @ sensor_T("CAM_FRONT"), camera_K("CAM_FRONT", 1.0), H, W)["rgb"]


def set_threads(n: int) -> None:
    import cv2
    import torch

    torch.set_num_threads(n)
    cv2.setNumThreads(n)


def make(method: str, model_dir: Path, params: dict, threads: int):
    """A callable image -> number of masks, for 'segprep' or 'official'."""
    if method == "segprep":
        from segprep.masks.sam_generator import SamMaskGenerator

        gen = SamMaskGenerator(model_dir, provider="cpu", threads=threads, **params)
        split = []  # the time split of every run

        def run(img):
            seg = gen(img)
            split.append(seg.timings)
            return len(seg.area)

        return split, run
    from segprep.sam.export import build_official_model
    from segprep.sam.model_dir import read_model_json

    model = build_official_model(model_dir)
    if read_model_json(model_dir)["variant"] == "hq":
        from segment_anything_hq import SamAutomaticMaskGenerator
    else:
        from segment_anything import SamAutomaticMaskGenerator
    gen = SamAutomaticMaskGenerator(model, **params)
    return gen, lambda img: len(gen.generate(img))


def vm_hwm_mib() -> float:
    """This process's peak resident memory (VmHWM). Not getrusage's ru_maxrss: on Linux that survives
    fork + exec, so a child would report its parent's peak."""
    line = next(ln for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024


def child(method: str, model_dir: Path, params: dict, threads: int, image: Path) -> None:
    """Run one method once in this (fresh) process; print its peak memory as JSON."""
    import numpy as np

    set_threads(threads)
    img = np.load(image)  # rendering the street scene takes more memory than either generator
    _, run = make(method, model_dir, params, threads)
    before = vm_hwm_mib()
    n = run(img)
    print(json.dumps({"masks": n, "rss_before_mib": before, "rss_peak_mib": vm_hwm_mib()}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--points-per-side", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", choices=["sam", "hq"], default="sam")
    ap.add_argument("--model", type=Path, help="an exported model directory (default: a tiny one, exported now)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--params", help=argparse.SUPPRESS)
    ap.add_argument("--image", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.model, json.loads(args.params), args.threads, args.image)

    params = {"points_per_side": args.points_per_side}  # every other parameter: the official default
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = args.model
        if model_dir is None:
            from segprep.sam.export import export_sam

            model_dir = Path(tmp) / "model"
            export_sam(model_dir, args.variant, tiny=True, seed=0)
        set_threads(args.threads)
        img = street_image()
        import numpy as np

        np.save(Path(tmp) / "image.npy", img)
        gens = {m: make(m, model_dir, params, args.threads) for m in ("segprep", "official")}
        times = {m: [] for m in gens}
        counts = {}
        for m, (_, run) in gens.items():
            counts[m] = run(img)  # warm-up
        for _ in range(args.repeats):
            for m, (gen, run) in gens.items():
                t0 = time.perf_counter()
                run(img)
                times[m].append(time.perf_counter() - t0)
        split = gens["segprep"][0][1:]  # the timed runs, not the warm-up
        memory = {}
        for m in gens:
            cmd = [sys.executable, __file__, "--child", m, "--model", str(model_dir), "--params", json.dumps(params),
                   "--threads", str(args.threads), "--image", str(Path(tmp) / "image.npy")]
            memory[m] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])

    print(f"machine: {machine_line(f'{args.threads} threads per method')}")
    print(f"model: tiny {args.variant} (random weights, real decoder); image {W}x{H}; "
          f"points_per_side {args.points_per_side} ({args.points_per_side ** 2} prompts), other parameters default")
    print(f"{'method':<10} {'median s':>9} {'min s':>7} {'peak RSS MiB':>12} {'after load MiB':>14} {'masks':>6}")
    for m in gens:
        print(f"{m:<10} {statistics.median(times[m]):>9.2f} {min(times[m]):>7.2f} {memory[m]['rss_peak_mib']:>12.0f} "
              f"{memory[m]['rss_before_mib']:>14.0f} {counts[m]:>6}")
    ratio = statistics.median(times["official"]) / statistics.median(times["segprep"])
    print(f"speed-up (official / segprep, medians): {ratio:.2f}x  target >= 2x: {'yes' if ratio >= 2 else 'NO'}")
    parts = {k: statistics.median(t[k] for t in split) for k in split[0]}
    total = sum(parts.values())
    print("segprep time split of the timed runs (median s): " + ", ".join(f"{k} {v:.2f} ({100 * v / total:.0f} %)" for k, v in parts.items()))


if __name__ == "__main__":
    main()
