"""Diagnostic: how right a nerf run's rendered semantics and pseudo-labels are, against the synthetic
ground-truth images (README "Experiment").

For the first `--scans` unlabeled train scans of the experiment's store (all their views): a stride-N pixel
grid rendered at the capture-time pose with the run's final model (`segprep.viz.render.render_view`,
no augmentation), the confidence sampler over the view's mask segments, and the ground-truth class of
each grid pixel from `segprep_gt/` (pixels without a labeled surface are left out).

    python benchmarks/pseudo_label_accuracy.py --data DIR RUN_NAME [RUN_NAME ...]   # runs under DIR/runs
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import zarr
from machine import machine_line  # run from benchmarks/, or as python benchmarks/pseudo_label_accuracy.py

from segprep.labels import IGNORE, raw_to_train
from segprep.synth.groundtruth import NO_SURFACE, read_image_gt
from segprep.viz.render import grid_rays, render_view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="experiment_modes.py's --data directory")
    ap.add_argument("--scans", type=int, default=3)
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("runs", nargs="+", metavar="RUN_NAME", help="run names under DATA/runs (experiment_modes.py's)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    store, root = a.data / "n.zarr", a.data / "nuscenes"
    top = zarr.open_group(str(store), mode="r")
    split, labeled = top["scans"]["split"][:], top["scans"]["labeled"][:]
    rows = [r for r in range(len(split)) if split[r] == "train" and not labeled[r]][:a.scans]
    views = [int(v) for v in np.flatnonzero(np.isin(top["views"]["scan_index"][:], rows))]
    print(f"{len(views)} views of unlabeled train scans {rows}, stride {a.stride}")
    print("| run | rendered class right | pixels with a pseudo-label | pseudo-labels right |")
    print("|---|---|---|---|")
    for run in a.runs:
        total = right = covered = pseudo_right = 0
        for v in views:
            out = render_view(a.data / "runs" / run, store=store, root=root, view=v, stride=a.stride, device="cpu")
            uv, _, _, _ = grid_rays(top["views"]["K"][v], top["views"]["T_lidar_cam"][v], out["hw"], a.stride)
            raw = read_image_gt(root, out["image"])["semantic"]
            px = np.floor(uv).astype(np.int64)
            r = raw[px[:, 1], px[:, 0]].astype(np.int64)
            gt = np.where(r == NO_SURFACE, IGNORE, raw_to_train("nuscenes", r))
            surface = gt != IGNORE
            cls, pl = out["classes"].reshape(-1), out["pseudo"].reshape(-1)
            total += surface.sum()
            right += (cls[surface] == gt[surface]).sum()
            has = surface & (pl != IGNORE)
            covered += has.sum()
            pseudo_right += (pl[has] == gt[has]).sum()
        accuracy = f"{100 * pseudo_right / covered:.1f} %" if covered else "– (none)"
        print(f"| {run} | {100 * right / total:.1f} % | {100 * covered / total:.1f} % | {accuracy} |", flush=True)
    print(f"machine: {machine_line(f'torch {torch.__version__}', '1 torch thread')}")


if __name__ == "__main__":
    main()
