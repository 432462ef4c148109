"""Benchmark data built once per directory and reused while its recipe is the same: `build_once`, and the
synthetic nuScenes training data the training benchmarks share (a dataset, its store with SLIC masks and
min-cover rays, made by the segprep CLI)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable


def build_once(base: Path, outputs: list[Path], recipe: dict, build: Callable[[], None]) -> bool:
    """Make sure `outputs` (under `base`) hold what `build` makes of `recipe`; True when they had to be built.
    A directory of another recipe, or with outputs this function did not build, is refused (they may be somebody's
    data); a build it began and did not finish is deleted and made again."""
    done, building = base / "recipe.json", base / "building.json"  # written last / first: complete / begun here
    if done.exists():
        if json.loads(done.read_text()) != recipe:
            raise SystemExit(f"{base}: holds data of another recipe ({done.read_text().strip()}); use another folder")
        return False
    if any(p.exists() for p in outputs) and not building.exists():
        raise SystemExit(f"{base}: holds {' or '.join(p.name for p in outputs)} this script did not build; "
                         "use another folder")
    base.mkdir(parents=True, exist_ok=True)
    building.write_text(json.dumps(recipe) + "\n")
    for p in outputs:
        shutil.rmtree(p, ignore_errors=True)
    build()
    done.write_text(json.dumps(recipe) + "\n")
    building.unlink()
    return True


def training_data(base: Path, scans: int, sequences: int, labeled_fraction: float) -> bool:
    """`base/nuscenes` and `base/n.zarr` of this recipe (image scale 0.25), through build_once."""
    n, store = base / "nuscenes", base / "n.zarr"

    def build() -> None:
        for args in (("synth", "--format", "nuscenes", "--out", n, "--scans", scans, "--sequences", sequences,
                      "--image-scale", 0.25),
                     ("calib", "--dataset", "nuscenes", "--root", n, "--store", store, "--labeled-fraction",
                      labeled_fraction),
                     ("masks", "--dataset", "nuscenes", "--root", n, "--store", store, "--generator", "slic"),
                     ("rays", "--dataset", "nuscenes", "--root", n, "--store", store, "--min-cover")):
            r = subprocess.run([sys.executable, "-m", "segprep", *map(str, args)], capture_output=True, text=True)
            if r.returncode:
                raise SystemExit(r.stderr)

    return build_once(base, [n, store], {"scans": scans, "sequences": sequences,
                                         "labeled_fraction": labeled_fraction}, build)
