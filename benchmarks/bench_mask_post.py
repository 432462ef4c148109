"""Benchmark: the SAM generator's post-processing (upsampling, stability, boxes, crops, small-region clean-up,
NMS, painting) on the CPU numpy backend, with a stand-in decoder, for this checkout and others side by side.

The stand-in decoder returns seeded blob logits (three radii per prompt, noise) instead of running a model, so
the 1024 prompts of a 1600x900 image cost only what happens after the decoder; its IoU predictions let a
fixed fraction pass pred_iou_thresh. Each tree runs in its own subprocess, trees alternating for --rounds rounds;
every subprocess reports the median of --repeats images and a hash of the stored result (same hash: same masks).

Run: python benchmarks/bench_mask_post.py [--tree OTHER_CHECKOUT ...] [--min-region-area 0 100] [--rounds 2]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from machine import ONE_THREAD, machine_line  # benchmarks/machine.py

H, W = 900, 1600
HERE = Path(__file__).resolve().parents[1]


def child(model_dir: str, min_area: int, repeats: int, pass_fraction: float) -> None:
    import cv2
    import numpy as np

    import segprep
    from segprep.masks.sam_generator import SamMaskGenerator

    yy, xx = np.mgrid[0:256, 0:256].astype(np.float32)
    rng = None

    def stand_in_decoder(embeddings, coords, labels):
        centres = coords[:, 0] / 4.0  # 1024-px model frame -> 256-px low-res logits
        logits = np.empty((len(coords), 3, 256, 256), np.float32)
        for i, (cx, cy) in enumerate(centres):
            for k, radius in enumerate((4.0, 12.0, 30.0)):
                d = np.sqrt(((xx - cx) / 1.3) ** 2 + (yy - cy) ** 2)
                logits[i, k] = 8.0 * (radius * rng.uniform(0.7, 1.5) - d) + rng.normal(0, 0.3, (256, 256))
        iou = np.where(rng.random((len(coords), 3)) < pass_fraction, 0.95, 0.5).astype(np.float32)
        return [logits, iou]

    cv2.setNumThreads(1)  # resize and connected components at 1600x900 would otherwise use every core
    gen = SamMaskGenerator(model_dir, provider="cpu", threads=1, backend="numpy", min_mask_region_area=min_area)
    gen.model.encode = lambda x: [np.zeros((1, 256, 64, 64), np.float32)]
    gen.model.decode = stand_in_decoder
    image = np.zeros((H, W, 3), np.uint8)
    times = []
    for _ in range(repeats):
        rng = np.random.default_rng(0)  # the same logits every image
        seg = gen(image)
        times.append(seg.timings["post"])
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(getattr(seg, k)).tobytes()
                                     for k in ("segments", "iou", "stability", "box", "area"))).hexdigest()[:16]
    print(json.dumps({"post_s": statistics.median(times), "masks": len(seg.area), "hash": digest,
                      "segprep": str(Path(segprep.__file__).resolve().parents[1])}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", type=Path, action="append", default=[], help="another checkout to compare (repeatable)")
    ap.add_argument("--min-region-area", type=int, nargs="+", default=[0, 100])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pass-fraction", type=float, default=0.4, help="share of masks passing pred_iou_thresh")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child[0], int(args.child[1]), int(args.child[2]), float(args.child[3]))

    trees = [HERE, *(t.resolve() for t in args.tree)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        from segprep.sam.export import export_sam

        export_sam(Path(tmp) / "model", "sam", tiny=True, seed=0)  # only its thresholds and sizes are used
        for area in args.min_region_area:
            for r in range(args.rounds):
                for tree in trees:
                    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(Path(tmp) / "model"),
                                          str(area), str(args.repeats), str(args.pass_fraction)],
                                         cwd=tree, env={**os.environ, **ONE_THREAD, "PYTHONPATH": str(tree)}, check=True,
                                         capture_output=True, text=True)
                    res = json.loads(out.stdout.splitlines()[-1])
                    if Path(res["segprep"]) != tree:
                        raise SystemExit(f"{tree}: the subprocess imported segprep from {res['segprep']}")
                    rows.append((area, r + 1, tree, res))
    print(f"machine: {machine_line('1 thread (numpy backend, OpenCV)')}")
    print(f"stand-in decoder; image {W}x{H}; 1024 prompts x 3 masks, {args.pass_fraction:.0%} pass pred_iou_thresh; "
          f"median of {args.repeats} images per subprocess")
    print(f"{'min area':>8} {'round':>5}  {'post s':>7} {'masks':>6}  {'hash':<16}  tree")
    for area, r, tree, res in rows:
        print(f"{area:>8} {r:>5}  {res['post_s']:>7.2f} {res['masks']:>6}  {res['hash']:<16}  {tree}")
    for area in args.min_region_area:
        ours = statistics.median(res["post_s"] for a, _, t, res in rows if a == area and t == HERE)
        for tree in trees[1:]:
            other = statistics.median(res["post_s"] for a, _, t, res in rows if a == area and t == tree)
            print(f"min area {area}: {tree} / this checkout = {other / ours:.2f}x")


if __name__ == "__main__":
    main()
