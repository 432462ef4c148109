"""Synthetic driving datasets written in the real nuScenes / SemanticKITTI / ScribbleKITTI layouts.

The scene, sensors and rendering live in `world`; `nuscenes` and `kitti` write the files.
Ground truth the real datasets lack goes to DIR/segprep_gt/ (see `groundtruth`).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from segprep.atomic_file import build_directory, swap_directory
from segprep.datasets import DATASETS
from segprep.errors import InputError

FORMATS = DATASETS  # synth writes every format segprep reads
GT_DIR = "segprep_gt"  # the ground truth (see `groundtruth`)
# the top-level entries synth writes, in any format; every dataset it writes holds GT_DIR (one image at least)
WRITTEN = (GT_DIR, "sequences", "v1.0-mini", "lidarseg", "maps", "samples", "sweeps")


def _check_target(out: Path, overwrite: bool) -> None:
    """Refuse an `out` synth must not replace: a non-empty folder, and with `overwrite` one that is not a dataset
    synth wrote (segprep_gt/ and only entries synth writes), since replacing it deletes all it holds."""
    if out.is_symlink():  # replacing would swap the link for a folder, and rmtree refuses links anyway
        raise InputError(out, "is a symbolic link; not replacing it (give the folder it points to)")
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(out, "exists and is not a directory; not replacing it")
    entries = sorted(p.name for p in out.iterdir())
    if not entries:
        return
    if not overwrite:
        raise InputError(out, "already exists and is not empty (use --overwrite to replace it)")
    gt = out / GT_DIR
    if not gt.is_dir() or gt.is_symlink():
        raise InputError(out, f"is not a synthetic dataset (no {GT_DIR}/); not replacing it with --overwrite "
                              "(use an empty or new --out, or remove it yourself)")
    other = [n for n in entries if n not in WRITTEN]
    if other:
        raise InputError(out, f"holds {other[0]!r}, which segprep synth does not write; not replacing it with "
                              "--overwrite (move it out, or remove the folder yourself)")


def synthesize(format: str, out: str | Path, scans: int = 2, sequences: int = 1, seed: int = 0,
               image_scale: float = 1.0, overwrite: bool = False) -> Path:
    """Write a synthetic dataset at `out`, atomically: built beside it, then renamed into place.

    An existing `out` is replaced only when empty or, with `overwrite`, a dataset synth wrote."""
    out = Path(os.path.abspath(out))  # "." and "a/.." have no name to build the new dataset beside
    if format not in FORMATS:
        raise InputError(None, f"unknown format {format!r} (expected one of {', '.join(FORMATS)})")
    _check_target(out, overwrite)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = build_directory(out)
    except OSError as e:
        raise InputError(out, f"cannot create the output directory ({e.strerror})") from None
    try:
        if format == "nuscenes":
            from segprep.synth.nuscenes import write_nuscenes

            write_nuscenes(tmp, scans=scans, sequences=sequences, seed=seed, image_scale=image_scale)
        else:
            from segprep.synth.kitti import write_kitti

            write_kitti(tmp, scans=scans, sequences=sequences, seed=seed, image_scale=image_scale,
                        scribbles=format == "scribblekitti")
        _check_target(out, overwrite)  # again: files put there while rendering are somebody's too
        try:  # the old dataset's links are unlinked, not followed; without overwrite, nothing is replaced
            swap_directory(tmp, out, exclusive=not overwrite)
        except FileExistsError:
            raise InputError(out, "was filled by another process while synth wrote the dataset, and is kept") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
