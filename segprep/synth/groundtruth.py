"""Ground truth that real datasets lack, written beside a synthetic dataset in DIR/segprep_gt/.

Readers never look here. For an image at DIR/<rel>/<name>.<ext> three PNGs are written:
- segprep_gt/<rel>/<name>.semantic.png  uint8: the dataset's raw label of the surface seen at the
  pixel centre (nuScenes category index; SemanticKITTI raw label), 255 where nothing is hit (sky).
- segprep_gt/<rel>/<name>.instance.png  uint16: synthetic-world instance id, 0 for stuff and sky.
- segprep_gt/<rel>/<name>.depth.png     uint16: z-depth in the camera frame × 256 (metres; the KITTI
  depth-benchmark convention, 1/256 m steps, 255.99 m max), 0 where nothing is hit.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from segprep.labels import synth_to_raw
from segprep.synth import GT_DIR

NO_SURFACE = 255


def gt_paths(root: Path, image_rel: str) -> dict[str, Path]:
    """Paths of the three ground-truth maps of the image at `root/image_rel`."""
    stem = Path(GT_DIR) / Path(image_rel).with_suffix("")
    return {kind: root / f"{stem}.{kind}.png" for kind in ("semantic", "instance", "depth")}


def write_image_gt(root: Path, image_rel: str, dataset: str, render: dict) -> None:
    """Write the ground-truth maps of one rendered image (`World.render` output)."""
    material = render["material"]
    semantic = np.full(material.shape, NO_SURFACE, dtype=np.uint8)
    hit = material >= 0
    semantic[hit] = synth_to_raw(dataset, material[hit])
    depth = np.round(np.clip(render["depth"], 0, 65535 / 256) * 256).astype(np.uint16)
    paths = gt_paths(root, image_rel)
    paths["semantic"].parent.mkdir(parents=True, exist_ok=True)
    for kind, img in (("semantic", semantic), ("instance", render["instance"].astype(np.uint16)), ("depth", depth)):
        if not cv2.imwrite(str(paths[kind]), img):
            raise OSError(f"could not write {paths[kind]}")


def read_image_gt(root: Path, image_rel: str) -> dict[str, np.ndarray]:
    """(H, W) maps: "semantic" uint8 raw labels (255 sky), "instance" uint16, "depth" float32 metres (0 = none)."""
    paths = gt_paths(Path(root), image_rel)
    out = {kind: cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for kind, p in paths.items()}
    out["depth"] = out["depth"].astype(np.float32) / 256.0
    return out
