"""Benchmark: training steps per second on the CPU and the fraction of step time spent waiting for data.

The tiny configuration of the tests: synthetic nuScenes (2 scenes x 4 keyframes, 400 x 225 images,
~33k points per scan) -> calib --labeled-fraction 0.5 -> masks --generator slic -> rays --min-cover;
Cylinder3D width 4 (and 8), one labeled + one unlabeled scan per batch, the sparse backend and precision
training picks (CPU: pure PyTorch, fp32; CUDA: spconv in fp16 when a CUDA build of it is installed, else
pure PyTorch in bf16 / fp16; `--backend`, `--amp` to choose), torch threads as given (default 1) in the main
process, one thread per DataLoader worker.
Every configuration runs `--steps` optimizer steps through the real engine (segprep.train.engine.Trainer:
DataLoader, augmentation, forward, losses, backward, AdamW, metrics); the first `--warmup` steps
(worker start-up, first kernel maps) are not counted. "data wait" is the time the loop blocks in
next(DataLoader) divided by the step time (wait + compute), summed over the counted steps. "peak GiB" is the
configuration's peak memory: on CUDA torch.cuda.max_memory_allocated (tensors), on the CPU the process's
resident peak (VmHWM, reset through /proc/self/clear_refs before the configuration; model, optimizer,
data and allocator included; workers' own memory not counted). In parentheses: what was in use when the
configuration started (imports and the previous configurations' cached allocations): run one
configuration per invocation for a clean figure.

The paper's settings on a nuScenes-size scan (~33k points, M = 458 samples per ray, width 32, every
stored ray), as issue 5 asks for on a GPU:

    python benchmarks/bench_train.py --widths 32 --modes nerf --workers 0 --steps 4 --warmup 1 --device cuda

    python benchmarks/bench_train.py [--steps 12] [--workers 0,2] [--widths 4] [--modes nerf,sup-only]
                                     [--max-points all,8000] [--threads 1] [--device cpu] [--backend auto]
                                     [--amp auto] [--data DIR]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch
from machine import machine_line, status_kib  # benchmarks/machine.py
from data_dirs import training_data



def reset_peak(device: str) -> float:
    """Start a peak-memory window; returns the memory in use at its start (bytes), NaN where the window
    cannot be reset (the peak is then reported as NaN too)."""
    if device.startswith("cuda"):  # the run's GPU, also for cuda:N (these default to the current one)
        dev = torch.device(device)
        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        return float(torch.cuda.memory_allocated(dev))
    try:
        Path("/proc/self/clear_refs").write_text("5")  # VmHWM := current RSS (Linux >= 4.0)
    except OSError:
        return float("nan")
    return status_kib("VmRSS") * 1024.0


def peak_bytes(device: str) -> float:
    if device.startswith("cuda"):
        return float(torch.cuda.max_memory_allocated(torch.device(device)))
    return status_kib("VmHWM") * 1024.0


def bench(base: Path, mode: str, width: int, workers: int, max_points, steps: int, warmup: int, threads: int,
          device: str = "cpu", backend: str = "auto", amp: str = "auto") -> dict:
    from segprep.train.config import TrainConfig
    from segprep.train.engine import Trainer

    run = base / f"run-{mode}-{width}-{workers}-{max_points}"
    shutil.rmtree(run, ignore_errors=True)
    cfg = TrainConfig(dataset="nuscenes", root=str(base / "nuscenes"), store=str(base / "n.zarr"), mode=mode,
                      width=width, workers=workers, max_points=max_points, threads=threads, epochs=100,
                      max_steps=steps, checkpoint_every=None, device=device, backend=backend, amp=amp).validate()
    rows = []
    before = reset_peak(device)
    tr = Trainer(cfg, run, progress=rows.append)
    t0 = time.perf_counter()
    tr.run()
    wall = time.perf_counter() - t0
    peak = peak_bytes(device) if before == before else float("nan")
    tr.close()
    counted = rows[warmup:]
    step_s = [m["time"] for m in counted]
    wait_s = [m["time"] * m["data_wait"] for m in counted]
    precision = "fp32" if tr.amp_dtype is None else str(tr.amp_dtype).replace("torch.", "")
    return {"mode": mode, "width": width, "workers": workers, "points": "all" if max_points is None else max_points,
            "backend": tr.backend, "precision": precision,
            "median_step_s": statistics.median(step_s), "steps_per_s": len(step_s) / sum(step_s),
            "data_wait": sum(wait_s) / sum(step_s), "max_wait": max(m["data_wait"] for m in counted), "wall_s": wall,
            "scan_points": statistics.median(m["points"] for m in counted),
            "rays": statistics.median(m.get("rays", 0.0) for m in counted), "peak_gib": peak / 2**30, "before_gib": before / 2**30}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--workers", default="0,2")
    ap.add_argument("--widths", default="4")
    ap.add_argument("--modes", default="nerf,sup-only")
    ap.add_argument("--max-points", default="all")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--backend", default="auto", help="sparse convolutions: auto (spconv on CUDA if a CUDA build "
                                                      "is installed) | torch | spconv")
    ap.add_argument("--amp", default="auto", help="auto | bf16 | fp16 | off (CUDA only)")
    ap.add_argument("--data", type=Path, default=None, help="Reuse (or create) the synthetic data here.")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    tmp = None
    base = a.data
    if base is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_train_")
        base = Path(tmp.name)
    t = time.perf_counter()
    if training_data(base, scans=4, sequences=2, labeled_fraction=0.5):
        print(f"built the synthetic data in {time.perf_counter() - t:.1f} s")
    results = []
    for mode in a.modes.split(","):
        for width in (int(w) for w in a.widths.split(",")):
            for mp in a.max_points.split(","):
                for workers in (int(w) for w in a.workers.split(",")):
                    r = bench(base, mode, width, workers, None if mp == "all" else int(mp), a.steps, a.warmup,
                              a.threads, a.device, a.backend, a.amp)
                    results.append(r)
                    print(f"  {r['mode']:<9} width {r['width']} points {r['points']} workers {r['workers']}: "
                          f"{r['steps_per_s']:.2f} steps/s, data wait {100 * r['data_wait']:.1f} %", flush=True)
    print()
    gpu = f" ({torch.cuda.get_device_name(a.device)})" if a.device.startswith("cuda") else ""
    line = machine_line(f"torch {torch.__version__}", f"{a.threads} torch thread(s) in the main process")
    print(f"Machine: {line}; device {a.device}{gpu}")
    print(f"{a.steps} steps per configuration, the first {a.warmup} not counted; batch 1 labeled + 1 unlabeled scan "
          "(sup-only: 1 labeled)")
    print()
    print("| mode | width | backend, precision | points per scan | workers | steps/s | median step s "
          "| data wait % (max step) | rays per batch | peak GiB (in use before) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['mode']} | {r['width']} | {r['backend']}, {r['precision']} | {r['points']} (~{int(r['scan_points'])} per batch) | {r['workers']} | "
              f"{r['steps_per_s']:.2f} | {r['median_step_s']:.2f} | {100 * r['data_wait']:.1f} "
              f"({100 * r['max_wait']:.0f}) | {int(r['rays'])} | {r['peak_gib']:.2f} ({r['before_gib']:.2f}) |")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
