"""Experiment: mIoU on synthetic nuScenes val of the four training modes, over several seeds.

The issue-5 experiment (benchmark, not CI). Data: `segprep synth --format nuscenes --sequences 10
--scans 7 --image-scale 0.25` (70 scans; with the full nuScenes split lists 42 of them are in train
and 28 in val), `calib --labeled-fraction 0.1` (floor(0.1 x 42) = 4 labeled scans), masks
`--generator slic` (a randomly initialised SAM gives near-whole-image masks, so SLIC stands in for
SAM here), `rays --min-cover`. Every mode trains for the same number of optimizer steps with one
labeled scan per step (plus one unlabeled scan in the modes that use them), the same width, learning
rate and one-cycle schedule; the epoch count is ceil(budget / steps per epoch), so the schedule spans
the budget exactly when the mode's steps per epoch divide it (the unlabeled scans' count in the three
semi-supervised modes, the labeled scans' in sup-only) and is cut there otherwise (printed per run). Seeds vary the initialisation and the sampling; the labeled split is fixed (split seed 0),
as the published LaserMix splits are. Each finished run is kept (RUN/eval_val.json), so a rerun
continues where it stopped; a finished run of other settings (its config.json) is refused.

    python benchmarks/experiment_modes.py --data DIR [--steps 228] [--seeds 0,1,2] [--width 8]
        [--modes sup-only,nerf,no-sam,perspective] [--max-points N] [--rays-per-view N] [--threads 1]
        [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import zarr
from machine import machine_line  # run from benchmarks/, or as python benchmarks/experiment_modes.py
from data_dirs import training_data

MODES = ("sup-only", "nerf", "no-sam", "perspective")


def run_one(base: Path, mode: str, seed: int, a) -> dict:
    from segprep.train.config import TrainConfig, fixed_setting_changes
    from segprep.train.data import MixedBatchSampler
    from segprep.train.engine import Trainer
    from segprep.train.index import build_index
    from segprep.train.evaluate import evaluate

    tag = "".join(f"-{k}={v}" for k, v in a.set)
    run = base / "runs" / f"{mode}-w{a.width}-s{a.steps}{tag}-seed{seed}"
    done = run / "eval_val.json"
    common = dict(dataset="nuscenes", root=str(base / "nuscenes"), store=str(base / "n.zarr"), mode=mode,
                  width=a.width, seed=seed, threads=a.threads, max_points=a.max_points,
                  rays_per_view=a.rays_per_view, lr=a.lr, batch_unlabeled=0 if mode == "sup-only" else 1,
                  **{k: int(v) if v.lstrip("-").isdigit() else float(v) for k, v in a.set})
    probe = TrainConfig(**common, epochs=1).validate()
    index = build_index(probe)
    per_epoch = MixedBatchSampler(index.labeled, index.unlabeled, probe.batch_labeled, probe.unlabeled_per_batch,
                                  seed, 0, 1).steps_per_epoch
    epochs = math.ceil(a.steps / per_epoch)
    cfg = TrainConfig(**common, epochs=epochs, max_steps=a.steps).validate()
    if done.exists():  # a finished run is kept only for the settings it was trained with
        saved, wanted = json.loads((run / "config.json").read_text()), json.loads(json.dumps(cfg.to_dict()))
        changed = fixed_setting_changes(saved, wanted) + [k for k in ("max_steps", "threads")
                                                          if saved.get(k) != wanted[k]]
        if changed:
            what = ", ".join(f"{k} {saved.get(k, 'default')!r} -> {wanted[k]!r}" for k in changed)
            raise SystemExit(f"{run}: finished with other settings ({what}); move it away to retrain")
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    tr = Trainer(cfg, run, resume=(run / "config.json").exists())
    tr.run()
    tr.close()
    train_s = time.perf_counter() - t0
    res = evaluate(run, "nuscenes", base / "nuscenes", split="val", device="cpu", write=False)
    res.update(train_seconds=train_s, steps=a.steps, epochs=epochs, steps_per_epoch=per_epoch)
    tmp = done.with_name(".tmp-" + done.name)
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    os.replace(tmp, done)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=228)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--width", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--max-points", type=int, default=None)
    ap.add_argument("--rays-per-view", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="Another numeric TrainConfig setting (ablations, e.g. gamma_start=0); part of the run name.")
    a = ap.parse_args()
    a.set = [tuple(kv.split("=", 1)) for kv in a.set]
    torch.set_num_threads(a.threads)
    training_data(a.data, scans=7, sequences=10, labeled_fraction=0.1)
    seeds = [int(s) for s in a.seeds.split(",")]
    modes = a.modes.split(",")
    results: dict[str, list[dict]] = {m: [] for m in modes}
    for seed in seeds:  # seed-major, so a partial run already has every mode for the first seeds
        for mode in modes:
            r = run_one(a.data, mode, seed, a)
            results[mode].append(r)
            print(f"  {mode:<11} seed {seed}: mIoU {r['miou']:.2f} %, accuracy {r['accuracy']:.2f} %, "
                  f"train {r['train_seconds']:.0f} s, one-cycle schedule over {r['epochs'] * r['steps_per_epoch']} "
                  f"steps ({r['epochs']} epochs of {r['steps_per_epoch']})", flush=True)
    print()
    print(f"Machine: {machine_line(f'torch {torch.__version__}', f'{a.threads} torch thread(s) per run')}")
    r0 = results[modes[0]][0]
    scans = zarr.open_group(str(a.data / "n.zarr"), mode="r")["scans"]
    split = np.array([str(x) for x in scans["split"][:]])
    labeled = np.asarray(scans["labeled"][:], dtype=bool)
    print(f"Synthetic nuScenes ({len(split)} scans at 0.25 image scale; train {int((split == 'train').sum())}, "
          f"{int(labeled.sum())} labeled; val {r0['scans']} scans, {r0['points_evaluated']} points); width {a.width}; "
          f"{a.steps} steps of 1 labeled (+1 unlabeled) scan; lr {a.lr}; max points {a.max_points or 'all'}; rays per "
          f"view {a.rays_per_view or 'all'}; seeds {a.seeds}" + "".join(f"; {k} = {v}" for k, v in a.set))
    print()
    print("| mode | mIoU % mean ± std | min – max | accuracy % mean | train s per run (median) |")
    print("|---|---|---|---|---|")
    for m in modes:
        v = [r["miou"] for r in results[m]]
        acc = [r["accuracy"] for r in results[m]]
        sd = statistics.stdev(v) if len(v) > 1 else float("nan")
        print(f"| {m} | {statistics.mean(v):.2f} ± {sd:.2f} | {min(v):.2f} – {max(v):.2f} | "
              f"{statistics.mean(acc):.2f} | {statistics.median(r['train_seconds'] for r in results[m]):.0f} |")


if __name__ == "__main__":
    main()
