"""The training engine: optimisation, checkpoints, exact resume, metrics, DDP.

One step: the batch's scans through the model together, then the loss of the run's mode
(segprep.train.objective).

Optimisation: AdamW, OneCycleLR over epochs x steps_per_epoch (by default; `--max-steps` truncates
the run without changing the schedule, so a truncated run is the prefix of the full one), AMP on
CUDA (bf16 autocast where supported, else fp16 with a GradScaler), optional gradient clipping.

Run directory: config.json (every setting), metrics.jsonl (one JSON line per logged step: step,
epoch, every loss term and its CE / Lovasz parts, gamma, lr, step time, data-wait fraction,
pseudo-label statistics), checkpoint.pt (model, optimizer, scheduler, scaler, sampler state, RNG
states, epoch / step; written atomically at the end of every epoch, every `checkpoint_every` steps and
when the run stops), model.pt (the inference model: backbone + vox head, no NeRF parameter); with
val_every, val.jsonl and model_best.pt (segprep.train.validation: after an epoch's checkpoint, and after
the run's last step).

Stopping (`run(stop_on_signals=True)`, as `segprep train` runs it): SIGTERM or SIGUSR1 (a scheduler's
preemption or time limit; SLURM `--signal=USR1@120`) does not kill a run: the step in progress
finishes, the checkpoint is written and `run()` returns with summary["stopped"] naming the signal;
`--resume` continues exactly. Under DDP the processes agree after every step (one all-reduce of a
flag), so all stop after the same step. DataLoader workers ignore these signals (a scheduler signals
the whole process group) and are shut down by the main process (close()).

One run at a time per directory: rank 0 holds a flock on RUN_DIR/.segprep-train.lock from start to
close(); a second `segprep train` on the directory (a requeued job while the old one still runs) is
refused with the holder's pid and host.

Exact resume: `train(cfg, run_dir, resume=True)` restores everything above and continues with the
batch it would have drawn next: items depend only on (seed, epoch, slot), so N steps in one go and k
steps + resume to N give identical weights (bitwise on the CPU with the torch backend; run with
`deterministic=True` for CUDA). metrics.jsonl lines after the checkpoint's step are dropped on resume.

Distributed: under `torchrun --nproc_per_node N -m segprep train ...` (WORLD_SIZE > 1) the model is
wrapped in DistributedDataParallel (NCCL on GPUs, gloo on the CPU), each process draws its own shard
of both samplers, and rank 0 writes checkpoints, metrics and the model. Where the processes check their
input (the run directory, the store, the model build, the checkpoint, every batch read and validation scan)
and where rank 0 writes (run directory, checkpoints, metrics, validations) they fail together
(segprep.train.distributed): an error on one stops all, said once, instead of leaving the others in the
next collective.

Divergence: a non-finite loss (under fp16's gradient scaler, which skips such steps: MAX_SKIPPED_STEPS in a
row) or non-finite weights at a checkpoint stop the run before anything of it is saved (TrainingDiverged), so
the last good checkpoint is kept.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import random
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from segprep import strict_json
from segprep.atomic_file import atomic_write
from segprep.errors import (CarriedInputError, InputError, PeerFailure, ProcessLost, SegprepWarning,
                            TrainingDiverged, write_error)
from segprep.file_lock import FileLock, LockingUnsupported
from segprep.interrupts import STOP_SIGNALS, StopRequest, deferred_interrupts, stop_requests
from segprep.labels import CLASSES, num_classes
from segprep.model.cylinder3d import load_weights
from segprep.store.sharded import hold_for_reading
from segprep.train.config import RESUME_MUTABLE, TrainConfig, fixed_setting_changes, refuse_fixed_changes
from segprep.train.data import MixedBatchSampler, ScanDataset, dead_worker_error, make_loader
from segprep.train.device import autocast_dtype, resolve_backend, resolve_device, use_deterministic_algorithms
from segprep.train.distributed import DistInfo, any_process, collective_device, failing_together
from segprep.train.evaluate import holds_split
from segprep.train.index import build_index
from segprep.train.model import (
    SegmentationModel,
    atomic_torch_save,
    remove_stale_temporaries,
    save_inference_model,
    weights_of,
)
from segprep.train.objective import StepResult, batch_loss, model_inputs
from segprep.train.run_dir import (
    BEST_MODEL_NAME, CHECKPOINT_NAME, CONFIG_NAME, LOCK_NAME, METRICS_NAME, MODEL_NAME, VAL_NAME)
from segprep.train.validation import ValidationSet, append_line, validation_due

__all__ = ["Trainer", "train"]

CHECKPOINT_FORMAT = "segprep-train-checkpoint-1"
# fp16: the gradient scaler skips a step with a non-finite loss, but its scale does not act on the forward
# pass, so a loss that stays non-finite this many steps in a row ends the run
MAX_SKIPPED_STEPS = 8


# ---- helpers ----------------------------------------------------------------------------------


def read_checkpoint(path: Path) -> dict:
    """The training state written by Trainer.save_checkpoint (all on the CPU); InputError naming `path` when
    it cannot be read or is not a segprep training checkpoint."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise InputError(path, f"cannot read the checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "not a segprep training checkpoint")
    return state


