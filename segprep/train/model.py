"""The trainable model: `net` = Cylinder3D (backbone + vox3D head), `nerf` = the NeRF head (training only).

State-dict keys are "net.*" and "nerf.*", so `Cylinder3D.from_state_dict(sd, prefix="net.")` extracts
the inference model from a training checkpoint. The NeRF head is built only in the modes that use it
(nerf, no-sam): sup-only and perspective have no unused parameters (DDP needs no
find_unused_parameters).

Everything that touches parameters happens inside `forward` (the voxel head, the NeRF field at the
labeled points and along the rays), so DistributedDataParallel sees one forward per step.

The inference model file (RUN_DIR/model.pt, `save_inference_model`) holds {"format", "state_dict"
(the "net.*" keys only), "meta"}: loadable with torch.load(weights_only=True).
"""

from __future__ import annotations

import pickle
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from segprep.atomic_file import TMP_MARK, atomic_path
from segprep.errors import InputError, os_error_in, write_error
from segprep.interrupts import deferred_interrupts
from segprep.model.cylinder3d import Cylinder3D, WeightsMismatch
from segprep.nerf import NeRFField, VoxelHash, predict_points, render_rays
from segprep.train.run_dir import CHECKPOINT_NAME, MODEL_NAME
from segprep.voxel_grid import VoxelGrid

__all__ = ["MODEL_FORMAT", "SegmentationModel", "atomic_torch_save", "load_inference_model",
           "remove_stale_temporaries", "save_inference_model", "weights_of"]

MODEL_FORMAT = "segprep-inference-model-1"


class SegmentationModel(nn.Module):
    """Cylinder3D + optional NeRF head.

    t_samples: (M,) float64 sample distances along the unit rays (segprep.rays.bundle.sample_distances
    with the store's near, far, samples); only needed with a NeRF head."""

    def __init__(self, num_classes: int, width: int = 32, grid: VoxelGrid | None = None, backend: str = "auto",
                 nerf: bool = True, hidden: int = 64, density_bias: float | None = None,
                 t_samples: torch.Tensor | None = None):
        super().__init__()
        self.net = Cylinder3D(num_classes, width=width, grid=grid, backend=backend)
        self.grid = self.net.grid
        self.nerf = (NeRFField(self.net.feature_channels, num_classes, hidden=hidden, density_bias=density_bias)
                     if nerf else None)
        if t_samples is not None:
            self.register_buffer("t_samples", t_samples.to(torch.float64), persistent=False)
        else:
            self.t_samples = None

    def forward(self, points: torch.Tensor, batch_size: int, nerf_points: torch.Tensor | None = None,
                nerf_batch: torch.Tensor | None = None, ray_origin: torch.Tensor | None = None,
                ray_direction: torch.Tensor | None = None, ray_batch: torch.Tensor | None = None) -> dict:
        """points (N, 5) [batch, x, y, z, intensity]. Returns Cylinder3D's dict plus, with the NeRF head,
        `nerf_point_logits` (the field at `nerf_points`, (n, C)) and `ray_logits` / `ray_accumulation`
        (the rendered rays)."""
        out = self.net(points, batch_size)
        if self.nerf is None:
            return out
        vf = out["voxel_features"]
        vhash = VoxelHash(vf, self.grid)
        if nerf_points is not None:
            out["nerf_point_logits"] = predict_points(self.nerf, vf, nerf_points, nerf_batch, grid=self.grid,
                                                      vhash=vhash).logits
        if ray_origin is not None:
            if self.t_samples is None:
                raise ValueError("rendering rays needs t_samples")
            r = render_rays(self.nerf, vf, ray_origin, ray_direction, ray_batch, self.t_samples, grid=self.grid,
                            vhash=vhash)
            out["ray_logits"], out["ray_accumulation"] = r.logits, r.accumulation
        return out

    def inference_state_dict(self) -> dict:
        """The "net.*" entries only (backbone + vox3D head), on the CPU."""
        return {f"net.{k}": v.detach().cpu().clone() for k, v in self.net.state_dict().items()}


