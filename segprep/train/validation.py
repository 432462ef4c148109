"""Validation during training: after every `val_every` epochs and after the run's last step (the last
epoch's end, or where max_steps cuts the run), the current model's IoU on a split (`val_split`), one line per
validation in RUN_DIR/val.jsonl, and the best model so far (highest mIoU) kept as RUN_DIR/model_best.pt, an
inference model like model.pt.

Inference and metric are `segprep eval`'s (segprep.train.evaluate): LiDAR only, the model in eval mode, so a
line's numbers are those `segprep eval` gives for the epoch's model. Under DDP each process predicts every
world_size-th scan and the confusion matrices are summed.

A validation belongs to the checkpoint of its epoch (or of the run's last step): it runs after that checkpoint
is written (or, resumed from a `checkpoint_every` checkpoint at an epoch's last step, after that one, with the
same weights) and reads only its weights. So a stop request (SIGTERM, SIGUSR1) before it ends stops the run
(between two scans, or right after the validation unless it is the run's last), and --resume redoes a
validation that has no line yet before training on. The line is written before model_best.pt, and a resume at
the best line's step rewrites model_best.pt from the checkpoint when it holds another step (killed between the
two). It draws no random number: training goes on as it would have without it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from segprep import strict_json
from segprep.errors import write_error
from segprep.labels import CLASSES
from segprep.train.distributed import DistInfo, collective_device, failing_together
from segprep.train.evaluate import confusion_matrix, iou_summary, labeled_split, predict_scan, scan_loader

__all__ = ["ValidationSet", "append_line", "validation_due"]



def validation_due(epochs_done: int, val_every: int, epochs: int) -> bool:
    """Whether the model after `epochs_done` epochs is validated: every `val_every` epochs, and the last."""
    return val_every > 0 and epochs_done > 0 and (epochs_done % val_every == 0 or epochs_done == epochs)


class ValidationSet:
    """The labeled scans of one split, read as `segprep eval` reads them (InputError when there are none)."""

    def __init__(self, dataset: str, root, version: str | None, split: str, workers: int = 0, reader=None,
                 scans=None):
        self.dataset, self.split, self.workers = dataset, split, int(workers)
        self.reader, self.scans = labeled_split(dataset, root, version, split, reader, scans)  # as there

    def confusion(self, model, device: torch.device, info: DistInfo, stop: Callable[[], bool]) -> np.ndarray | None:
        """(C, C) confusion matrix of `model` (in eval mode; float32 like `segprep eval`, not the training's
        AMP) over all the scans, summed over the processes; None when `stop()` (asked before each scan, on
        every process alike) says to stop."""
        C = len(CLASSES[self.dataset])
        mine = self.scans[info.rank::info.world_size]
        rounds = -(-len(self.scans) // info.world_size)  # the same number of agreements on every process
        cm = np.zeros((C, C), dtype=np.int64)
        scans = scan_loader(self.reader, mine, self.workers)
        try:
            for i in range(rounds):
                if stop():
                    return None
                with failing_together(info):  # a bad scan on one process stops all, not just that one
                    if i < len(mine):
                        _, scan = next(scans)
                        cm += confusion_matrix(scan.labels, predict_scan(model, scan.points, device), C)
        finally:
            scans.close()  # its reading threads end with it
        if info.world_size > 1:
            total = torch.from_numpy(cm).to(collective_device())
            dist.all_reduce(total)
            cm = total.cpu().numpy()
        return cm

    def record(self, cm: np.ndarray) -> dict:
        """The metrics of a validation's val.jsonl line (the trainer adds step, epoch, seconds, best)."""
        return {"split": self.split, "scans": len(self.scans), **iou_summary(cm, self.dataset)}


def append_line(path: Path, record: dict) -> None:
    """One JSON line appended to `path` (a torn last line is dropped on resume)."""
    try:
        with open(path, "a") as f:
            f.write(strict_json.dumps(record, sort_keys=True) + "\n")
    except OSError as e:
        raise write_error(path, e) from None
