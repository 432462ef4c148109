"""The synthetic nuScenes training data the training benchmarks share: a dataset, its store with SLIC masks
and min-cover rays, built once per directory by the segprep CLI and reused while its recipe is the same."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path


def training_data(base: Path, scans: int, sequences: int, labeled_fraction: float) -> bool:
    """Make sure `base` holds `base/nuscenes` and `base/n.zarr` of this recipe (image scale 0.25); True when
    they had to be built. A directory of another recipe, or with data this function did not build, is refused; one
    whose build it began and did not finish is rebuilt."""
    recipe = {"scans": scans, "sequences": sequences, "labeled_fraction": labeled_fraction}
    done, building = base / "recipe.json", base / "building.json"  # written last / first: complete / begun here
    if done.exists():
        if json.loads(done.read_text()) != recipe:
            raise SystemExit(f"{base}: holds data of another recipe ({done.read_text().strip()}); use another folder")
        return False
    n, store = base / "nuscenes", base / "n.zarr"
    if (n.exists() or store.exists()) and not building.exists():  # not ours to delete
        raise SystemExit(f"{base}: holds {n.name} or {store.name} this script did not build; use another folder")
    base.mkdir(parents=True, exist_ok=True)
    building.write_text(json.dumps(recipe) + "\n")
    for p in (n, store):  # a build of ours cut short
        shutil.rmtree(p, ignore_errors=True)
    for args in (("synth", "--format", "nuscenes", "--out", n, "--scans", scans, "--sequences", sequences,
                  "--image-scale", 0.25),
                 ("calib", "--dataset", "nuscenes", "--root", n, "--store", store, "--labeled-fraction", labeled_fraction),
                 ("masks", "--dataset", "nuscenes", "--root", n, "--store", store, "--generator", "slic"),
                 ("rays", "--dataset", "nuscenes", "--root", n, "--store", store, "--min-cover")):
        r = subprocess.run([sys.executable, "-m", "segprep", *map(str, args)], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(r.stderr)
    done.write_text(json.dumps(recipe) + "\n")
    building.unlink()
    return True