def _dist_setup(device_name: str) -> tuple[DistInfo, torch.device]:
    info = DistInfo.from_env()
    device = resolve_device(device_name, info.local_rank, info.world_size)  # also NCCL's current device
    if info.world_size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        info.initialized_here = True
    return info, device


def _logged_step(line: str) -> float:
    """The step of a metrics.jsonl or val.jsonl line; infinity for a torn or foreign line (dropped on resume)."""
    try:
        return float(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return float("inf")


def _model_step(path: Path) -> int | None:
    """The training step of an inference model file (its meta); None if it is missing or unreadable."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)["meta"]["step"]
    except Exception:  # noqa: BLE001 -- absent, torn or foreign: in any case not the model asked for
        return None


def _lines_up_to(path: Path, step: int) -> list[str]:
    """The lines of a JSON-lines log (metrics, validations) logged at or before `step`."""
    if not path.is_file():
        return []
    return [ln for ln in path.read_text().splitlines() if _logged_step(ln) <= step]


def _keep_lines_up_to(path: Path, step: int) -> None:
    if path.is_file():
        atomic_write(path, "".join(ln + "\n" for ln in _lines_up_to(path, step)).encode())


# ---- the trainer ------------------------------------------------------------------------------

class Trainer:
    """Builds data, model and optimiser from a TrainConfig; `run()` trains. See the module doc.

    `progress(metrics)` is called on rank 0 after every step with that step's metrics dict, and
    `on_validation(result)` after every validation (segprep.train.validation) with its val.jsonl record."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, resume: bool = False, progress=None,
                 on_validation=None):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.on_validation = on_validation
        self.dist, self.device = _dist_setup(cfg.device)
        self._lock: FileLock | None = None
        self._store_holds: list[FileLock] = []  # segprep.store.sharded.hold_for_reading
        try:
            self._build(resume)
        except BaseException:
            try:
                self.close()  # the lock, the process group: a caller that keeps the traceback would keep them
            except Exception:  # noqa: BLE001 -- the failure to report is the first one
                pass
            raise

    def _build(self, resume: bool) -> None:
        cfg = self.cfg
        if cfg.threads is not None:
            torch.set_num_threads(int(cfg.threads))
        if cfg.deterministic:
            use_deterministic_algorithms()
        self._resume_asked = resume
        with failing_together(self.dist):  # all input checks, on every process, before anything is written
            cfg.validate()  # the CLI's configs are validated already; a library caller's may not be
            # False also when a run stopped before its first checkpoint: it starts over
            self._resuming = self._check_run_dir(resume)
            # groups read all run long: no --overwrite replaces them meanwhile, nor between their check and the run
            groups = ("rays",) * cfg.uses_rays + ("masks",) * cfg.uses_masks
            self._store_holds = [h for g in groups if (h := hold_for_reading(cfg.store, g)) is not None]
            try:
                self.index = build_index(cfg)
            except BaseException:
                for hold in self._store_holds:
                    hold.release()
                raise
            self.backend = resolve_backend(cfg.backend, self.device, cfg.deterministic)
            self.amp_dtype = autocast_dtype(cfg, self.device, self.backend)
            if cfg.amp in ("bf16", "fp16") and self.device.type != "cuda" and self.dist.main:  # not silently
                warnings.warn(SegprepWarning(f"--amp {cfg.amp} is for CUDA: on the {self.device.type} training runs "
                                             "in float32"), stacklevel=2)
            self.sampler = MixedBatchSampler(self.index.labeled, self.index.unlabeled, cfg.batch_labeled,
                                             cfg.unlabeled_per_batch, cfg.seed, self.dist.rank, self.dist.world_size)
            self.steps_per_epoch = self.sampler.steps_per_epoch
            self.total_steps = cfg.epochs * self.steps_per_epoch
            # torch's OneCycleLR divides by its warm-up's length in steps less one
            if cfg.schedule == "onecycle" and float(cfg.pct_start * self.total_steps) == 1.0:
                raise InputError(None, f"pct_start {cfg.pct_start} of {self.total_steps} steps is a warm-up of one "
                                       "step, which torch's one-cycle schedule cannot take: change pct_start or "
                                       "--epochs")
            for note in self.index.notes if self.dist.main else ():
                warnings.warn(SegprepWarning(note), stacklevel=2)
            self.val_set = None
            # a split training's reader lacks is found in the dataset's index (nuScenes: ~20 s and ~2.3 GiB
            # of tables) by rank 0 alone, which hands its scans to the others
            val_shared = self.dist.world_size > 1 and not holds_split(self.index.reader, self.index.version,
                                                                       cfg.val_split)
            if cfg.val_every and (self.dist.main or not val_shared):
                self.val_set = ValidationSet(cfg.dataset, cfg.root, self.index.version, cfg.val_split, cfg.workers,
                                             self.index.reader)
        if cfg.val_every and val_shared:
            scans = [self.val_set.scans if self.dist.main else None]
            dist.broadcast_object_list(scans, src=0)
            with failing_together(self.dist):
                if not self.dist.main:
                    self.val_set = ValidationSet(cfg.dataset, cfg.root, self.index.version, cfg.val_split,
                                                 cfg.workers, scans=scans[0])
        self._prepare_run_dir()
        resume = self._resuming  # rank 0's decision, made under the lock
        self.num_classes = num_classes(cfg.dataset)
        self.loss_cfg = cfg.loss_config()
        torch.manual_seed(cfg.seed)
        # segprep draws from its own generators; seeding the global ones too makes any other use of them
        # repeatable, and checkpoint.pt (which saves them for an exact resume) the same from run to run
        random.seed(cfg.seed)
        np.random.seed(np.random.SeedSequence(cfg.seed).generate_state(4))
        t = None
        if cfg.has_nerf_head:
            from segprep.rays.bundle import sample_distances

            t = torch.from_numpy(sample_distances(self.index.near, self.index.far, self.index.samples))
        with failing_together(self.dist):  # a backend or a GPU one process lacks: before DDP's first broadcast
            self.model = SegmentationModel(self.num_classes, width=cfg.width, grid=self.index.grid,
                                           backend=self.backend, nerf=cfg.has_nerf_head, hidden=cfg.nerf_hidden,
                                           density_bias=cfg.density_bias, t_samples=t).to(self.device)
        self.ddp = None
        if self.dist.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = DDP(self.model, device_ids=ids, find_unused_parameters=False)

        if cfg.max_steps is not None and cfg.max_steps > self.total_steps and self.dist.main:
            warnings.warn(SegprepWarning(
                f"--max-steps {cfg.max_steps} lies past the schedule's end: {cfg.epochs} epoch(s) x "
                f"{self.steps_per_epoch} step(s) = {self.total_steps}; the run stops at step {self.total_steps} "
                "(a longer run needs more --epochs, set when it starts)"), stacklevel=2)
        self.dataset = ScanDataset(cfg, self.index)
        self.loader = make_loader(self.dataset, self.sampler, cfg.workers, pin_memory=self.device.type == "cuda",
                                  prefetch_factor=cfg.prefetch_factor)

        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        if cfg.schedule == "onecycle":
            self.scheduler = torch.optim.lr_scheduler.OneCycleLR(
                self.optimizer, max_lr=cfg.lr, total_steps=self.total_steps, pct_start=cfg.pct_start,
                div_factor=cfg.div_factor, final_div_factor=cfg.final_div_factor)
        else:
            self.scheduler = None
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.amp_dtype == torch.float16)

        self.step = 0  # optimizer steps done
        self.epoch = 0
        self.step_in_epoch = 0
        self._elapsed_before = 0.0
        self._checkpoint_step: int | None = None  # the step checkpoint.pt holds
        self._pending: Exception | None = None  # rank 0's failed metrics write, raised at the next agreement
        self._skipped = 0  # steps in a row with a non-finite loss (skipped by the fp16 scaler), up to self.step
        self._validated: set[int] = set()  # steps whose model has a line in val.jsonl
        self._best_val: dict | None = None  # the line of the best validation so far
        self._last_val: dict | None = None
        if resume:
            self._load_checkpoint()

    # ---- run dir and checkpoints --------------------------------------------------------------

    def _check_run_dir(self, resume: bool) -> bool:
        """Refuse a run directory this run cannot use; returns whether there is a checkpoint to resume from."""
        ckpt = self.run_dir / CHECKPOINT_NAME
        self._restart = False
        if resume:
            if ckpt.is_file():
                if (self.run_dir / CONFIG_NAME).is_file():  # a library caller's config: before config.json is rewritten
                    refuse_fixed_changes(TrainConfig.load(self.run_dir / CONFIG_NAME).to_dict(), self.cfg.to_dict())
                return True
            if (self.run_dir / CONFIG_NAME).is_file() and not (self.run_dir / MODEL_NAME).exists():
                self._restart = True  # stopped (killed, disk full) before its first checkpoint: nothing was kept
                return False
            raise InputError(self.run_dir, "nothing to resume: no checkpoint.pt in this run directory")
        if self.run_dir.exists() and any((self.run_dir / n).exists() for n in (CHECKPOINT_NAME, CONFIG_NAME,
                                                                                 MODEL_NAME, METRICS_NAME)):
            if self.dist.main:  # a run starting there has no checkpoint yet: not one that stopped before it
                self._refuse_if_in_use()
            if (self.run_dir / CONFIG_NAME).is_file() and not any((self.run_dir / n).exists()
                                                                  for n in (CHECKPOINT_NAME, MODEL_NAME)):
                raise InputError(self.run_dir, "already holds a run that stopped before its first checkpoint (use "
                                               "--resume to start it over, with any settings, or another --out)")
            raise InputError(self.run_dir, "already holds a run (use --resume to continue it, or another --out)")
        return False

    def _refuse_if_in_use(self) -> None:
        """InputError when another train holds the run directory's lock (probed shared: nothing is written)."""
        probe = FileLock(self.run_dir / LOCK_NAME)
        try:
            free = probe.acquire(exclusive=False, blocking=False)
        except InputError:  # no flock, or the lock file cannot be made: _lock_run_dir tells
            return
        finally:
            probe.release()
        if not free:
            raise InputError(self.run_dir, f"another segprep train is using this run directory ({probe.holder()})")

    def _prepare_run_dir(self) -> None:
        with failing_together(self.dist):  # rank 0's refusal (the lock) or write error stops every process
            if self.dist.main:
                self._write_run_dir()
        if self.dist.world_size > 1:  # every rank follows rank 0's look at the directory, taken under the lock
            decided = [self._resuming, self._restart]
            dist.broadcast_object_list(decided, src=0)
            self._resuming, self._restart = decided

    def _write_run_dir(self) -> None:
        """Rank 0: create and lock the run directory, write config.json, clear what a failed run left."""
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise write_error(self.run_dir, e, "cannot create the run directory") from None
        locked = self._lock_run_dir()
        self.cfg.save(self.run_dir / CONFIG_NAME)  # an atomic write: a failure names the file
        try:
            if self._restart:  # steps logged before the failure were never checkpointed: they are redone
                for name in (METRICS_NAME, VAL_NAME):
                    (self.run_dir / name).unlink(missing_ok=True)
            if locked:  # no other process can be writing: a temporary is what a killed save left
                remove_stale_temporaries(self.run_dir, (CHECKPOINT_NAME, MODEL_NAME, BEST_MODEL_NAME, CONFIG_NAME,
                                                        METRICS_NAME, VAL_NAME))
        except OSError as e:
            raise write_error(self.run_dir, e) from None

    def _lock_run_dir(self) -> bool:
        """Hold RUN_DIR's lock until close(); whether it is held (False: the file system has no flock)."""
        lock = FileLock(self.run_dir / LOCK_NAME)
        try:
            if not lock.acquire(blocking=False):
                raise InputError(self.run_dir, f"another segprep train is using this run directory ({lock.holder()})")
        except LockingUnsupported as e:
            warnings.warn(SegprepWarning(f"{e.message}; training without the run-directory lock: start one train "
                                         "per run directory only"), stacklevel=2)
            return False
        self._lock = lock
        if self._check_run_dir(self._resume_asked) != self._resuming:  # a run ended in it while we started
            raise InputError(self.run_dir, "changed while this run was starting: rerun the command")
        return True

    def checkpoint_state(self) -> dict:
        rng = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        sampler = self.sampler.state_dict()
        sampler.update(epoch=self.epoch, start_step=self.step_in_epoch)  # where the next batch comes from
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": None if self.scheduler is None else self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "skipped_steps": self._skipped,
            "sampler": sampler,
            "rng": rng,
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "step": self.step,
            "elapsed_s": self._elapsed(),
            "config": self.cfg.to_dict(),
            "world_size": self.dist.world_size,
            "pool_scans": self._pool_scans(),
            # the CPU's sums (BatchNorm's statistics) depend on it; on CUDA a resume on the CPU is no continuation
            "torch_threads": torch.get_num_threads() if self.device.type == "cpu" else None,
        }

    def _pool_scans(self) -> str:
        """sha256 of the labeled and unlabeled pools' scan ids: the sampler's state holds store rows only, and a
        resume may name another --store / --root (moved data), which must hold the same scans."""
        labeled = [self.index.scan_ids[i] for i in self.index.labeled]
        unlabeled = [self.index.scan_ids[i] for i in self.index.unlabeled]
        return hashlib.sha256("\n".join(["labeled", *labeled, "unlabeled", *unlabeled]).encode()).hexdigest()

    def save_checkpoint(self) -> None:
        with failing_together(self.dist):  # rank 0 failing to write (disk full) stops every process
            if self.dist.main:
                saved = [t for t in self.model.state_dict().values() if t.is_floating_point()]  # + BatchNorm stats
                if not bool(torch.stack([torch.isfinite(t).all() for t in saved]).all()):
                    self._diverged(f"the weights are not finite after step {self.step}")
                with deferred_interrupts():  # Ctrl-C: both files of this step, or neither
                    atomic_torch_save(self.checkpoint_state(), self.run_dir / CHECKPOINT_NAME)
                    save_inference_model(self.model, self.run_dir / MODEL_NAME, self.model_meta())
                    self._checkpoint_step = self.step  # before a signal held meanwhile acts
            self._raise_pending()  # after the save: the checkpoint of the step is kept
        self._checkpoint_step = self.step

    def worker_lost(self, e: BaseException) -> ProcessLost | None:
        """torch's error for a DataLoader worker that died ("DataLoader worker (pid N) is killed by signal:
        Killed.", "... exited unexpectedly"), raised in the next batch or by its SIGCHLD handler wherever the
        main thread is, as the line to tell; None for any other error."""
        text = str(e).rstrip(" .")
        if not text.startswith("DataLoader worker (pid"):
            return None
        if text.endswith(("signal: Killed", "exited unexpectedly")):  # SIGKILL: the out-of-memory killer's
            text += " (out of memory? fewer --workers need less)"
        return ProcessLost(f"{self.run_dir}: {text}; {self._checkpoint_kept()}")

    def _from_workers(self, receive):
        """receive() (the next batch, or the workers' reset) with a DataLoader worker's death told as
        ProcessLost; raised inside an agreement, so all ranks stop and rank 0 names it."""
        try:
            return receive()
        except (RuntimeError, OSError, EOFError) as e:
            lost = self.worker_lost(e)
            # receiving from a worker being killed fails (connection reset, EOF) before torch can see it dead;
            # an error the worker raised (torch: "Caught ... in DataLoader worker process N") came from a live one
            if lost is None and "in DataLoader worker process" not in str(e):
                try:
                    died = dead_worker_error(self.loader)
                except RuntimeError as told:  # by torch's SIGCHLD handler, meanwhile
                    died = told
                lost = None if died is None else self.worker_lost(died)
            if lost is None:
                raise
            raise lost from None

    def peer_lost(self, e: RuntimeError) -> ProcessLost | None:
        """gloo's error in a collective whose peer is gone (a rank killed, or failed outside an agreement) as
        the line to tell; None for any other error. (NCCL reports a lost peer through its own watchdog.)"""
        if self.dist.world_size == 1 or not any(f"Connection {w} by peer" in str(e) for w in ("reset", "closed")):
            return None
        return ProcessLost(f"{self.run_dir}: rank {self.dist.rank} lost its connection to another process of the "
                           "run, which stopped (its own line, or torchrun's summary, says why); "
                           f"{self._checkpoint_kept()}")

    def _checkpoint_kept(self) -> str:
        if self._checkpoint_step is None:
            return "no checkpoint was written yet: rerun with --resume to start it again"
        return f"checkpoint.pt keeps step {self._checkpoint_step}: rerun with --resume to continue"

    def _raise_pending(self) -> None:
        """Raise rank 0's failure to log metrics, kept for the next agreement (the others are past it)."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            raise pending

    def _diverged(self, what: str) -> None:
        """Stop a run gone non-finite before anything of it is saved. Called on every process alike after a
        step (the loss is all-reduced), or on rank 0 alone inside an agreement (its weights at a save)."""
        kept = ("no checkpoint was written yet" if self._checkpoint_step is None
                else f"checkpoint.pt keeps step {self._checkpoint_step}")
        message = f"{self.run_dir}: {what}: stopped without saving it ({kept}; metrics.jsonl shows the terms)"
        if self.dist.main:
            raise TrainingDiverged(message)
        raise PeerFailure(0, message, 1, this_rank=self.dist.rank)  # rank 0 says it

    def model_meta(self) -> dict:
        return {"dataset": self.cfg.dataset, "classes": list(CLASSES[self.cfg.dataset]),
                "num_classes": self.num_classes, "width": self.cfg.width, "grid": self.index.grid.to_json(),
                "mode": self.cfg.mode, "step": self.step, "epoch": self.epoch, "seed": self.cfg.seed}

    def _load_checkpoint(self) -> None:
        with failing_together(self.dist):  # a bad checkpoint, or rank 0 failing to rewrite the metrics
            self._restore(read_checkpoint(self.run_dir / CHECKPOINT_NAME))
        if self.dist.world_size > 1:  # which validations are done decides who validates: rank 0's reading
            shared = [self._validated, self._best_val]
            dist.broadcast_object_list(shared, src=0)
            self._validated, self._best_val = shared

    def _restore(self, state: dict) -> None:
        trained, now = state.get("config") or {}, self.cfg.to_dict()
        changed = fixed_setting_changes(trained, now)  # config.json edited by hand would change the run silently
        if changed:
            k = changed[0]
            raise InputError(self.run_dir / CONFIG_NAME, f"{k} is {now[k]!r}, but {CHECKPOINT_NAME} was trained with "
                                                         f"{trained[k]!r} (only {', '.join(RESUME_MUTABLE)} may change "
                                                         "on resume)")
        pools = self._pool_scans()
        if state.get("pool_scans", pools) != pools:  # (not in checkpoints before it was)
            raise InputError(self.run_dir / CHECKPOINT_NAME, f"was trained on other scans than those of {self.cfg.store}"
                                                             " (another store or dataset root, or the labeled list "
                                                             "edited?): --resume needs the scans the run was trained on")
        self.sampler.check_state(state["sampler"], self.run_dir / CHECKPOINT_NAME)
        threads = state.get("torch_threads")  # (not in checkpoints before it was)
        if self.device.type == "cpu" and threads not in (None, torch.get_num_threads()) and self.dist.main:
            warnings.warn(SegprepWarning(
                f"{self.run_dir / CHECKPOINT_NAME}: its last steps ran with {threads} torch thread(s), this resume "
                f"with {torch.get_num_threads()}: on the CPU the weights will differ from an uninterrupted run's, "
                f"more with every step (torch's CPU BatchNorm sums its statistics in an order that depends on the "
                f"thread count); --threads {threads} continues exactly"), stacklevel=2)
        with weights_of(self.run_dir / CHECKPOINT_NAME):
            load_weights(self.model, state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None and state["scheduler"] is not None:
            self.scheduler.load_state_dict(state["scheduler"])
        if state["scaler"]:  # {} from a run without the scaler (amp off, bf16, CPU): this one starts afresh
            self.scaler.load_state_dict(state["scaler"])
        self._skipped = int(state.get("skipped_steps", 0))  # (not in checkpoints before it was counted)
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        if "cuda" in rng and self.device.type == "cuda":
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        self.epoch, self.step_in_epoch, self.step = int(state["epoch"]), int(state["step_in_epoch"]), int(state["step"])
        self._checkpoint_step = self.step
        self._elapsed_before = float(state.get("elapsed_s", 0.0))
        if self.dist.main:  # (the other processes get the validations from rank 0)
            validations = [json.loads(ln) for ln in _lines_up_to(self.run_dir / VAL_NAME, self.step)]
            self._validated = {v.get("step") for v in validations}
            self._best_val = max((v for v in validations if v.get("miou") is not None), key=lambda v: v["miou"],
                                 default=None)  # the first of equals: a later one must be better to replace it
            # lines logged after the checkpoint (a run killed between checkpoints) are dropped: their steps are redone
            for name in (METRICS_NAME, VAL_NAME):
                _keep_lines_up_to(self.run_dir / name, self.step)
            if _model_step(self.run_dir / MODEL_NAME) != self.step:  # killed (or disk full) between the two files
                with deferred_interrupts():
                    save_inference_model(self.model, self.run_dir / MODEL_NAME, self.model_meta())
            if self._best_val is not None and self._best_val["step"] == self.step and \
                    _model_step(self.run_dir / BEST_MODEL_NAME) != self.step:  # killed before it was written
                self._save_best_model(self._best_val)

    def _elapsed(self) -> float:
        return self._elapsed_before + (time.perf_counter() - self._t_start if hasattr(self, "_t_start") else 0.0)

    # ---- one step ---------------------------------------------------------------------------

    @property
    def module(self):
        return self.ddp if self.ddp is not None else self.model

    def gamma(self, epoch: int | None = None) -> float:
        return self.loss_cfg.gamma(self.epoch if epoch is None else epoch, self.cfg.epochs)

    def compute_loss(self, batch, gamma: float) -> StepResult:
        """The loss of one batch (already on the device) and what to log. See segprep.train.objective."""
        inputs = model_inputs(batch, self.cfg, self.model.t_samples)
        ac = (torch.autocast(self.device.type, dtype=self.amp_dtype) if self.amp_dtype is not None
              else contextlib.nullcontext())
        with ac:
            out = self.module(batch.points, batch.batch_size, **inputs.kwargs)
        return batch_loss(out, batch, inputs, self.cfg, self.loss_cfg, gamma, self.num_classes)

    def train_step(self, batch, gamma: float | None = None) -> dict:
        """One optimizer step on `batch` (moved to the device here). Returns the step's values as floats
        (averaged over processes)."""
        self.model.train()
        batch = batch.to(self.device, non_blocking=True)
        g = self.gamma() if gamma is None else gamma
        res = self.compute_loss(batch, g)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(res.loss).backward()
        if self.cfg.grad_clip is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        lr = self.optimizer.param_groups[0]["lr"]
        self.scaler.step(self.optimizer)
        self.scaler.update()
        if self.scheduler is not None:
            self.scheduler.step()
        values = self._reduce(res.values)
        values["gamma"], values["lr"] = g, lr
        return values

    def _reduce(self, values: dict) -> dict:
        names = sorted(values)
        vec = torch.stack([torch.as_tensor(values[n]).detach().to(self.device, torch.float64).reshape(())
                           for n in names])  # one device -> host copy per step
        if self.dist.world_size > 1:
            vec = vec.to(collective_device())
            dist.all_reduce(vec)
            vec = vec / self.dist.world_size
        return {n: float(v) for n, v in zip(names, vec.cpu().tolist())}

    # ---- the loop ---------------------------------------------------------------------------

    @property
    def planned_steps(self) -> int:
        """The step this run stops at: epochs x steps_per_epoch, or max_steps if smaller."""
        return self.total_steps if self.cfg.max_steps is None else min(self.total_steps, self.cfg.max_steps)

    def done(self) -> bool:
        if self.cfg.max_steps is not None and self.step >= self.cfg.max_steps:
            return True
        return self.epoch >= self.cfg.epochs

    def _stop_before_the_end(self, request: StopRequest) -> bool:
        """Whether to stop before the run's last step: any process has received a stop signal. Every process
        gets the same answer (after the last step there is nothing to stop, and nothing is all-reduced)."""
        if self.step >= self.planned_steps:
            return False
        return self._stop_anywhere(request)

    def _stop_anywhere(self, request: StopRequest) -> bool:
        """Whether any process has received a stop signal (the same answer on every process)."""
        return any_process(request.signal is not None, self.dist)

    def run(self, stop_on_signals: bool = False, request: StopRequest | None = None) -> dict:
        """Train until the last epoch or max_steps; checkpoint and model written. Returns a summary. With
        stop_on_signals (the CLI), SIGTERM / SIGUSR1 stop the run after the step in progress, checkpointed
        (summary["stopped"]); without, they act as they would have (by default: kill the process). `request`:
        the stop requests of a caller that listens for them already (train: from before the start-up)."""
        if request is not None:
            return self._run(request)
        with stop_requests(STOP_SIGNALS if stop_on_signals else ()) as request:
            return self._run(request)

    def _run(self, request: StopRequest) -> dict:
        cfg = self.cfg
        self._t_start = time.perf_counter()
        first_step = self.step
        wait_total = step_total = 0.0
        metrics_file = None
        with failing_together(self.dist):
            if self.dist.main:
                try:
                    metrics_file = open(self.run_dir / METRICS_NAME, "a")
                except OSError as e:
                    raise write_error(self.run_dir / METRICS_NAME, e) from None
        last_saved = self.step if self._resuming else None  # the checkpoint resumed from
        if self.step_in_epoch >= self.steps_per_epoch:  # resumed from a checkpoint_every save at an epoch's end
            self.epoch, self.step_in_epoch = self.epoch + 1, 0
            last_saved = None  # that checkpoint says the epoch is still running
        try:
            stopped = self._stop_before_the_end(request)  # during the start-up: the checkpoint of where it is
            # resumed where a validation was stopped (or newly asked for)
            stopped = stopped or not self._validate(request)
            while not self.done() and not stopped:
                self.sampler.set_epoch(self.epoch, self.step_in_epoch)
                it = None
                try:
                    while self.step_in_epoch < self.steps_per_epoch and not self.done():
                        t0 = time.perf_counter()
                        with failing_together(self.dist):  # a bad scan or chunk one process reads stops all
                            self._raise_pending()
                            if it is None:  # starts the persistent workers, or resets them (waiting for each)
                                it = self._from_workers(lambda: iter(self.loader))
                            batch = self._from_workers(lambda: next(it))
                            if isinstance(batch, CarriedInputError):
                                raise batch.error()
                        t1 = time.perf_counter()
                        values = self.train_step(batch)
                        if self.device.type == "cuda":
                            torch.cuda.synchronize(self.device)
                        t2 = time.perf_counter()
                        self.step += 1
                        self.step_in_epoch += 1
                        wait_total += t1 - t0
                        step_total += t2 - t0
                        m = {"step": self.step, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch, **values,
                             "time": t2 - t0, "data_wait": (t1 - t0) / max(t2 - t0, 1e-12),
                             "elapsed": self._elapsed(), "steps_total": self.planned_steps}
                        finite = math.isfinite(values["loss"])
                        if metrics_file is not None and (self.step % cfg.log_every == 0 or self.done() or not finite):
                            try:
                                metrics_file.write(strict_json.dumps(m, sort_keys=True) + "\n")
                                metrics_file.flush()
                            except OSError as e:  # raised where the processes agree: the next batch or save
                                self._pending = write_error(self.run_dir / METRICS_NAME, e)
                        if self.dist.main and self.progress is not None:
                            self.progress(m)
                        # a NaN / inf loss leaves NaN weights (except under fp16, whose scaler skips the step)
                        if not finite and not self.scaler.is_enabled():
                            self._diverged(f"the loss is not finite at step {self.step} ({values['loss']})")
                        self._skipped = 0 if finite else self._skipped + 1
                        if self._skipped == MAX_SKIPPED_STEPS:
                            self._diverged(f"the loss is not finite at {self._skipped} steps in a row, up to step "
                                           f"{self.step} ({values['loss']}; the fp16 gradient scaler skipped them)")
                        if cfg.checkpoint_every is not None and self.step % cfg.checkpoint_every == 0:
                            self.save_checkpoint()
                            last_saved = self.step
                        if self._stop_before_the_end(request):
                            stopped = True
                            break
                finally:
                    del it
                if self.step_in_epoch >= self.steps_per_epoch:
                    self.epoch, self.step_in_epoch = self.epoch + 1, 0
                    self.save_checkpoint()  # every epoch
                    last_saved = self.step
                    if not stopped and self._stop_before_the_end(request):
                        stopped = True  # arrived during that save
                    if not stopped:
                        stopped = not self._validate(request)
            if last_saved != self.step:
                self.save_checkpoint()
            if not stopped:  # the model of a run cut short by max_steps (a no-op when its epoch's was done)
                stopped = not self._validate(request)
        finally:
            if metrics_file is not None:
                with contextlib.suppress(OSError):  # it retries a failed write, already reported (_pending)
                    metrics_file.close()
        steps = self.step - first_step
        return {"run_dir": str(self.run_dir), "steps": self.step, "steps_this_run": steps,
                "epoch": self.epoch, "epochs": cfg.epochs, "steps_per_epoch": self.steps_per_epoch,
                "seconds": time.perf_counter() - self._t_start,
                "data_wait_fraction": wait_total / step_total if step_total else 0.0,
                "world_size": self.dist.world_size, "device": str(self.device), "backend": self.backend,
                "labeled": len(self.index.labeled), "unlabeled": len(self.index.unlabeled),
                # the signal, or None; a process told by another to stop names no signal of its own
                "stopped": (request.name or "a stop signal to another process") if stopped else None,
                "stop_signal": request.signal if stopped else None,
                "val": self._last_val, "best_val": self._best_val}

    def _validate(self, request: StopRequest) -> bool:
        """Validate the model of the last checkpoint when it is due (at the end of an epoch, by
        segprep.train.validation.validation_due; and at the run's last step, also mid-epoch under max_steps)
        and not done yet; False when a stop request ended the validation (--resume redoes it) or came while
        it ran."""
        if self.val_set is None or self.step in self._validated:
            return True
        at_epoch_end = self.step_in_epoch == 0 and validation_due(self.epoch, self.cfg.val_every, self.cfg.epochs)
        if not (at_epoch_end or (self.step == self.planned_steps and self.step > 0)):
            return True
        t0 = time.perf_counter()
        net = self.model.net  # the inference model: backbone + vox head, as in model.pt
        if self.dist.world_size > 1:  # each process's BatchNorm statistics are its own: take model.pt's
            for buffer in net.buffers():
                dist.broadcast(buffer, src=0)
        net.eval()
        try:
            cm = self.val_set.confusion(net, self.device, self.dist, lambda: self._stop_anywhere(request))
        finally:
            net.train()
        if cm is None:
            return False
        result = {"step": self.step, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                  **self.val_set.record(cm), "seconds": time.perf_counter() - t0}
        result["best"] = result["miou"] is not None and (self._best_val is None
                                                         or result["miou"] > self._best_val["miou"])
        with failing_together(self.dist):  # the line first: a resume at its step restores model_best.pt (_restore)
            if self.dist.main:
                append_line(self.run_dir / VAL_NAME, result)
                if result["best"]:
                    self._save_best_model(result)
        self._validated.add(self.step)
        self._last_val = result
        if result["best"]:
            self._best_val = result
        if self.dist.main and self.on_validation is not None:
            self.on_validation(result)
        return not self._stop_before_the_end(request)  # a signal during the validation's last scan or its writes

    def _save_best_model(self, line: dict) -> None:
        with deferred_interrupts():
            save_inference_model(self.model, self.run_dir / BEST_MODEL_NAME,
                                 {**self.model_meta(), "val_split": line["split"], "val_miou": line["miou"]})

    def close(self) -> None:
        """Stop the DataLoader workers (they ignore SIGTERM, so nothing else would end them promptly on an
        error), release the run directory, leave the process group."""
        try:
            loader = getattr(self, "loader", None)  # None when __init__ failed before making it
            workers = getattr(loader, "_iterator", None)  # persistent workers' iterator (torch's attribute)
            if workers is not None and hasattr(workers, "_shutdown_workers"):
                loader._iterator = None
                workers._shutdown_workers()
        finally:
            try:
                if self._lock is not None:
                    lock, self._lock = self._lock, None
                    lock.release()
                for hold in self._store_holds:
                    hold.release()
                self._store_holds = []
            finally:
                if self.dist.initialized_here and dist.is_initialized():
                    dist.destroy_process_group()


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, progress=None,
          stop_on_signals: bool = False, on_validation=None) -> dict:
    """Train (or resume) a run in `run_dir`; returns the summary of `Trainer.run`. With stop_on_signals, a stop
    signal during the start-up (nuScenes' index: ~20 s) stops the run before its first step, checkpointed, and
    one during the close of a finished run leaves it finished."""
    with stop_requests(STOP_SIGNALS if stop_on_signals else ()) as request:
        trainer = Trainer(cfg, run_dir, resume=resume, progress=progress, on_validation=on_validation)
        try:
            try:
                return trainer.run(request=request)
            finally:
                trainer.close()
        except RuntimeError as e:  # a worker's death told by torch's SIGCHLD handler, or a peer gone, mid-step
            lost = trainer.worker_lost(e) or trainer.peer_lost(e)
            if lost is None:
                raise
            raise lost from None