def save_inference_model(model: SegmentationModel, path: str | Path, meta: dict) -> None:
    """RUN_DIR/model.pt, atomically; refuses (AssertionError) to write any NeRF parameter."""
    sd = model.inference_state_dict()
    assert all(k.startswith("net.") for k in sd) and not any(k.startswith("nerf.") for k in sd), \
        "the inference model must hold the backbone and vox head only"
    atomic_torch_save({"format": MODEL_FORMAT, "state_dict": sd, "meta": meta}, Path(path))


def atomic_torch_save(obj, path: Path) -> None:
    """torch.save to `path` atomically and durably (segprep.atomic_file.atomic_path): `path` is the old file or
    the new one, never a partial one. A failed write (disk full) is `write_error(path)`; Ctrl-C waits for the
    write to end."""
    try:
        with deferred_interrupts(), atomic_path(path) as tmp, open(tmp, "wb") as f:
            torch.save(obj, f)  # a file object: a failed write surfaces as its OSError
    except BaseException as e:
        ose = os_error_in(e)  # torch.save reports a failed write as a RuntimeError raised from the OSError
        if ose is not None and isinstance(e, Exception):
            raise write_error(path, ose) from None
        raise


OLD_TMP_INFIX = ".tmp-"  # .checkpoint.pt.tmp-PID: the temporary name earlier segprep versions gave a checkpoint


def remove_stale_temporaries(directory: Path, names: tuple[str, ...]) -> list[Path]:
    """Delete the temporary files segprep.atomic_file leaves beside `directory / name` when killed mid-write
    (atomic_torch_save's are each as large as a checkpoint). Only for a directory this process holds the lock
    of: then no other process can be writing one. Returns what was deleted."""
    gone = sorted(t for name in names for infix in (TMP_MARK, OLD_TMP_INFIX)
                  for t in directory.glob(f".{name}{infix}*") if t.is_file())
    for tmp in gone:
        tmp.unlink(missing_ok=True)
    return gone


def inference_model_path(run_dir: str | Path) -> Path:
    """RUN_DIR/model.pt (or the model file given), refused with an InputError where there is none."""
    path = Path(run_dir)
    if path.is_dir():
        path = path / MODEL_NAME
    if not path.is_file():
        raise InputError(path, "no inference model here (train a run first: `segprep train --out RUN_DIR`)")
    return path


@contextmanager
def weights_of(path: str | Path):
    """Weights read from the file `path` that do not fit the model built for them (segprep.model.cylinder3d's
    WeightsMismatch: a key missing or unexpected, a tensor of another shape) are bad input naming the file."""
    try:
        yield
    except WeightsMismatch as e:
        raise InputError(path, str(e)) from None


def load_inference_model(run_dir: str | Path, device: str | torch.device = "cpu",
                         backend: str = "auto") -> tuple[Cylinder3D, dict]:
    """(Cylinder3D in eval mode on `device`, meta) from RUN_DIR/model.pt (or a model file path)."""
    path = inference_model_path(run_dir)
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if path.name == CHECKPOINT_NAME or path.suffix == ".json":  # a run's other files
            raise InputError(path, f"is not an inference model: pass the run directory or its {MODEL_NAME}") from None
        if isinstance(e, (EOFError, pickle.UnpicklingError)):  # torch's own advice (weights_only=False) is unsafe
            problem = "empty or cut short" if isinstance(e, EOFError) else "not a PyTorch file segprep wrote"
        else:
            problem = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise InputError(path, f"cannot read the model ({type(e).__name__}: {problem})") from None
    if not isinstance(doc, dict) or doc.get("format") != MODEL_FORMAT:
        fmt = doc.get("format") if isinstance(doc, dict) else None
        raise InputError(path, f"not a segprep inference model (format {fmt!r})")
    if not isinstance(doc.get("state_dict"), dict):
        raise InputError(path, "holds no state_dict (the model's weights)")
    meta = dict(doc.get("meta", {}))
    g = meta.get("grid")
    grid = VoxelGrid.from_json(g) if g else None
    with weights_of(path):
        model = Cylinder3D.from_state_dict(doc["state_dict"], prefix="net.", grid=grid, backend=backend)
    return model.to(device).eval(), meta
