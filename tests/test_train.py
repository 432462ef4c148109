"""Training engine, data layer and `segprep train`: losses go down, exact resume, DDP, the inference model,
bad input, augmentation of points and rays alike, and the rendering geometry end to end.

Data (built once per test session, shared between xdist workers under a file lock): synthetic nuScenes
(2 scenes x 4 keyframes: 4 train + 4 val scans, 6 cameras at 400 x 225) -> calib --labeled-fraction 0.5
(2 labeled + 2 unlabeled train scans) -> masks --generator slic -> rays --min-cover; and synthetic
SemanticKITTI (2 scans, 1 camera at 310 x 94) -> calib -> rays --min-cover. All through `python -m segprep`.
Runs are tiny (width 4, at most 3000 points per scan, 150 rays per view, one thread).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cli_process
import numpy as np
import pytest
import torch
from shared import built_once

from segprep.errors import InputError

pytestmark = pytest.mark.usefixtures("one_torch_thread")



def segprep_cli(*args, env=None, timeout=300):
    return cli_process.run(args, env=dict(os.environ, OMP_NUM_THREADS="1", **(env or {})), timeout=timeout)


def _check(r):
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def build_data(base: Path) -> dict:
    """The synthetic datasets and stores (see the module doc), built once per session."""
    n, k = base / "nuscenes", base / "kitti"
    _check(segprep_cli("synth", "--format", "nuscenes", "--out", n, "--scans", 4, "--sequences", 2,
                       "--image-scale", 0.25))
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", n, "--store", base / "n.zarr",
                       "--labeled-fraction", 0.5))
    _check(segprep_cli("masks", "--dataset", "nuscenes", "--root", n, "--store", base / "n.zarr",
                       "--generator", "slic"))
    _check(segprep_cli("rays", "--dataset", "nuscenes", "--root", n, "--store", base / "n.zarr", "--min-cover"))
    _check(segprep_cli("synth", "--format", "semantickitti", "--out", k, "--scans", 2, "--image-scale", 0.25))
    _check(segprep_cli("calib", "--dataset", "semantickitti", "--root", k, "--store", base / "k.zarr"))
    _check(segprep_cli("rays", "--dataset", "semantickitti", "--root", k, "--store", base / "k.zarr", "--min-cover"))


def shared_data(tmp_path_factory) -> dict:
    base = built_once(tmp_path_factory, "segprep-train-data", build_data)
    return {"n_root": base / "nuscenes", "n_store": base / "n.zarr", "k_root": base / "kitti",
            "k_store": base / "k.zarr", "base": base}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return shared_data(tmp_path_factory)



def tiny(data, **kw):
    from segprep.train.config import TrainConfig

    base = dict(dataset="nuscenes", root=str(data["n_root"]), store=str(data["n_store"]), width=4, max_points=3000,
                rays_per_view=150, threads=1, epochs=2, deterministic=True, mode="nerf")
    base.update(kw)
    return TrainConfig(**base).validate()


# ---- losses go down on a fixed batch --------------------------------------------------------------

def _fixed_batch(trainer):
    from segprep.train.data import collate

    return collate([trainer.dataset[k] for k in trainer.sampler.batch_keys(0, 0)])


def test_every_loss_term_decreases_on_a_fixed_batch(data, tmp_path):
    """nerf mode: L3D_vox, L3D_nerf and L2D_nerf; perspective mode: its 3D pseudo-label term. H_th is
    raised so that pseudo-labels exist from the first step (at initialisation every rendered ray is
    nearly uniform, above the paper's 1.6)."""
    from segprep.train.engine import Trainer

    tr = Trainer(tiny(data, entropy_threshold=10.0, schedule="constant", lr=3e-3, max_points=2000, rays_per_view=100),
                 tmp_path / "nerf")
    batch = _fixed_batch(tr)
    assert batch.num_labeled == 1 and batch.batch_size == 2 and batch.ray_origin.shape[0] > 0
    hist = [tr.train_step(batch, gamma=1.0) for _ in range(6)]
    for term in ("vox3d", "nerf3d", "nerf2d"):
        first, last = hist[0][term], hist[-1][term]
        assert first > 0 and last < first, (term, [h[term] for h in hist])
    assert hist[0]["rays_labeled"] > 0.5 and hist[0]["segments_kept"] > 0

    tr = Trainer(tiny(data, mode="perspective", schedule="constant", lr=3e-3, max_points=2000), tmp_path / "persp")
    batch = _fixed_batch(tr)
    assert batch.proj_point.numel() > 0 and batch.ray_origin.shape[0] == 0
    hist = [tr.train_step(batch) for _ in range(4)]
    for term in ("vox3d", "persp3d"):
        assert hist[-1][term] < hist[0][term], (term, [h[term] for h in hist])


def test_the_step_gives_the_pseudo_labelers_each_image_and_labels_only_unlabeled_points(data, tmp_path, monkeypatch):
    """nerf: the confidence sampler pools a segment id within one image (batch.ray_image), not across a scan's
    cameras; perspective: its 3D pseudo-labels never replace a labeled scan's points."""
    import dataclasses

    import segprep.train.engine as engine
    import segprep.train.objective as objective
    import segprep.train.pseudo_labels as pseudo_labels

    calls = []
    real_sampler = pseudo_labels.confidence_sampler
    monkeypatch.setattr(pseudo_labels, "confidence_sampler", lambda probs, view, segment, *a, **k: (
        calls.append((view, segment)), real_sampler(probs, view, segment, *a, **k))[1])
    tr = engine.Trainer(tiny(data, entropy_threshold=10.0, max_points=2000, rays_per_view=100), tmp_path / "nerf")
    batch = _fixed_batch(tr)
    assert len(torch.unique(batch.ray_image)) > len(torch.unique(batch.ray_batch))  # several images per scan
    tr.train_step(batch, gamma=1.0)
    [(view, segment)] = calls
    assert torch.equal(view, batch.ray_image) and torch.equal(segment, batch.ray_segment)

    real_perspective = objective.perspective_pseudo_labels

    def every_point_class_0(*args, **kwargs):
        pp = real_perspective(*args, **kwargs)
        return dataclasses.replace(pp, point_labels=torch.zeros_like(pp.point_labels))

    monkeypatch.setattr(objective, "perspective_pseudo_labels", every_point_class_0)
    tr = engine.Trainer(tiny(data, mode="perspective", max_points=2000), tmp_path / "persp")
    batch = _fixed_batch(tr)
    assert batch.num_labeled == 1 and batch.batch_size == 2
    assert tr.train_step(batch)["points_pseudo_labeled"] == 1.0  # every unlabeled point, no labeled one


def test_vox_loss_on_points_is_its_own_term_and_goes_down(data, tmp_path):
    """vox_loss "points" (ScribbleKITTI's default) trains the vox head on the points' logits: same init and
    batch, another value than on voxel labels, and it decreases."""
    from segprep.train.engine import Trainer

    hist = {}
    for on in ("voxels", "points"):
        tr = Trainer(tiny(data, mode="sup-only", vox_loss=on, schedule="constant", lr=3e-3, max_points=2000),
                     tmp_path / on)
        batch = _fixed_batch(tr)
        hist[on] = [tr.train_step(batch)["vox3d"] for _ in range(4)]
    assert hist["points"][-1] < hist["points"][0], hist
    assert abs(hist["points"][0] - hist["voxels"][0]) > 1e-4, hist


def test_max_steps_past_the_schedule_is_told(data, tmp_path):
    """The schedule (epochs x steps per epoch) ends a run, and --epochs cannot change on --resume: a --max-steps
    beyond it says where the run will stop, instead of a silent 0-step resume."""
    from segprep.errors import SegprepWarning
    from segprep.train.engine import Trainer

    with pytest.warns(SegprepWarning, match=r"--max-steps 50 lies past the schedule's end: 1 epoch\(s\) x 2 step"
                                            r"\(s\) = 2; the run stops at step 2"):
        tr = Trainer(tiny(data, mode="sup-only", epochs=1, max_steps=50), tmp_path / "run")
    assert tr.planned_steps == 2
    tr.close()


# ---- modes --------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["sup-only", "no-sam", "perspective"])
def test_ablation_modes_train_and_log_their_terms(data, tmp_path, mode):
    from segprep.train.engine import train

    s = train(tiny(data, mode=mode, max_steps=1), tmp_path / "run")
    assert s["steps"] == 1
    m = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[0])
    assert m["vox3d"] > 0 and 0 <= m["data_wait"] <= 1 and m["lr"] > 0 and m["gamma"] == 1.0
    if mode == "sup-only":
        assert s["unlabeled"] == 0 and "nerf3d" not in m and "persp3d" not in m and m["points"] <= 3000
    elif mode == "no-sam":
        assert m["nerf3d"] > 0 and "nerf2d" in m and m["rays"] == 6 * 150 and "segments" not in m
    else:
        assert m["persp3d"] > 0 and 0 < m["points_pseudo_labeled"] <= 1 and "nerf3d" not in m
    sd = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["model"]
    assert any(k.startswith("nerf.") for k in sd) == (mode == "no-sam")


def test_a_training_run_keeps_the_groups_it_reads_from_being_replaced(data, tmp_path):
    """While a nerf run is open, `rays --overwrite` / `masks --overwrite` (which would move the group away and
    recreate it empty) are refused, one line, exit 2; once it is closed they run. sup-only reads neither."""
    from segprep.train.engine import Trainer

    store = tmp_path / "n.zarr"
    shutil.copytree(data["n_store"], store)
    rays = ("rays", "--dataset", "nuscenes", "--root", data["n_root"], "--store", store, "--min-cover", "--overwrite")
    masks = ("masks", "--dataset", "nuscenes", "--root", data["n_root"], "--store", store, "--generator", "slic",
             "--overwrite")
    tr = Trainer(tiny(data, store=str(store), max_steps=1), tmp_path / "run")
    try:
        for args, group in ((rays, "rays"), (masks, "masks")):
            r = segprep_cli(*args)
            assert r.returncode == 2 and r.stderr.splitlines() == [
                f"error: {store / group}: is in use by another segprep process (a masks / rays job writing it, or a "
                "train run reading it); not replacing it (stop that job first)"], r.stderr
    finally:
        tr.close()
    _check(segprep_cli(*rays))
    tr = Trainer(tiny(data, store=str(store), mode="sup-only", max_steps=1), tmp_path / "sup")
    try:
        _check(segprep_cli(*masks))
    finally:
        tr.close()


# ---- a DataLoader worker killed (out of memory) -----------------------------------------------------

def test_a_killed_dataloader_worker_is_one_line_naming_the_checkpoint_to_resume_from(data, tmp_path):
    """SIGKILL to `segprep train`'s DataLoader worker once step 3 is logged (2 steps per epoch), as the kernel's
    out-of-memory killer does: torch raises `DataLoader worker (pid N) is killed by signal: Killed.` (from its
    SIGCHLD handler, wherever the main thread is) or `... exited unexpectedly`; the command ends with one line
    naming the checkpoint kept (exit 1), and --resume finishes the run."""
    import re
    import signal
    import time

    cfg = tiny(data, workers=1, epochs=3, max_points=1000, rays_per_view=30)
    conf, run = tmp_path / "tiny.json", tmp_path / "run"
    conf.write_text(json.dumps(cfg.to_dict()))
    p = cli_process.start(["train", "--config", conf, "--out", run], env=dict(os.environ, OMP_NUM_THREADS="1"))
    metrics, deadline = run / "metrics.jsonl", time.monotonic() + 200
    while p.poll() is None and time.monotonic() < deadline and (
            not metrics.exists() or len(metrics.read_text().splitlines()) < 3):
        time.sleep(0.02)
    for pid in Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split():
        os.kill(int(pid), signal.SIGKILL)
    out, err = p.communicate(timeout=200)
    m = re.fullmatch(f"error: {re.escape(str(run))}: " + r"DataLoader worker \(pid(\(s\))? \d+\) (is killed by signal: "
                     r"Killed|exited unexpectedly) \(out of memory\? fewer --workers need less\); checkpoint.pt "
                     r"keeps step (\d+): rerun with --resume to continue\n", err)
    assert p.returncode == 1 and m, (p.returncode, err)
    assert int(m[3]) == torch.load(run / "checkpoint.pt", weights_only=False)["step"] in (2, 4)
    r = _check(segprep_cli("train", "--out", run, "--resume"))
    assert "step 6 (" in r.stdout, r.stdout


@pytest.mark.parametrize("at", ["batch", "reset"])
@pytest.mark.parametrize("sigchld", ["torch-handler", "ignored"])
def test_a_worker_dying_while_receiving_from_it_is_told_as_its_death(data, tmp_path, monkeypatch, sigchld, at):
    """The race of the test above that torch loses (in 5 to 7 % of random kills): the worker is SIGKILLed while
    the main process receives from it (step 3's batch, or its reply to epoch 2's reset of the persistent
    workers), so receiving fails (connection reset, or EOF) while the worker is not reaped yet. torch's SIGCHLD
    handler then tells it while segprep waits for the worker, or not at all (its iterator gone). Either way the
    run ends on the worker's death and epoch 1's checkpoint (2 steps per epoch)."""
    import errno
    import signal

    from torch.utils.data._utils.worker import _ResumeIteration
    from torch.utils.data.dataloader import _MultiProcessingDataLoaderIter

    from segprep.errors import ProcessLost
    from segprep.train.engine import train

    receive, batches, replaced = _MultiProcessingDataLoaderIter._try_get_data, [], []

    def receive_from_a_dying_worker(self, *args, **kwargs):
        ok, got = receive(self, *args, **kwargs)  # (False, None) on torch's 5 s timeouts: not counted
        if ok and isinstance(got[0], _ResumeIteration) == (at == "reset"):
            batches.append(None)
            if at == "reset" or len(batches) == 3:
                if sigchld == "ignored":
                    replaced.append(signal.signal(signal.SIGCHLD, signal.SIG_DFL))
                else:
                    assert callable(signal.getsignal(signal.SIGCHLD))  # torch's
                os.kill(self._workers[0].pid, signal.SIGKILL)
                raise ConnectionResetError(errno.ECONNRESET, "Connection reset by peer")
        return ok, got

    monkeypatch.setattr(_MultiProcessingDataLoaderIter, "_try_get_data", receive_from_a_dying_worker)
    try:
        with pytest.raises(ProcessLost) as lost:
            train(tiny(data, workers=1, epochs=3, max_points=1000, rays_per_view=30), tmp_path / "run")
    finally:
        for handler in replaced:  # torch's, which it installs once per process
            signal.signal(signal.SIGCHLD, handler)
    assert re.fullmatch(f"{re.escape(str(tmp_path / 'run'))}: " + r"DataLoader worker \(pid \d+\) is killed by signal: "
                        r"Killed \(out of memory\? fewer --workers need less\); checkpoint.pt keeps step 2: rerun "
                        r"with --resume to continue", str(lost.value)), lost.value


def test_an_error_a_live_worker_raises_is_not_waited_on_as_a_death(data, tmp_path, monkeypatch):
    """A bug in a worker (torch re-raises it as "Caught RuntimeError in DataLoader worker process 0") is the
    worker's own error: raised as it is, without looking for a dead worker."""
    import segprep.train.engine as engine
    from segprep.train.data import ScanDataset

    def broken(self, key):
        raise RuntimeError("a bug in the dataset")

    def no_death_to_look_for(loader, wait_s=2.0):
        raise AssertionError("looked for a dead worker")

    monkeypatch.setattr(ScanDataset, "__getitem__", broken)
    monkeypatch.setattr(engine, "dead_worker_error", no_death_to_look_for)
    with pytest.raises(RuntimeError, match=r"(?s)Caught RuntimeError in DataLoader worker process 0.*a bug in the "):
        engine.train(tiny(data, workers=1, max_steps=1, max_points=1000, rays_per_view=30), tmp_path / "run")


def test_dead_worker_error_waits_for_the_worker_to_be_reaped():
    """None while the workers live (and with none); torch's words for a worker once it is killed, even when
    it dies only after the call began."""
    import signal
    import threading

    from segprep.train.data import dead_worker_error

    items = torch.utils.data.TensorDataset(torch.arange(8.0))
    in_process = torch.utils.data.DataLoader(items)
    next(iter(in_process))
    assert dead_worker_error(in_process, wait_s=0.0) is None
    loader = torch.utils.data.DataLoader(items, num_workers=1, persistent_workers=True,
                                         multiprocessing_context="fork")
    next(iter(loader))  # torch's SIGCHLD handler is installed by now
    handler = signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # the death is for dead_worker_error to find
    try:
        pid = loader._iterator._workers[0].pid
        assert dead_worker_error(loader, wait_s=0.05) is None
        threading.Timer(0.2, os.kill, (pid, signal.SIGKILL)).start()
        told = dead_worker_error(loader, wait_s=30)
        assert str(told) == f"DataLoader worker (pid {pid}) is killed by signal: Killed."
    finally:
        signal.signal(signal.SIGCHLD, handler)
        del loader


# ---- exact resume ---------------------------------------------------------------------------------

def test_resume_continues_to_the_same_weights(data, tmp_path):
    """3 steps straight == 1 step (2 DataLoader workers), stopped by SIGTERM mid-epoch, `segprep train
    --resume` to 3 (1 worker). 2 steps per epoch, so the resumed run crosses an epoch boundary (gamma 1 -> 0,
    a new permutation)."""
    import signal

    from segprep.train.engine import train

    cfg = tiny(data, max_steps=3, max_points=1500, rays_per_view=60)
    train(cfg, tmp_path / "a")

    def preempt(m):  # the scheduler's signal arrives during step 1's bookkeeping
        if m["step"] == 1:
            os.kill(os.getpid(), signal.SIGTERM)

    handler = signal.getsignal(signal.SIGTERM)
    s = train(dataclasses.replace(cfg, workers=2), tmp_path / "b", progress=preempt,
              stop_on_signals=True)  # items do not depend on workers
    assert (s["stopped"], s["stop_signal"], s["steps"]) == ("SIGTERM", signal.SIGTERM, 1)
    assert signal.getsignal(signal.SIGTERM) is handler
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["step_in_epoch"] == 1
    assert len((tmp_path / "b" / "metrics.jsonl").read_text().splitlines()) == 1
    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:  # a step logged after the checkpoint (killed run)
        f.write(json.dumps({"step": 2, "loss": -1.0}) + "\n" + '{"step": 3, "lo')  # and a torn line
    r = _check(segprep_cli("train", "--out", tmp_path / "b", "--resume", "--max-steps", 3, "--workers", 1,
                           "--val-every", 2))  # validates only the last step, mid-epoch 2 (none is due before)
    assert "step 3 (2 this run" in r.stdout
    assert "step 3 (1 step into epoch 2): val mIoU " in r.stdout, r.stdout
    assert [json.loads(x)["step"] for x in (tmp_path / "b" / "val.jsonl").read_text().splitlines()] == [3]
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 3 and a["epoch"] == b["epoch"] == 1
    assert a["model"].keys() == b["model"].keys()
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[x], sb[x]) for x in sa)
    ma = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in mb] == [1, 2, 3]
    assert [x["loss"] for x in ma] == [x["loss"] for x in mb] and [x["lr"] for x in ma] == [x["lr"] for x in mb]
    assert [x["gamma"] for x in mb] == [1.0, 1.0, 0.0]
    # resuming may not change what the run is; a finished run resumed again does nothing
    from segprep.train.config import TrainConfig, resume_config

    with pytest.raises(InputError, match="cannot change width"):
        resume_config(TrainConfig.load(tmp_path / "b" / "config.json"), {"width": 8, "max_steps": 9})
    assert train(dataclasses.replace(cfg, max_steps=3), tmp_path / "b", resume=True)["steps_this_run"] == 0
    with pytest.raises(InputError, match="already holds a run"):
        train(cfg, tmp_path / "b")


def test_two_runs_with_the_same_seed_write_the_same_files(data, tmp_path):
    """model.pt and config.json byte for byte; checkpoint.pt too but for its wall-clock elapsed_s (it saves the
    global numpy and Python generators for an exact resume: they are seeded as torch's is)."""
    import io
    import random

    from segprep.train.engine import train

    cfg = tiny(data, max_steps=1, max_points=1500, rays_per_view=60)
    for run in ("a", "b"):
        random.random(), np.random.random()  # whatever ran before in the process
        train(cfg, tmp_path / run)

    def without_time(run):
        state = torch.load(tmp_path / run / "checkpoint.pt", weights_only=False)
        assert state.pop("elapsed_s") > 0
        buf = io.BytesIO()
        torch.save(state, buf)
        return buf.getvalue()

    for name in ("model.pt", "config.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert without_time("a") == without_time("b")


# ---- validation during training --------------------------------------------------------------------

def test_validation_logs_every_epoch_keeps_the_best_and_leaves_training_alone(data, tmp_path):
    """val_every 1 over 2 epochs: a val.jsonl line per epoch whose numbers are `evaluate`'s for that model;
    model_best.pt is the best line's model; the weights are those of the same run without validation,
    bitwise. A SIGTERM during the first validation stops the run there (its checkpoint written, no line);
    --resume redoes that validation first and ends with the uninterrupted run's lines and weights."""
    import signal

    from segprep.train.engine import Trainer, train
    from segprep.train.evaluate import evaluate

    cfg = tiny(data, max_points=1000, rays_per_view=40)
    train(cfg, tmp_path / "plain")
    val_cfg = dataclasses.replace(cfg, val_every=1)
    seen = []
    s = train(val_cfg, tmp_path / "a", on_validation=seen.append)
    lines = [json.loads(x) for x in (tmp_path / "a" / "val.jsonl").read_text().splitlines()]
    assert [(v["epoch"], v["step"], v["split"], v["scans"]) for v in lines] == [(1, 2, "val", 4), (2, 4, "val", 4)]
    assert seen == lines and s["val"] == lines[-1]
    final = evaluate(tmp_path / "a", "nuscenes", data["n_root"], split="val", write=False)
    assert (final["miou"], final["iou"], final["points_evaluated"]) == (lines[-1]["miou"], lines[-1]["iou"],
                                                                        lines[-1]["points_evaluated"])
    best = max(lines, key=lambda v: v["miou"])  # the first of equals
    assert [v["best"] for v in lines] == [True, lines[1]["miou"] > lines[0]["miou"]] and s["best_val"] == best
    of_best = evaluate(tmp_path / "a" / "model_best.pt", "nuscenes", data["n_root"], split="val")
    assert of_best["miou"] == best["miou"] and [Path(f).name for f in of_best["files"]] == [
        "eval_val_model_best.json", "eval_val_model_best.npy"]  # model.pt's eval_val.* are not replaced
    assert torch.load(tmp_path / "a" / "model_best.pt", weights_only=True)["meta"]["val_miou"] == best["miou"]

    def weights(run):
        return torch.load(run / "checkpoint.pt", weights_only=False)["model"]

    plain, a = weights(tmp_path / "plain"), weights(tmp_path / "a")
    assert all(torch.equal(plain[k], a[k]) for k in plain)

    tr = Trainer(dataclasses.replace(val_cfg, workers=1), tmp_path / "b")  # validation reads in a thread
    confusion = tr.val_set.confusion

    def preempted(*args, **kwargs):  # the scheduler's signal arrives as the first validation starts
        os.kill(os.getpid(), signal.SIGTERM)
        return confusion(*args, **kwargs)

    tr.val_set.confusion = preempted
    try:
        s = tr.run(stop_on_signals=True)
    finally:
        tr.close()
    assert (s["stopped"], s["steps"], s["epoch"], s["val"]) == ("SIGTERM", 2, 1, None)
    assert not (tmp_path / "b" / "val.jsonl").exists()
    s = train(val_cfg, tmp_path / "b", resume=True)
    resumed = [json.loads(x) for x in (tmp_path / "b" / "val.jsonl").read_text().splitlines()]
    assert [{k: v for k, v in x.items() if k != "seconds"} for x in resumed] == \
        [{k: v for k, v in x.items() if k != "seconds"} for x in lines]
    b = weights(tmp_path / "b")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # a finished run resumed again validates nothing; a split without labeled scans is refused
    assert train(val_cfg, tmp_path / "b", resume=True)["val"] is None
    with pytest.raises(InputError, match="split 'test'"):
        train(dataclasses.replace(val_cfg, val_split="test"), tmp_path / "never")


def test_the_dataset_is_indexed_once_per_process(data, tmp_path, monkeypatch):
    """Training takes its scans from the store, and the reader it opened serves its DataLoader workers and
    the validation: nuScenes' tables (sample_data.json: ~2.6 M records on trainval) are parsed only for a
    validation split the store lacks, once per process, never by a worker."""
    from segprep.datasets.nuscenes import NuScenesReader
    from segprep.train.engine import train

    parsed = []
    real = NuScenesReader._index

    def index_once(self):
        assert not parsed, f"tables parsed again (process {os.getpid()})"  # a worker's fails its batch
        parsed.append((os.getpid(), self.split))
        return real(self)

    monkeypatch.setattr(NuScenesReader, "_index", index_once)
    s = train(tiny(data, mode="sup-only", max_points=1000, workers=2, val_every=1, max_steps=2), tmp_path / "all")
    assert parsed == [] and s["val"]["scans"] > 0  # the store of every split holds val's scans too
    # a store of the train split (the README's recipe), validated on val
    store = tmp_path / "train.zarr"
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", data["n_root"], "--store", store, "--split",
                       "train", "--labeled-fraction", 0.5))
    s = train(tiny(data, store=str(store), mode="sup-only", max_points=1000, workers=2, val_every=1, max_steps=2),
              tmp_path / "run")
    assert parsed == [(os.getpid(), "val")] and s["steps"] == 2 and s["val"]["scans"] > 0 and s["val"]["split"] == "val"


def test_a_mini_train_store_says_which_of_its_scans_training_leaves_out(tmp_path):
    """The devkit's mini_train holds two official val scenes (scene-0553, scene-0796); training keeps the
    official splits and says so in one warning line, instead of silently using fewer scans."""
    n, store = tmp_path / "n", tmp_path / "s.zarr"
    _check(segprep_cli("synth", "--format", "nuscenes", "--out", n, "--scans", 1, "--sequences", 3,
                       "--image-scale", 0.25))  # scene-0061 (train), scene-0103 (mini_val), scene-0553
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", n, "--store", store, "--split", "mini_train",
                       "--labeled-fraction", 1))
    r = _check(segprep_cli("train", "--dataset", "nuscenes", "--root", n, "--store", store, "--mode", "sup-only",
                           "--max-steps", 1, "--width", 4, "--out", tmp_path / "run"))
    assert r.stderr.splitlines() == [
        f"warning: {store}: 1 of the store's 2 mini_train scans are of scenes in nuScenes' official val split "
        "(of mini_train's scenes, scene-0553, scene-0796 are); segprep keeps the official splits, so training uses "
        "the other 1 (and "
        "--val-split val includes those scenes)"], r.stderr
    assert "1 labeled + 0 unlabeled scans" in r.stdout
    # an option the mode does not use is said to be ignored, not taken silently
    r = _check(segprep_cli("train", "--dataset", "nuscenes", "--root", n, "--store", store, "--mode", "sup-only",
                           "--max-steps", 1, "--width", 4, "--batch-unlabeled", 2, "--out", tmp_path / "run2"))
    assert "warning: --batch-unlabeled is ignored by mode sup-only (it trains on the labeled scans only)" in \
        r.stderr.splitlines(), r.stderr


def test_model_best_follows_the_best_line_across_resumes(data, tmp_path):
    """The best val.jsonl line decides model_best.pt (mIoU made up here): 50 then 40 keeps epoch 1's model; a
    resume cut short mid-epoch by max_steps validates its last step (45, kept: the best is read back from
    val.jsonl), the next resume validates only its epoch's end (44); 60 replaces it. A run killed between the
    best line and model_best.pt gets it back from the checkpoint when resumed."""
    from segprep.train.engine import Trainer

    cfg = tiny(data, max_points=500, rays_per_view=20, epochs=4, val_every=1)
    run_dir, best = tmp_path / "r", tmp_path / "r" / "model_best.pt"

    def run(made_up, max_steps, resume):
        tr = Trainer(dataclasses.replace(cfg, max_steps=max_steps), run_dir, resume=resume)
        record = tr.val_set.record
        tr.val_set.record = lambda cm: {**record(cm), "miou": made_up.pop(0)}
        try:
            return tr.run()
        finally:
            tr.close()

    def lines():
        return [(v["epoch"], v["step_in_epoch"], v["step"], v["miou"], v["best"])
                for v in map(json.loads, (run_dir / "val.jsonl").read_text().splitlines())]

    def best_meta():
        meta = torch.load(best, weights_only=True)["meta"]
        return meta["step"], meta["val_miou"]

    run([50.0, 40.0], 4, False)  # 2 steps per epoch
    assert lines() == [(1, 0, 2, 50.0, True), (2, 0, 4, 40.0, False)] and best_meta() == (2, 50.0)
    s = run([45.0], 5, True)
    assert lines()[2:] == [(2, 1, 5, 45.0, False)] and best_meta() == (2, 50.0) and s["val"]["step"] == 5
    assert run([], 5, True)["val"] is None  # done already
    run([44.0], 6, True)
    assert lines()[3:] == [(3, 0, 6, 44.0, False)] and best_meta() == (2, 50.0)
    s = run([60.0], 8, True)
    assert lines()[4:] == [(4, 0, 8, 60.0, True)] and best_meta() == (8, 60.0) and s["best_val"]["epoch"] == 4
    best.unlink()  # as if killed after the line
    assert run([], 8, True)["steps_this_run"] == 0 and best_meta() == (8, 60.0)


def test_a_resume_rewrites_the_model_of_a_save_cut_between_the_checkpoint_and_the_model(data, tmp_path):
    """save_checkpoint writes checkpoint.pt, then model.pt: a run killed (or out of disk) between the two on its
    last save left model.pt a step behind, and a --resume, finding the run done, kept it. It is rewritten from
    the checkpoint, byte for byte the model the save would have written."""
    from segprep.train.engine import train

    cfg = tiny(data, max_points=500, rays_per_view=20, max_steps=3, checkpoint_every=2)
    train(dataclasses.replace(cfg, max_steps=2), tmp_path / "r")
    older = (tmp_path / "r" / "model.pt").read_bytes()
    train(cfg, tmp_path / "r", resume=True)
    final = (tmp_path / "r" / "model.pt").read_bytes()
    (tmp_path / "r" / "model.pt").write_bytes(older)  # as if killed after checkpoint.pt of step 3
    s = train(cfg, tmp_path / "r", resume=True)
    assert s["steps_this_run"] == 0 and (tmp_path / "r" / "model.pt").read_bytes() == final
    (tmp_path / "r" / "model.pt").unlink()  # killed before the first model.pt of a run
    train(cfg, tmp_path / "r", resume=True)
    assert (tmp_path / "r" / "model.pt").read_bytes() == final


def test_a_resume_on_other_scans_is_refused(data, tmp_path):
    """The sampler's state holds store rows only: a --resume naming another --store / --root with as many scans
    (another dataset of the same size; made here by changing the checkpoint's record of the pools' scan ids)
    went on silently on other data. Refused, naming the checkpoint; a checkpoint without the record resumes."""
    from segprep.errors import InputError
    from segprep.train.engine import train

    cfg = tiny(data, max_points=500, rays_per_view=20, max_steps=1)
    train(cfg, tmp_path / "r")
    path = tmp_path / "r" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    torch.save({**state, "pool_scans": "0" * 64}, path)
    with pytest.raises(InputError, match=r"checkpoint.pt: was trained on other scans than those of .*: --resume "
                                         "needs the scans the run was trained on"):
        train(dataclasses.replace(cfg, max_steps=2), tmp_path / "r", resume=True)
    torch.save({k: v for k, v in state.items() if k != "pool_scans"}, path)  # a checkpoint of an earlier segprep
    assert train(dataclasses.replace(cfg, max_steps=2), tmp_path / "r", resume=True)["steps"] == 2


def test_a_resume_with_another_thread_count_is_told_it_will_not_continue_exactly(data, tmp_path):
    """On the CPU torch's BatchNorm sums its batch statistics in an order that depends on the thread count: a
    resume with another one (a requeue onto a node with other --cpus-per-task) gives other weights, more with
    every step. The run goes on, with a warning saying how to continue exactly."""
    from segprep.errors import SegprepWarning
    from segprep.train.engine import train

    import warnings

    cfg = tiny(data, max_points=500, rays_per_view=20, max_steps=1, threads=1)
    before = torch.get_num_threads()
    try:
        train(cfg, tmp_path / "r")
        assert torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)["torch_threads"] == 1
        with pytest.warns(SegprepWarning, match=r"checkpoint.pt: its last steps ran with 1 torch thread\(s\), this "
                                                r"resume with 2: .* --threads 1 continues exactly"):
            train(dataclasses.replace(cfg, max_steps=2, threads=2), tmp_path / "r", resume=True)
        with warnings.catch_warnings():
            warnings.simplefilter("error", SegprepWarning)  # the same count: nothing to say
            train(dataclasses.replace(cfg, max_steps=3, threads=2), tmp_path / "r", resume=True)
    finally:
        torch.set_num_threads(before)


def test_a_stop_signal_during_the_start_up_stops_before_the_first_step_and_resumes_exactly(data, tmp_path,
                                                                                          monkeypatch):
    """A scheduler's SIGTERM while the run starts (building the index: ~20 s on nuScenes) killed it with no
    line. Now it stops before the first step with a checkpoint of step 0, from which --resume trains exactly
    as a run never stopped."""
    import signal

    import segprep.train.engine as engine

    cfg = tiny(data, max_points=500, rays_per_view=20, max_steps=1)
    engine.train(cfg, tmp_path / "straight")
    build = engine.build_index
    monkeypatch.setattr(engine, "build_index", lambda c: (os.kill(os.getpid(), signal.SIGTERM), build(c))[1])
    handler = signal.getsignal(signal.SIGTERM)
    s = engine.train(cfg, tmp_path / "r", stop_on_signals=True)
    assert (s["stopped"], s["steps"]) == ("SIGTERM", 0) and signal.getsignal(signal.SIGTERM) is handler
    monkeypatch.undo()
    assert torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)["step"] == 0
    assert engine.train(cfg, tmp_path / "r", resume=True)["steps"] == 1
    a = torch.load(tmp_path / "straight" / "checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    close = engine.Trainer.close  # and one while a finished run closes: it stays finished, not stopped
    monkeypatch.setattr(engine.Trainer, "close", lambda tr: (os.kill(os.getpid(), signal.SIGTERM), close(tr))[1])
    s = engine.train(dataclasses.replace(cfg, max_steps=2), tmp_path / "r", resume=True, stop_on_signals=True)
    assert (s["stopped"], s["steps"]) == (None, 2) and signal.getsignal(signal.SIGTERM) is handler


# ---- a run gone non-finite ------------------------------------------------------------------------

def test_a_non_finite_run_stops_before_anything_of_it_is_saved(data, tmp_path):
    """A NaN loss at step 3 (made so here) stops the run right there: checkpoint.pt and model.pt keep epoch 1's
    step 2, and metrics.jsonl shows step 3's terms (logged every 2 steps otherwise). Non-finite weights or
    BatchNorm statistics are never written either."""
    from segprep.errors import TrainingDiverged
    from segprep.train.engine import Trainer

    cfg = tiny(data, max_points=500, rays_per_view=20, epochs=3, log_every=2)
    tr = Trainer(cfg, tmp_path / "a")
    compute = tr.compute_loss

    def nan_at_step_3(batch, gamma):
        res = compute(batch, gamma)
        if tr.step == 2:
            res.loss = res.loss * float("nan")
            res.values["loss"] = res.loss.detach()
        return res

    tr.compute_loss = nan_at_step_3
    with pytest.raises(TrainingDiverged, match=r"loss is not finite at step 3 \(nan\): stopped without saving it "
                                               r"\(checkpoint.pt keeps step 2;"):
        try:
            tr.run()
        finally:
            tr.close()
    ck = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 2 and all(torch.isfinite(v).all() for v in ck["model"].values() if v.is_floating_point())
    assert torch.load(tmp_path / "a" / "model.pt", weights_only=True)["meta"]["step"] == 2
    strict = lambda c: pytest.fail(f"{c} in metrics.jsonl")  # noqa: E731 -- strict JSON: the NaN loss is null
    logged = [json.loads(x, parse_constant=strict) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in logged] == [2, 3] and logged[-1]["loss"] is None  # (log_every 2)

    tr = Trainer(cfg, tmp_path / "b")
    save = tr.save_checkpoint

    def poisoned_save():  # as an fp16 overflow in the forward pass would leave BatchNorm's statistics
        bn = next(m for m in tr.model.modules() if isinstance(m, torch.nn.BatchNorm1d))
        bn.running_var[0] = float("inf")
        save()

    tr.save_checkpoint = poisoned_save
    with pytest.raises(TrainingDiverged, match="weights are not finite after step 2: stopped without saving it "
                                               r"\(no checkpoint was written yet"):
        try:
            tr.run()
        finally:
            tr.close()
    assert not (tmp_path / "b" / "checkpoint.pt").exists() and not (tmp_path / "b" / "model.pt").exists()


def test_fp16s_scaler_skips_non_finite_losses_until_too_many_in_a_row(data, tmp_path):
    """Under fp16 (its GradScaler, here enabled on the CPU) a NaN loss skips the step and leaves the weights
    alone; MAX_SKIPPED_STEPS such steps in a row stop the run as a non-finite loss does without the scaler.
    The resumed run starts a fresh scaler: a run without it saved an empty state."""
    from segprep.errors import TrainingDiverged
    from segprep.train.engine import MAX_SKIPPED_STEPS, Trainer

    cfg = tiny(data, max_points=500, rays_per_view=20, epochs=20, mode="sup-only")
    tr = Trainer(cfg, tmp_path / "a")
    tr.scaler = torch.amp.GradScaler("cpu", enabled=True)
    compute = tr.compute_loss
    nan_steps = {2, 4, 5} | set(range(7, 7 + MAX_SKIPPED_STEPS))  # 0-based steps: isolated ones, then a run

    def nan_loss(batch, gamma):
        res = compute(batch, gamma)
        if tr.step in nan_steps:
            res.loss = res.loss * float("nan")
            res.values["loss"] = res.loss.detach()
        return res

    tr.compute_loss = nan_loss
    weights = []
    step = tr.train_step
    tr.train_step = lambda b: (step(b), weights.append([p.detach().clone() for p in tr.model.parameters()]))[0]
    last = 7 + MAX_SKIPPED_STEPS
    with pytest.raises(TrainingDiverged, match=rf"not finite at {MAX_SKIPPED_STEPS} steps in a row, up to step "
                                               rf"{last} \(nan; the fp16 gradient scaler skipped them\)"):
        tr.run()
    assert tr.step == last and len(weights) == last
    unchanged = [all(torch.equal(a, b) for a, b in zip(weights[i - 1], weights[i])) for i in range(1, last)]
    assert unchanged == [i in nan_steps for i in range(1, last)]  # exactly the NaN steps left the weights alone
    tr.close()

    from segprep.train.engine import read_checkpoint, train
    from segprep.train.run_dir import CHECKPOINT_NAME

    train(dataclasses.replace(cfg, max_steps=1), tmp_path / "b")  # no scaler (CPU): its state is {}
    state = read_checkpoint(tmp_path / "b" / CHECKPOINT_NAME)
    assert state["scaler"] == {}
    tr = Trainer(dataclasses.replace(cfg, max_steps=2), tmp_path / "b", resume=True)
    tr.scaler = torch.amp.GradScaler("cpu", enabled=True)  # resumed where fp16 applies (e.g. --device cuda)
    tr._restore(state)
    assert tr.scaler.get_scale() == 65536.0
    tr._skipped = 5  # the count of skipped steps in a row survives a resume (a requeued job keeps counting)
    tr.save_checkpoint()
    tr.close()
    tr = Trainer(dataclasses.replace(cfg, max_steps=2), tmp_path / "b", resume=True)
    assert tr._skipped == 5
    tr.close()


def test_a_failed_metrics_write_is_told_with_its_file_after_the_step_is_checkpointed(data, tmp_path):
    """metrics.jsonl on a full disk (/dev/full): the error names the file (not the bare ENOSPC of the file's
    close), and comes once the step's checkpoint is written (under DDP: where the processes agree)."""
    from segprep.train.engine import Trainer

    tr = Trainer(tiny(data, max_points=500, rays_per_view=20, max_steps=1), tmp_path / "a")
    (tmp_path / "a" / "metrics.jsonl").symlink_to("/dev/full")
    with pytest.raises(OSError) as failure:
        try:
            tr.run()
        finally:
            tr.close()
    assert failure.value.filename == str(tmp_path / "a" / "metrics.jsonl") and "cannot write" in str(failure.value)
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["step"] == 1


# ---- the inference model -------------------------------------------------------------------------

def test_ctrl_c_is_one_line_and_the_run_resumes(data, tmp_path):
    """SIGINT (Ctrl-C) during `segprep train`: exit 130 and one stderr line saying how to continue; the
    checkpoint of the last finished epoch is kept and `--resume` continues from it."""
    import signal
    import time

    run = tmp_path / "run"
    p = cli_process.start(["train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                           "--mode", "sup-only", "--width", 4, "--max-points", 1500, "--threads", 1, "--epochs", 500,
                           "--max-steps", 1000, "--out", run], env=dict(os.environ, OMP_NUM_THREADS="1"))
    checkpoint, deadline = run / "checkpoint.pt", time.monotonic() + 120
    while p.poll() is None and time.monotonic() < deadline and not checkpoint.exists():
        time.sleep(0.05)
    time.sleep(0.3)  # into the next epoch (Ctrl-C in a checkpoint's write is held back until it is written)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, (out, err)
    assert err.splitlines() == ["error: interrupted; what is finished is kept: rerun with --resume to continue"]
    step = torch.load(checkpoint, weights_only=False)["step"]
    assert step >= 2 and step % 2 == 0  # the last finished epoch's (2 steps per epoch here)
    r = _check(segprep_cli("train", "--out", run, "--resume", "--max-steps", step + 1))
    assert f"step {step + 1} (1 this run" in r.stdout


def test_sigterm_to_the_process_group_stops_after_the_step_with_a_checkpoint(data, tmp_path):
    """A scheduler's SIGTERM to the whole process group (main process and DataLoader worker): the step
    finishes, its checkpoint is written, exit 143 (128 + SIGTERM) and one stderr line. A second train on the
    directory while its lock is held is refused; the run resumes and deletes a killed save's temporary file."""
    import signal
    import socket
    import time

    run = tmp_path / "run"
    p = cli_process.start(["train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                           "--width", 4, "--max-points", 1500, "--rays-per-view", 60, "--threads", 1, "--workers", 1,
                           "--epochs", 500, "--max-steps", 1000, "--out", run],
                          env=dict(os.environ, OMP_NUM_THREADS="1"), new_session=True)
    metrics, deadline = run / "metrics.jsonl", time.monotonic() + 120
    while p.poll() is None and time.monotonic() < deadline and (not metrics.exists() or not metrics.read_text()):
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 128 + signal.SIGTERM, (out, err)
    step = json.loads(metrics.read_text().splitlines()[-1])["step"]
    assert err.splitlines() == [f"error: stopped by SIGTERM after step {step}; the checkpoint is saved: rerun with "
                                "--resume to continue"]
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == step  # mid-epoch too (2 per epoch)
    assert sorted(f.name for f in run.iterdir()) == [".segprep-train.lock", "checkpoint.pt", "config.json",
                                                     "metrics.jsonl", "model.pt"]
    # a second train on the directory while one runs (a requeued job): refused, nothing touched
    from segprep.file_lock import FileLock

    before = {f.name: f.read_bytes() for f in run.iterdir() if not f.name.startswith(".")}
    held = FileLock(run / ".segprep-train.lock")
    assert held.acquire(blocking=False)
    r = segprep_cli("train", "--out", run, "--resume")
    held.release()
    assert r.returncode == 2 and r.stderr.splitlines() == [
        f"error: {run}: another segprep train is using this run directory (pid {os.getpid()} on "
        f"{socket.gethostname()})"], r.stderr
    assert {f.name: f.read_bytes() for f in run.iterdir() if not f.name.startswith(".")} == before
    # ... also without --resume, on a run still starting (config.json, no checkpoint yet): not "it stopped"
    starting = tmp_path / "starting"
    starting.mkdir()
    (starting / "config.json").write_bytes((run / "config.json").read_bytes())
    held = FileLock(starting / ".segprep-train.lock")
    assert held.acquire(blocking=False)
    r = segprep_cli("train", "--out", starting, "--config", starting / "config.json")
    held.release()
    assert r.returncode == 2 and r.stderr.splitlines() == [
        f"error: {starting}: another segprep train is using this run directory (pid {os.getpid()} on "
        f"{socket.gethostname()})"], r.stderr
    # what a SIGKILL during a save leaves: the resumed run (holding the lock) deletes it
    (run / ".checkpoint.pt.segprep-tmp-123-0a1b2c3d").write_bytes(b"partial")  # segprep.atomic_file's
    (run / ".model.pt.segprep-tmp-456-0a1b2c3d").write_bytes(b"partial")
    (run / ".metrics.jsonl.segprep-tmp-789-0a1b2c3d").write_bytes(b"partial")
    (run / ".checkpoint.pt.tmp-321").write_bytes(b"partial")  # the name earlier versions gave it
    r = _check(segprep_cli("train", "--out", run, "--resume", "--max-steps", step + 1))
    assert f"step {step + 1} (1 this run" in r.stdout
    assert not [f for f in run.iterdir() if "tmp-" in f.name]


def test_stop_signal_timing_and_close(data, tmp_path):
    """A stop signal during the epoch-boundary checkpoint stops there, not a step later; one during the last
    step is no stop (the run is complete); close() ends the persistent DataLoader worker and releases the
    run directory, although the worker shares the lock's file description."""
    import multiprocessing
    import signal

    from segprep.file_lock import FileLock
    from segprep.train.engine import Trainer, train

    tr = Trainer(tiny(data, epochs=2, workers=1, max_points=1000, rays_per_view=30), tmp_path / "a")
    save = tr.save_checkpoint

    def save_then_signal():
        save()
        if tr.step == 2:  # the end of epoch 0 (2 steps per epoch)
            os.kill(os.getpid(), signal.SIGTERM)

    tr.save_checkpoint = save_then_signal
    s = tr.run(stop_on_signals=True)
    assert (s["stopped"], s["steps"], s["epoch"]) == ("SIGTERM", 2, 1)
    assert multiprocessing.active_children()  # the worker is still there
    assert not FileLock(tmp_path / "a" / ".segprep-train.lock").acquire(blocking=False)
    tr.close()
    assert not multiprocessing.active_children()
    assert FileLock(tmp_path / "a" / ".segprep-train.lock").acquire(blocking=False)

    def last_step(m):
        if m["step"] == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    s = train(tiny(data, epochs=1, max_points=1000, rays_per_view=30), tmp_path / "b", progress=last_step,
              stop_on_signals=True)
    assert (s["stopped"], s["steps"], s["epoch"]) == (None, 2, 1)


def test_a_run_directory_without_flock_trains_with_a_warning(data, tmp_path, monkeypatch):
    """NFS mounted nolock, Lustre without -o flock: training goes on without the lock (and leaves
    temporaries alone, since it cannot know no other run writes them), saying so in one warning."""
    import errno
    import warnings

    import segprep.file_lock
    from segprep.errors import SegprepWarning
    from segprep.train.engine import train

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(segprep.file_lock.fcntl, "flock", no_flock)
    run = tmp_path / "run"
    run.mkdir()
    (run / ".checkpoint.pt.segprep-tmp-99-0a1b2c3d").write_bytes(b"?")
    with pytest.warns(SegprepWarning, match="training without the run-directory lock") as got:
        assert train(tiny(data, max_steps=1, max_points=1000, rays_per_view=30), run)["steps"] == 1
    [ours] = [w for w in got if issubclass(w.category, SegprepWarning)]  # pytest.warns records torch's too
    assert (run / ".checkpoint.pt.segprep-tmp-99-0a1b2c3d").exists()
    from segprep.cli.main import one_line_warnings

    fmt = one_line_warnings(warnings.formatwarning)
    assert fmt(ours.message, SegprepWarning, "x.py", 1) == f"warning: {ours.message}\n"
    assert fmt("other", UserWarning, "x.py", 1, "") == warnings.formatwarning("other", UserWarning, "x.py", 1, "")


def test_stop_requests_record_the_first_signal_and_restore_the_handlers():
    import signal

    from segprep.interrupts import stop_requests

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1)}
    with stop_requests() as request:
        assert request.signal is None
        os.kill(os.getpid(), signal.SIGUSR1)
        os.kill(os.getpid(), signal.SIGTERM)
        assert (request.signal, request.name) == (signal.SIGUSR1, "SIGUSR1")  # still running: nothing killed
    assert {s: signal.getsignal(s) for s in before} == before


def test_stops_raise_the_first_signal_as_stopped_then_ignore_the_rest():
    import signal

    from segprep.interrupts import Stopped, stops_raise

    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGUSR1)}
    with pytest.raises(Stopped) as stopped:
        with stops_raise():
            try:
                os.kill(os.getpid(), signal.SIGTERM)
            finally:  # the cleanup a Stopped runs is not cut short by a second signal
                os.kill(os.getpid(), signal.SIGUSR1)
    assert (stopped.value.signal, stopped.value.name) == (signal.SIGTERM, "SIGTERM")
    assert not isinstance(stopped.value, Exception)  # no `except Exception` takes it for a failure
    assert {s: signal.getsignal(s) for s in before} == before


def test_a_handler_set_inside_a_stop_block_outlives_it():
    """The CLI ignores stop signals once the command is done (ignore_stops), before `stops_raise` ends: restoring the
    default there would leave a window where a scheduler's SIGTERM kills the finished command without a line."""
    import signal

    from segprep.interrupts import stop_requests, stops_raise

    before = signal.getsignal(signal.SIGTERM)
    mine = lambda signum, frame: None  # noqa: E731
    try:
        for block in (stops_raise, stop_requests):
            with block():
                signal.signal(signal.SIGTERM, mine)
            assert signal.getsignal(signal.SIGTERM) is mine, block
            signal.signal(signal.SIGTERM, before)
    finally:
        signal.signal(signal.SIGTERM, before)


def test_deferred_interrupts_finish_the_block_then_raise():
    import signal

    from segprep.interrupts import deferred_interrupts

    done = []
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupts():
            with deferred_interrupts():  # nested: the outer block ends first too
                os.kill(os.getpid(), signal.SIGINT)
                done.append("inner")
            done.append("outer")
    assert done == ["inner", "outer"] and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with deferred_interrupts():  # no signal: nothing raised
        done.append("quiet")


def test_deferred_interrupts_hold_a_python_sigchld_handler_until_the_block_ends(tmp_path):
    """torch's SIGCHLD handler (DataLoader workers) raises when a worker died; raised inside torch.save it would
    become "unexpected pos". Held: the checkpoint is written whole, then the handler's error comes."""
    import signal

    from segprep.interrupts import deferred_interrupts
    from segprep.train.model import atomic_torch_save

    calls = []

    def like_torch(signum, frame):
        calls.append(signum)
        raise RuntimeError("DataLoader worker (pid 1) is killed by signal: Killed.")

    before = signal.signal(signal.SIGCHLD, like_torch)
    try:
        with pytest.raises(RuntimeError, match=r"^DataLoader worker \(pid 1\) is killed"):
            with deferred_interrupts():
                os.kill(os.getpid(), signal.SIGCHLD)
                atomic_torch_save({"x": torch.arange(10)}, tmp_path / "a.pt")
                assert calls == []
        assert calls == [signal.SIGCHLD] and signal.getsignal(signal.SIGCHLD) is like_torch
        assert torch.equal(torch.load(tmp_path / "a.pt")["x"], torch.arange(10))
    finally:
        signal.signal(signal.SIGCHLD, before)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # not a Python handler: left as it is
    try:
        with deferred_interrupts():
            assert signal.getsignal(signal.SIGCHLD) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGCHLD, before)


def test_inference_model_has_no_nerf_parameters(data, tmp_path):
    from segprep.model import Cylinder3D
    from segprep.train.engine import Trainer
    from segprep.train.model import load_inference_model

    tr = Trainer(tiny(data, max_steps=1), tmp_path / "run")
    tr.run()
    doc = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert doc["state_dict"] and all(k.startswith("net.") for k in doc["state_dict"])
    assert doc["meta"]["dataset"] == "nuscenes" and doc["meta"]["num_classes"] == 16 and doc["meta"]["step"] == 1
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["model"]
    assert any(k.startswith("nerf.") for k in ckpt)
    inf, _ = load_inference_model(tmp_path / "run")
    n_inf = sum(p.numel() for p in inf.parameters())
    assert n_inf == sum(p.numel() for p in tr.model.net.parameters())
    assert n_inf < sum(p.numel() for p in tr.model.parameters())
    # the training checkpoint gives the same network through Cylinder3D.from_state_dict(prefix="net.")
    net = Cylinder3D.from_state_dict(ckpt, prefix="net.", backend="torch").eval()
    tr.model.net.eval()
    pts = torch.from_numpy(tr.dataset.reader.load(tr.index.infos[tr.index.labeled[0]]).points[:2000])
    with torch.no_grad():
        ref = tr.model.net([pts])["point_logits"]
        assert torch.equal(net([pts])["point_logits"], ref) and torch.equal(inf([pts])["point_logits"], ref)


# ---- DDP --------------------------------------------------------------------------------------

def torchrun_2(port_base: int) -> list[str]:
    """A torchrun command line for 2 local processes, up to `-m`; each test its own port range."""
    exe = shutil.which("torchrun")
    launcher = [exe] if exe else [sys.executable, "-m", "torch.distributed.run"]
    return launcher + ["--nproc_per_node", "2", "--master_port", str(port_base + os.getpid() % 1000)]


def test_two_process_gloo_ddp(data, tmp_path):
    cfg = tiny(data, max_steps=2, deterministic=False, max_points=1000, rays_per_view=50)
    conf = tmp_path / "tiny.json"
    conf.write_text(json.dumps({k: v for k, v in cfg.to_dict().items() if k != "max_steps"}))
    r = subprocess.run(torchrun_2(29500) + ["-m", "segprep", "train", "--config", str(conf),
                                            "--out", str(tmp_path / "run"), "--max-steps", "2", "--device", "cpu",
                                            "--val-every", "1"],
                       capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 process(es) on cpu" in r.stdout
    # validation: each process predicts half of the 4 val scans; the sum is what `evaluate` gives for model.pt
    from segprep.train.evaluate import evaluate

    val = [json.loads(x) for x in (tmp_path / "run" / "val.jsonl").read_text().splitlines()]
    assert [(v["epoch"], v["scans"]) for v in val] == [(1, 4), (2, 4)]
    final = evaluate(tmp_path / "run", "nuscenes", data["n_root"], split="val", write=False)
    assert (final["miou"], final["points_evaluated"]) == (val[-1]["miou"], val[-1]["points_evaluated"])
    assert f"epoch 2 (step 2): val mIoU {val[-1]['miou']:.2f} over 4 scans" in r.stdout
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2]  # rank 0 writes, once per step
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ck["world_size"] == 2 and ck["step"] == 2 and (tmp_path / "run" / "model.pt").is_file()
    # with 2 processes an epoch is 1 step (2 labeled scans / (1 per batch x 2 processes))
    assert ck["epoch"] == 2 and lines[1]["epoch"] == 1


def _agree_in_a_process(store_path, rank, fails, results):
    import torch.distributed as dist

    from segprep.errors import PeerFailure
    from segprep.train.distributed import DistInfo, failing_together

    dist.init_process_group("gloo", store=dist.FileStore(store_path, 2), rank=rank, world_size=2)
    try:
        for case, failing in enumerate(fails):  # one agreement per case, in the same order on both ranks
            try:
                with failing_together(DistInfo(rank, 2)):
                    if rank in failing:
                        raise InputError(f"file{rank}", "bad") if case != 2 else OSError(28, "disk full", "ckpt")
                results.put((rank, case, None))
            except PeerFailure as e:
                results.put((rank, case, ("peer", e.rank, e.message, e.exit_code, e.this_rank)))
            except (InputError, OSError) as e:
                results.put((rank, case, ("own", str(e))))
    finally:
        dist.destroy_process_group()


def _build_a_rank(cfg, run, rank: int, rendezvous: str, results) -> None:
    import torch.distributed as dist

    from segprep.datasets.nuscenes import NuScenesReader
    from segprep.train.engine import Trainer

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2")
    dist.init_process_group("gloo", store=dist.FileStore(rendezvous, 2), rank=rank, world_size=2)  # no port
    parsed, index = [], NuScenesReader._index
    NuScenesReader._index = lambda self: parsed.append(self.split) or index(self)
    try:
        trainer = Trainer(cfg, run)
        try:
            results.put((rank, parsed, trainer.val_set.scans))
        finally:
            trainer.close()
    except BaseException as e:  # noqa: BLE001 -- told to the test
        results.put((rank, repr(e), None))


def test_ddp_validation_scans_come_from_rank_0(data, tmp_path):
    """A validation split training's store lacks (val; the store holds train): rank 0 alone finds its scans
    in nuScenes' tables (~20 s and ~2.3 GiB a process on trainval) and hands them to rank 1 (which still
    reads category.json, to check the label files' indices)."""
    import multiprocessing as mp

    from segprep.train.evaluate import labeled_split

    store = tmp_path / "train.zarr"
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", data["n_root"], "--store", store, "--split",
                       "train", "--labeled-fraction", 0.5))
    cfg = tiny(data, store=str(store), mode="sup-only", val_every=1, device="cpu", deterministic=False)
    ctx = mp.get_context("fork")
    results = ctx.Queue()
    procs = [ctx.Process(target=_build_a_rank, args=(cfg, tmp_path / "run", r, str(tmp_path / "rendezvous"), results))
             for r in (0, 1)]
    for p in procs:
        p.start()
    try:
        got = dict((rank, (parsed, scans)) for rank, parsed, scans in (results.get(timeout=120) for _ in procs))
    finally:
        for p in procs:
            p.join(timeout=30)
            p.kill()
    _, want = labeled_split("nuscenes", data["n_root"], None, "val")
    assert got[0] == (["val"], want) and got[1] == ([], want), got


def test_failing_together_stops_every_process_and_names_the_first_failure(tmp_path):
    """Two gloo processes: nobody fails -> both go on; rank 1 alone fails -> it raises its own error, rank 0
    a PeerFailure naming rank 1 (exit code 2 for bad input); an OSError (disk full) carries exit code 1; both
    fail -> rank 0's own error, rank 1 a PeerFailure naming rank 0 (so an error everyone meets is said once)."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    results = ctx.Queue()
    fails = [(), (1,), (0,), (0, 1)]
    procs = [ctx.Process(target=_agree_in_a_process, args=(str(tmp_path / "store"), r, fails, results))
             for r in (0, 1)]
    for p in procs:
        p.start()
    got = {}
    for _ in range(2 * len(fails)):
        rank, case, outcome = results.get(timeout=60)
        got[rank, case] = outcome
    for p in procs:
        p.join(timeout=30)
        assert p.exitcode == 0
    assert got[0, 0] is None and got[1, 0] is None
    assert got[1, 1] == ("own", "file1: bad") and got[0, 1] == ("peer", 1, "file1: bad", 2, 0)
    assert got[0, 2][0] == "own" and got[1, 2] == ("peer", 0, "ckpt: disk full", 1, 1)
    assert got[0, 3] == ("own", "file0: bad") and got[1, 3] == ("peer", 0, "file0: bad", 2, 1)


def test_ddp_input_errors_are_one_line_and_every_rank_stops(data, tmp_path):
    """Under torchrun, an error every rank meets (an --out that holds a run) and one only rank 0 meets (the
    run directory's lock is held) each give one error line, and the job ends (no rank waits for a peer). A
    bad scan that one rank reads in a batch: its own error line, no "Connection closed by peer" from the other."""
    from segprep.file_lock import FileLock
    from segprep.train.run_dir import LOCK_NAME

    cfg = tiny(data, deterministic=False, max_points=1000, rays_per_view=50)
    conf = tmp_path / "tiny.json"
    conf.write_text(json.dumps(cfg.to_dict()))
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(conf.read_text())  # a run killed before its first checkpoint

    def torchrun(*args, out=run):
        r = subprocess.run(torchrun_2(31500) + ["-m", "segprep", "train", "--out", str(out), "--device", "cpu",
                                                *args],
                           capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=120)
        return r.returncode, [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]

    code, errors = torchrun("--config", str(conf))  # every rank: "already holds a run"
    assert code != 0 and errors == [f"error: {run}: already holds a run that stopped before its first checkpoint "
                                    "(use --resume to start it over, with any settings, or another --out)"], errors
    code, errors = torchrun("--width", "abc")  # a usage error: said once per node, not by every rank
    assert code != 0 and len(errors) == 1 and "'--width'" in errors[0], errors
    lock = FileLock(run / LOCK_NAME)
    assert lock.acquire(blocking=False)
    try:
        code, errors = torchrun("--resume")  # rank 0 only: the lock
    finally:
        lock.release()
    assert code != 0 and len(errors) == 1, errors
    assert errors[0].startswith(f"error: {run}: another segprep train is using this run directory (pid {os.getpid()}")
    assert sorted(p.name for p in run.iterdir()) == sorted(["config.json", LOCK_NAME])  # nothing written:
    assert (run / "config.json").read_text() == conf.read_text()  # (a saved config would be indented)
    code, errors = torchrun("--resume", "--epochs", "0")  # a setting every rank refuses alike: said by rank 0 only
    assert code != 0 and errors == ["error: --epochs must be at least 1"], errors

    # one labeled scan with NaN coordinates (same size: the start's checks pass): the one rank that reads it in
    # step 1 fails while the other reaches the step's gradient all-reduce, which would have failed with
    # "Connection closed by peer"
    import numpy as np

    from segprep.train.index import build_index

    root = tmp_path / "root"
    shutil.copytree(data["n_root"], root)
    index = build_index(cfg)
    scan = root / index.infos[index.labeled[0]].lidar
    points = np.fromfile(scan, dtype=np.float32)
    points[:5] = np.nan
    points.tofile(scan)
    code, errors = torchrun("--config", str(conf), "--root", str(root), out=tmp_path / "run2")
    assert code != 0 and all("non-finite coordinates" in e and str(scan) in e for e in errors), errors
    assert len([e for e in errors if not e.startswith("error: rank ")]) == 1, errors  # rank 0 may add `rank 1: …`


def test_ddp_ranks_stop_together_when_one_is_signalled(data, tmp_path):
    """SIGTERM to rank 1 only: both processes stop after the same step (they agree after every step), and
    rank 0 writes the checkpoint of that step and says so."""
    import signal
    import time

    cfg = tiny(data, deterministic=False, max_points=1000, rays_per_view=50, epochs=500)
    conf = tmp_path / "tiny.json"
    conf.write_text(json.dumps(cfg.to_dict()))
    run = tmp_path / "run"
    p = subprocess.Popen(torchrun_2(30500) + ["-m", "segprep", "train", "--config", str(conf), "--out", str(run),
                                              "--device", "cpu"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    metrics, deadline = run / "metrics.jsonl", time.monotonic() + 200
    while p.poll() is None and time.monotonic() < deadline and (not metrics.exists() or not metrics.read_text()):
        time.sleep(0.05)

    def rank_of(pid):
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        return next((int(e[5:]) for e in env if e.startswith(b"RANK=")), None)

    workers = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
    os.kill(next(int(w) for w in workers if rank_of(w) == 1), signal.SIGTERM)
    out, err = p.communicate(timeout=200)
    step = json.loads(metrics.read_text().splitlines()[-1])["step"]
    assert f"error: stopped by a stop signal to another process after step {step}; the checkpoint is saved" in err, err
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == step and ck["world_size"] == 2
    # resumed with validation newly asked for (1 step per epoch here): the epoch of the checkpoint is validated
    # first, then the next one; rank 0 tells the other which validations are done
    r = subprocess.run(torchrun_2(30500) + ["-m", "segprep", "train", "--out", str(run), "--resume", "--device", "cpu",
                                            "--max-steps", str(step + 1), "--val-every", "1"],
                       capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    val = [json.loads(x) for x in (run / "val.jsonl").read_text().splitlines()]
    assert [(v["epoch"], v["step"]) for v in val] == [(step, step), (step + 1, step + 1)]

    # SIGKILL to rank 1 (the out-of-memory killer taking a whole process): rank 0 meets the lost peer in a
    # collective (gloo: "Connection reset / closed by peer") and says so in one line naming the checkpoint
    p = subprocess.Popen(torchrun_2(30500) + ["-m", "segprep", "train", "--out", str(run), "--resume", "--device",
                                              "cpu", "--max-steps", str(step + 100)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    logged, deadline = len(metrics.read_text().splitlines()), time.monotonic() + 200
    while p.poll() is None and time.monotonic() < deadline and len(metrics.read_text().splitlines()) < logged + 2:
        time.sleep(0.05)
    workers = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
    os.kill(next(int(w) for w in workers if rank_of(w) == 1), signal.SIGKILL)
    out, err = p.communicate(timeout=200)
    kept = torch.load(run / "checkpoint.pt", weights_only=False)["step"]
    assert p.returncode != 0 and [x for x in err.splitlines() if x.startswith("error: ")] == [
        f"error: {run}: rank 0 lost its connection to another process of the run, which stopped (its own line, or "
        f"torchrun's summary, says why); checkpoint.pt keeps step {kept}: rerun with --resume to continue"], err


# ---- the data layer -----------------------------------------------------------------------------

def test_cuda_device_backend_and_autocast_choices(monkeypatch):
    """The CUDA-only choices, with torch.cuda faked (this machine has no GPU): the process's GPU becomes
    the current device; an explicit GPU index is refused under torchrun; bf16 only on compute capability
    8.0+ and never with spconv (its convolutions cast to fp16 under autocast); spconv only as a CUDA build,
    and not with deterministic."""
    import segprep.model.sparse as sparse
    from segprep.train import device
    from segprep.train.config import TrainConfig

    current = []
    capability = [(9, 0)]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", current.append)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability[0])
    assert device.resolve_device("cuda", local_rank=3, world_size=4) == torch.device("cuda", 1)
    assert device.resolve_device("cuda:1") == torch.device("cuda", 1) and current == [torch.device("cuda", 1)] * 2
    with pytest.raises(InputError, match="under torchrun would put every process on one GPU"):
        device.resolve_device("cuda:1", local_rank=0, world_size=2)
    with pytest.raises(InputError, match="this machine has 2 CUDA device"):
        device.resolve_device("cuda:2")
    with pytest.raises(InputError, match="not a device"):
        device.resolve_device("gpu0")

    gpu = torch.device("cuda", 0)
    amp = {a: TrainConfig(dataset="nuscenes", root="r", store="s", amp=a).validate() for a in ("auto", "bf16")}
    assert device.autocast_dtype(amp["auto"], gpu, "torch") == torch.bfloat16
    assert device.autocast_dtype(amp["auto"], gpu, "spconv") == torch.float16
    with pytest.raises(InputError, match="spconv computes its convolutions in fp16"):
        device.autocast_dtype(amp["bf16"], gpu, "spconv")
    capability[0] = (7, 5)  # T4: bf16 only emulated
    assert device.autocast_dtype(amp["auto"], gpu, "torch") == torch.float16
    with pytest.raises(InputError, match=r"compute capability 7.5\) has no bf16 arithmetic"):
        device.autocast_dtype(amp["bf16"], gpu, "torch")
    assert device.autocast_dtype(amp["auto"], torch.device("cpu"), "torch") is None

    cuda_build = [False]
    monkeypatch.setattr(sparse, "spconv_cuda_available", lambda: cuda_build[0])
    assert device.resolve_backend("auto", gpu) == "torch"  # CPU-only spconv wheel (or none)
    with pytest.raises(InputError, match="no CUDA build of spconv"):
        device.resolve_backend("spconv", gpu)
    cuda_build[0] = True
    assert device.resolve_backend("auto", gpu) == "spconv"
    assert device.resolve_backend("auto", gpu, deterministic=True) == "torch"
    assert device.resolve_backend("auto", torch.device("cpu")) == "torch"
    with pytest.raises(InputError, match="backend spconv runs on CUDA only"):  # before the run directory is made
        device.resolve_backend("spconv", torch.device("cpu"))


def test_deterministic_sets_a_fixed_cublas_workspace_unless_the_user_chose_one(monkeypatch):
    """torch's deterministic cuBLAS needs CUBLAS_WORKSPACE_CONFIG before the first matmul on the GPU."""
    from segprep.train import device

    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", "")
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG")
    device.use_deterministic_algorithms()
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    assert torch.are_deterministic_algorithms_enabled() and torch.is_deterministic_algorithms_warn_only_enabled()
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", ":16:8")
    device.use_deterministic_algorithms()
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":16:8"


def test_voxel_majority_is_cylinder3ds_vote():
    from segprep.train.objective import voxel_majority

    # voxel 0: 2 x class 3, 1 x class 1 -> 3; voxel 1: class 2 vs ignore, one each -> ignore (ignore is the
    # lowest raw label in Cylinder3D); voxel 2: classes 4 and 1 tie -> 1; voxel 3: no points; voxel 4: 2 ignore
    # (255 and an out-of-range 7) vs 1 x class 0 -> ignore; voxel 5: class 0 alone
    row = torch.tensor([0, 0, 0, 1, 1, 2, 2, 4, 4, 4, 5])
    lab = torch.tensor([3, 1, 3, 2, 255, 4, 1, 255, 7, 0, 0])
    assert voxel_majority(row, lab, 6, 5, ignore_index=255).tolist() == [3, 255, 1, 255, 255, 0]


def test_sampler_shards_mixes_and_is_deterministic():
    from segprep.train.data import LABELED, UNLABELED, MixedBatchSampler

    lab, unl = [0, 1, 2], [3, 4, 5, 6, 7, 8, 9]
    ranks = [MixedBatchSampler(lab, unl, 1, 2, seed=5, rank=r, world_size=2) for r in (0, 1)]
    assert ranks[0].steps_per_epoch == 2  # ceil(7 / (2 * 2)), the labeled pool cycles
    for epoch in (0, 1):
        got = []
        for s in ranks:
            s.set_epoch(epoch)
            for batch in s:
                assert [k[0] for k in batch] == [LABELED, UNLABELED, UNLABELED]
                got += batch
        slots = {(k[0], k[3]) for k in got}
        assert len(slots) == len(got)  # no item is drawn twice by the two processes
        assert len({k[1] for k in got if k[0] == UNLABELED}) >= 6  # 8 draws cover (nearly) the pool of 7
    again = MixedBatchSampler(lab, unl, 1, 2, seed=5, rank=1, world_size=2)
    again.set_epoch(1, start_step=1)
    ranks[1].set_epoch(1)
    assert list(again) == list(ranks[1])[1:]
    with pytest.raises(InputError, match=r"number of processes differs from the checkpoint's \(1 there, 2 now\): "
                                         r"resume it with 1 process in all \(torchrun --nnodes x --nproc_per_node; "
                                         r"1: without torchrun\)"):
        again.check_state(MixedBatchSampler(lab, unl, 1, 2, seed=5, rank=0, world_size=1).state_dict())


@pytest.mark.parametrize("mode", ["nerf", "perspective"])
def test_a_scan_drawn_twice_into_a_batch_is_two_images_to_the_segments(data, mode):
    """A pool that wraps around at an epoch's end can put one scan twice into a batch, augmented twice: its
    rays are two renders (its projections two predictions), and the confidence sampler (perspective's segment
    labels) takes each (image, segment) apart; it pooled the two copies when keyed by the store view row."""
    from segprep.train.data import UNLABELED, ScanDataset, collate
    from segprep.train.index import build_index
    from segprep.train.pseudo_labels import confidence_sampler, perspective_pseudo_labels

    cfg = tiny(data, max_points=2000, mode=mode)
    index = build_index(cfg)
    row = index.unlabeled[0]
    dataset = ScanDataset(cfg, index)
    first, second = dataset[(UNLABELED, row, 0, 0)], dataset[(UNLABELED, row, 0, 1)]
    batch = collate([first, second])
    views = first.ray_view if mode == "nerf" else first.proj_view
    n = len(views)  # the first copy's rays (projections: the copies' points are drawn apart, so their counts differ)
    image = (batch.ray_image if mode == "nerf" else batch.proj_image).numpy()
    segment = (batch.ray_segment if mode == "nerf" else batch.proj_segment).numpy()
    V = len(index.views_of[row])
    assert len(set(image[:n])) == len(set(image[n:])) == V
    assert not set(image[:n]) & set(image[n:])
    assert all(len(set(image[:n][views == v])) == 1 for v in index.views_of[row])  # one id per view and item
    C, masked = 4, segment > 0
    assert masked[:n].any()
    if mode == "nerf":
        probs = torch.zeros((len(image), C), dtype=torch.float64)
        probs[:n, 1], probs[n:, 2] = 1.0, 1.0  # the two copies disagree everywhere
        labels = confidence_sampler(probs, batch.ray_image, batch.ray_segment, threshold=10.0).labels.numpy()
    else:
        N1 = len(first.points)
        probs = torch.zeros((len(batch.points), C), dtype=torch.float64)
        probs[:N1, 1], probs[N1:, 2] = 1.0, 1.0
        pp = perspective_pseudo_labels(probs, batch.proj_point, batch.proj_image, batch.proj_segment)
        labels = pp.segments.labels.numpy()
    assert set(labels[:n][masked[:n]]) == {1} and set(labels[n:][masked[n:]]) == {2}


def test_augmentation_moves_points_and_rays_alike(data):
    """The same key gives the same item; augmented = A p + t for points and ray origins, A d / |A d| for
    directions, with one (A, t) per item; A is a z-rotation (+-45 deg), a flip and an x/y scale."""
    from segprep.train.data import UNLABELED, ScanDataset
    from segprep.train.index import build_index

    cfg = tiny(data, max_points=None)
    index = build_index(cfg)
    row = index.unlabeled[0]
    key = (UNLABELED, row, 3, 1)
    aug = ScanDataset(cfg, index)[key]
    plain = ScanDataset(dataclasses.replace(cfg, augment=False), index)[key]
    again = ScanDataset(cfg, index)[key]
    assert np.array_equal(aug.points, again.points) and np.array_equal(aug.ray_direction, again.ray_direction)
    np.testing.assert_array_equal(aug.ray_segment, plain.ray_segment)
    assert len(aug.ray_origin) == 6 * 150 and set(aug.ray_view) == set(index.views_of[row])
    P, Q = plain.points[:, :3].astype(np.float64), aug.points[:, :3].astype(np.float64)
    X = np.column_stack([P, np.ones(len(P))])
    sol, *_ = np.linalg.lstsq(X, Q, rcond=None)
    A, t = sol[:3].T, sol[3]
    np.testing.assert_allclose(X @ sol, Q, atol=2e-5)  # one affine map (float32 points)
    assert abs(A[2, 2] - 1) < 1e-6 and np.allclose(A[2, :2], 0, atol=1e-6) and np.allclose(A[:2, 2], 0, atol=1e-6)
    k = np.sqrt(abs(np.linalg.det(A[:2, :2])))
    assert 0.95 <= k <= 1.05 and np.abs(t).max() < 1.0
    np.testing.assert_allclose(aug.ray_origin, plain.ray_origin @ A.T + t, atol=1e-4)
    d = plain.ray_direction @ A.T
    np.testing.assert_allclose(aug.ray_direction, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-5)
    assert not np.allclose(A, np.eye(3))


def test_config_files_and_presets(tmp_path, data):
    from segprep.train.config import TrainConfig, resolve_config

    cfg = tiny(data)
    assert (cfg.beta, cfg.lam, cfg.mu, cfg.nu, cfg.gamma_start, cfg.gamma_end) == (0.5, 0.1, 3.0, 1.0, 1.0, 0.0)
    assert cfg.threshold == 1.6 and dataclasses.replace(cfg, dataset="semantickitti").threshold == 1.8
    # L3D_vox on voxel labels, but on points for ScribbleKITTI (scribbles: most voxels vote ignore); a setting wins
    assert [dataclasses.replace(cfg, dataset=d).vox_loss_on for d in ("nuscenes", "semantickitti", "scribblekitti")] \
        == ["voxels", "voxels", "points"]
    assert dataclasses.replace(cfg, dataset="scribblekitti", vox_loss="voxels").vox_loss_on == "voxels"
    assert dataclasses.replace(cfg, vox_loss="points").vox_loss_on == "points"
    cfg.save(tmp_path / "c.json")
    assert TrainConfig.load(tmp_path / "c.json") == cfg
    (tmp_path / "bad.json").write_text('{"widht": 3}')
    with pytest.raises(InputError, match="unknown training setting 'widht'"):
        resolve_config({}, tmp_path / "bad.json")
    pytest.importorskip("yaml")
    (tmp_path / "c.yaml").write_text("dataset: nuscenes\nroot: r\nstore: s\nmode: no-sam\nwidth: 8\n")
    got = resolve_config({"width": 16, "epochs": None}, tmp_path / "c.yaml")
    assert (got.mode, got.width, got.epochs) == ("no-sam", 16, 40)
    assert got.root == str(Path("r").resolve())  # paths made absolute (resume from anywhere)


# ---- bad input --------------------------------------------------------------------------------

def _store_without(data, tmp_path, *groups):
    dst = tmp_path / "s.zarr"
    shutil.copytree(data["n_store"], dst)
    for g in groups:
        shutil.rmtree(dst / g)
    return dst


def test_bad_input_is_one_line_exit_2(data, tmp_path):
    from segprep.train.engine import train

    def refused(match, **kw):
        with pytest.raises(InputError, match=match):
            train(tiny(data, **kw), tmp_path / "never")
        assert not (tmp_path / "never" / "checkpoint.pt").exists()

    no_rays = _store_without(data, tmp_path, "rays")
    refused("no rays group", store=str(no_rays))
    refused("no rays group", store=str(no_rays), mode="no-sam")
    no_masks = tmp_path / "m" / "s.zarr"
    no_masks.parent.mkdir()
    shutil.copytree(data["n_store"], no_masks)
    shutil.rmtree(no_masks / "masks")
    refused("no masks group", store=str(no_masks))
    refused("no masks group", store=str(no_masks), mode="perspective")
    train(tiny(data, store=str(no_masks), mode="no-sam", max_steps=1, max_points=500, rays_per_view=10),
          tmp_path / "nosam")  # needs rays only
    refused("holds dataset 'semantickitti', not 'nuscenes'", store=str(data["k_store"]))
    import zarr

    stale = _store_without(data, tmp_path / "stale")  # rays computed before these masks: no segment ids
    src = zarr.open_group(str(stale / "rays"), mode="r+")["masks_source"]
    src[...] = 999  # another masks job's
    refused(r"\d+ views' rays carry mask segment ids of other masks than the store's \(run `segprep rays "
            r"--segments-only`\)", store=str(stale))
    src[::2] = 0  # (not all: a shard of fill values only is not written)
    refused(r"\d+ views' rays carry no mask segment ids \(run `segprep rays --segments-only`\)", store=str(stale))
    (tmp_path / "empty.txt").write_text("")
    refused(f"{re.escape(str(tmp_path / 'empty.txt'))}: the labeled subset is empty: the list names no train scan "
            "with labels", labeled_list=str(tmp_path / "empty.txt"))  # (it blamed the store)
    refused(r"labeled subset is empty: --labeled-fraction 0.01 of the \d+ train scans with labels is floor\(0.01 x "
            r"\d+\) = 0 scans \(give a larger fraction\)", labeled_fraction=0.01)
    refused("needs unlabeled train scans", labeled_fraction=1.0)
    val_only = tmp_path / "val.zarr"
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", data["n_root"], "--store", val_only, "--split", "val"))
    refused(r"holds no train scans \(its split is 'val'\)", store=str(val_only), mode="sup-only")
    refused(r"was made from v1.0-mini, not --version v1.0-trainval", version="v1.0-trainval")  # its scans are the store's
    elsewhere = tmp_path / "elsewhere"  # the dataset without its LiDAR files: another root
    shutil.copytree(data["n_root"], elsewhere, ignore=shutil.ignore_patterns("*.pcd.bin"))
    refused(rf"LiDAR file is missing \(a scan of the store: is {re.escape(str(elsewhere))} the dataset the store was "
            r"made from\?\)", root=str(elsewhere))
    # through the CLI: one line on stderr, exit code 2
    for args, msg in [(("--mode", "foo"), "unknown mode 'foo'"), (("--store", no_rays), "no rays group"),
                      (("--split-seed", 3), "split_seed 3 seeds the labeled_fraction draw, and no labeled_fraction"),
                      (("--split-seed", 0), "--split-seed seeds the --labeled-fraction draw")]:
        base = {"--dataset": "nuscenes", "--root": data["n_root"], "--store": data["n_store"]}
        argv = []
        given = dict(zip(args[::2], args[1::2]))
        for k, v in {**base, **given}.items():
            argv += [k, v]
        r = segprep_cli("train", *argv, "--out", tmp_path / "cli", "--width", 4, "--max-steps", 1)
        assert r.returncode == 2, r.stderr
        assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1 and msg in r.stderr, r.stderr


@pytest.mark.parametrize("setting,value,msg", [
    ("lr", -1, "lr must be positive, got -1"), ("lr", float("nan"), "lr must be a finite number"),
    ("epochs", 2.5, "epochs must be an integer, got 2.5"), ("density_bias", "x", "density_bias must be a finite number or null"),
    ("threads", 0, "threads must be at least 1"), ("grad_clip", 0, "grad_clip must be positive"),
    ("entropy_threshold", -1, "entropy_threshold must be positive"), ("augment", "yes", "augment must be true or false"),
    ("pct_start", 1.0, "pct_start must be in (0, 1)"), ("split_seed", 3, "split_seed 3 seeds the labeled_fraction")])
def test_a_bad_setting_is_refused_before_the_run_directory_is_written(data, tmp_path, setting, value, msg):
    from segprep.train.config import resolve_config

    base = tiny(data).to_dict()
    with pytest.raises(InputError, match=re.escape(msg)):
        resolve_config({**base, setting: value})


def test_settings_are_coerced_where_a_config_file_is_loose(data):
    from segprep.train.config import resolve_config

    cfg = resolve_config({**tiny(data).to_dict(), "epochs": 3.0, "lr": "1e-3"})  # YAML 1.1 reads 1e-3 as a string
    assert cfg.epochs == 3 and type(cfg.epochs) is int and cfg.lr == 1e-3


def test_a_bad_setting_through_the_cli_writes_no_run(data, tmp_path):
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"epochs": 2.5}))
    run = tmp_path / "run"
    r = segprep_cli("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                    "--config", conf, "--out", run)  # the file's value: told with the file
    assert r.returncode == 2 and r.stderr == f"error: {conf}: epochs must be an integer, got 2.5\n", r.stderr
    r = segprep_cli("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                    "--config", conf, "--epochs", 2, "--lr", -1, "--out", run)  # an option's: told alone
    assert r.returncode == 2 and r.stderr == "error: lr must be positive, got -1.0\n", r.stderr
    conf.write_bytes(b'{"epochs": 2}\xff')
    r = segprep_cli("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                    "--config", conf, "--out", run)
    assert r.returncode == 2 and r.stderr == f"error: {conf}: not UTF-8 text (byte 0xff at offset 13, line 1)\n"
    assert not run.exists()


# ---- geometry end to end, no learning (issue 5 section 6) ------------------------------------------

def _oracle_field(C: int):
    """NeRFField on features [one-hot class (C), occupancy]: logits 10 x class mixture, density
    exp(14 occupancy - 10) (~e^4 where occupied, ~e^-10 in empty space)."""
    from segprep.nerf import NeRFField

    field = NeRFField(C + 1, C, hidden=C + 1)
    with torch.no_grad():
        field.mlp[0].weight.copy_(torch.eye(C + 1))
        field.mlp[0].bias.zero_()
        w = torch.zeros(C + 1, C + 1)
        w[:C, :C] = 10.0 * torch.eye(C)
        w[C, C] = 14.0
        field.mlp[2].weight.copy_(w)
        field.mlp[2].bias.zero_()
        field.mlp[2].bias[C] = -10.0
    return field


def rendered_agreement(dataset, root, store, scans, grid=None) -> tuple[int, int]:
    """(rays whose rendered class is the ground-truth image's class at the ray's pixel, rays whose pixel
    shows a labeled surface), rendering the STORED rays of the first `scans` scans through voxel
    features = one-hot majority class of each voxel's points + occupancy."""
    from segprep.datasets import open_dataset
    from segprep.labels import IGNORE, num_classes, raw_to_train
    from segprep.model.cylinder3d import point_features
    from segprep.model.sparse import SparseTensor, decode_key, linear_key
    from segprep.nerf import render_rays
    from segprep.rays.bundle import sample_distances
    from segprep.rays.store import load_view_rays
    from segprep.store import open_store
    from segprep.synth.groundtruth import NO_SURFACE, read_image_gt
    from segprep.voxel_grid import VoxelGrid

    top = open_store(store, dataset=dataset)
    reader = open_dataset(dataset, root, split=top.attrs["segprep"]["split"])
    C = num_classes(dataset)
    grid = grid or VoxelGrid.preset(dataset)
    field = _oracle_field(C)
    t = torch.from_numpy(sample_distances())
    views = top["views"]
    scan_index, images = views["scan_index"][...], views["image"][...]
    ok = total = 0
    for row, info in enumerate(reader.scans[:scans]):
        scan = reader.load(info)
        _, vox = point_features(scan.points, grid)
        key = linear_key(torch.cat([torch.zeros(len(vox), 1, dtype=torch.int64), vox], 1), grid.size)
        ukey, inv = torch.unique(key, return_inverse=True)
        lab = torch.from_numpy(scan.labels.astype(np.int64))
        valid = lab != IGNORE
        votes = torch.zeros(len(ukey), C, dtype=torch.int64).index_put_(
            (inv[valid], lab[valid]), torch.ones(int(valid.sum()), dtype=torch.int64), accumulate=True)
        feats = torch.zeros(len(ukey), C + 1)
        has = votes.sum(1) > 0
        feats[has, votes[has].argmax(1)] = 1.0
        feats[:, C] = 1.0  # occupied (voxels of unlabeled points too: they block rays but vote no class)
        sparse = SparseTensor(feats, decode_key(ukey, grid.size), grid.size, 1)
        for v in np.flatnonzero(scan_index == row):
            b = load_view_rays(top["rays"], int(v))
            o = torch.from_numpy(np.broadcast_to(b.origin, b.directions.shape).copy())
            with torch.no_grad():
                out = render_rays(field, sparse, o, torch.from_numpy(b.directions.astype(np.float64)),
                                  torch.zeros(len(o), dtype=torch.int64), t, grid=grid)
            pred = out.logits.argmax(1).numpy()
            gt_raw = read_image_gt(root, str(images[v]))["semantic"]
            px = np.floor(b.uv).astype(np.int64)
            raw = gt_raw[px[:, 1], px[:, 0]].astype(np.int64)
            gt = np.where(raw == NO_SURFACE, IGNORE, raw_to_train(dataset, raw))
            hit = gt != IGNORE
            ok += int((pred[hit] == gt[hit]).sum())
            total += int(hit.sum())
    return ok, total


def test_rendering_stored_rays_through_ground_truth_voxels_gives_the_image_class(data):
    """Issue 5 section 6. nuScenes: >= 90 % of the rays that hit a labeled surface render the ground-truth
    image class. SemanticKITTI on the same [240, 180, 20] grid reaches ~86 % only; on a 2x finer grid the
    same stored rays reach >= 90 %. Discretisation, not a bug: under views/T_lidar_cam every pixel-centre
    ray sees in the world exactly the class of the GT image (100 % of the pixels, both datasets), and the
    LiDAR points lie on the camera rays (median 2e-7 m).

    Measured failure causes (% of the labeled-surface rays; stored --min-cover rays, this data recipe;
    true hit = the synthetic world cast along the exact ray):
                                                      KITTI std  KITTI 2x  nuScenes std  nuScenes 2x
      agreement                                          86.2      91.2        92.1          94.9
      rendered > 0.5 m BEHIND the hit (thin objects:      5.4       2.9         2.8           2.5
        a lone occupied voxel, trilinearly interpolated, never gets opaque; KITTI poles: 37 of 48 rays
        render the building behind, nuScenes calls both manmade)
      rendered > 0.5 m IN FRONT, ground-layer voxel       2.8       0.0         0.5           0.0
        (the ground's z bin [-1.79, -1.47) m tops out 0.26 m above the KITTI road, LiDAR 1.73 m high,
        vs 0.05 m above the nuScenes road, LiDAR 1.84 m: grazing rays stop in it metres early)
      rendered in front, other voxel                      1.7       2.5         2.2           0.8
      GT pixel centre != class at the ray's sub-pixel     2.4       2.7         0.7           0.8
        position (KITTI 0.25-scale pixels: 180 px focal, grazing ground)
      at the hit: voxel majority wrong / blending     0.3 / 1.2 0.2 / 0.4   0.3 / 0.8     0.0 / 0.0
      hit above the grid's top cell or beyond far         0.0       0.0         0.7           0.9
    The voxel holding the true hit point has the right majority class for 98.5 % of the KITTI rays
    (the first occupied voxel along the ray for 77 %). One ray per seen point's projection instead of the
    min cover: KITTI 89.5 % (2x: 94.2 %), nuScenes 87.3 % (2x: 87.7 %; 7-9 % aim at points above the grid's
    top cell, which their own rays never reach). A steeper or softer oracle density only trades the behind
    cases for in-front ones (KITTI std 84 %, 74 %, 84 % for exp(20 occ - 10), exp(28 occ - 10), exp(10 occ - 5))."""
    from segprep.voxel_grid import VoxelGrid

    ok, total = rendered_agreement("nuscenes", data["n_root"], data["n_store"], scans=2)
    assert total > 4000 and ok / total >= 0.90, ok / total
    ok, total = rendered_agreement("semantickitti", data["k_root"], data["k_store"], scans=2)
    assert total > 1000 and ok / total >= 0.84, ok / total
    fine = VoxelGrid((480, 360, 40), (0.0, -np.pi, -4.0), (50.0, np.pi, 2.0))
    ok, total = rendered_agreement("semantickitti", data["k_root"], data["k_store"], scans=2, grid=fine)
    assert ok / total >= 0.90, ok / total


def test_perspective_projection_lands_on_the_points_own_class(data):
    """The perspective mode's (point, view, segment) rows: each point's pixel under views/K and
    inv(views/T_lidar_cam) (segprep.geometry conventions) shows the point's own class in the ground-truth
    image for the great majority of points; the segment id is masks/segments at that pixel."""
    from segprep.geometry import invert_T, project, transform_points
    from segprep.labels import IGNORE, raw_to_train
    from segprep.store import open_store
    from segprep.synth.groundtruth import NO_SURFACE, read_image_gt
    from segprep.train.data import LABELED, ScanDataset, point_segments
    from segprep.train.index import build_index

    cfg = tiny(data, mode="perspective", max_points=None, augment=False)
    index = build_index(cfg)
    row = index.labeled[0]  # labeled, so that the points' classes are known; projections do not need labels
    item = ScanDataset(cfg, index)[(LABELED, row, 0, 0)]
    top = open_store(data["n_store"])
    agree = total = 0
    for view in index.views_of[row]:
        seg_map = np.asarray(top["masks"]["segments"][view])

        h, w = (int(x) for x in index.hw[view])
        rows, seg = point_segments(item.points[:, :3].astype(np.float64), index.K[view], index.T_lidar_cam[view],
                                   (h, w), lambda hh, ww, m=seg_map: m[:hh, :ww])
        uv, z = project(index.K[view], transform_points(invert_T(index.T_lidar_cam[view]), item.points[rows, :3]))
        px = np.floor(uv).astype(np.int64)
        assert np.all(z > 0) and np.all((px >= 0) & (px < [w, h]))
        assert np.array_equal(seg, seg_map[px[:, 1], px[:, 0]]) and np.all(seg > 0)
        gt_raw = read_image_gt(data["n_root"], str(top["views"]["image"][view]))["semantic"][px[:, 1], px[:, 0]]
        gt = np.where(gt_raw == NO_SURFACE, IGNORE, raw_to_train("nuscenes", gt_raw.astype(np.int64)))
        lab = item.labels[rows]
        ok = (gt != IGNORE) & (lab != IGNORE)
        agree += int((gt[ok] == lab[ok]).sum())
        total += int(ok.sum())
    assert total > 5000 and agree / total > 0.9, agree / total  # ~96 % (plain rig transform: ~94 %)


@pytest.mark.parametrize("setting", ["seed", "split_seed"])
@pytest.mark.parametrize("value", [-1, 2**64])
def test_a_seed_numpy_or_torch_cannot_take_is_a_bad_setting(data, setting, value):
    """numpy seeds non-negative integers only and torch.manual_seed none from 2**64 on; such a seed used to fail at
    the first step (ValueError, exit 1) with config.json written, which then refused the rerun."""
    from segprep.train.config import resolve_config

    with pytest.raises(InputError, match=re.escape(f"{setting} must be a non-negative integer below 2**64, got {value}")):
        resolve_config({**tiny(data).to_dict(), "labeled_fraction": 0.5, setting: value})


def test_a_bad_seed_through_the_cli_writes_no_run(data, tmp_path):
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"seed": -1}))
    run = tmp_path / "run"
    args = ("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"], "--out", run,
            "--mode", "sup-only", "--width", 4, "--max-steps", 1)
    r = segprep_cli(*args, "--config", conf)  # the file's value: told with the file
    assert r.returncode == 2 and r.stderr == f"error: {conf}: seed must be a non-negative integer below 2**64, got -1\n"
    r = segprep_cli(*args, "--seed", 2**64)
    assert r.returncode == 2 and r.stderr == f"error: seed must be a non-negative integer below 2**64, got {2**64}\n"
    r = segprep_cli(*args, "--seed", -1)  # the option's own range: a usage error
    assert r.returncode == 2 and "train: Invalid value for '--seed': " in r.stderr and r.stderr.count("\n") == 1
    assert not run.exists()
    # a library caller's config is validated by the trainer, before the run directory is written
    from segprep.train.engine import train

    with pytest.raises(InputError, match="seed must be a non-negative integer"):
        train(dataclasses.replace(tiny(data), seed=-1), run)
    assert not run.exists()


def test_resume_and_restart_read_the_settings_as_a_fresh_run_does(data, tmp_path):
    """A YAML config's 2e-3 (a string to YAML 1.1) is the same lr on --resume; a config.json edited by hand is refused
    against checkpoint.pt; a one-cycle schedule torch cannot take is refused before anything is written; a run
    killed before its first checkpoint starts over on --resume with any setting changed; a refused setting from a
    config file names the file."""
    base = ("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"], "--width", 4,
            "--mode", "sup-only", "--device", "cpu")
    conf = tmp_path / "c.yaml"
    conf.write_text("max_points: 1000\nlr: 2e-3\nthreads: 1\n")
    run = tmp_path / "run"
    assert _check(segprep_cli(*base, "--out", run, "--config", conf, "--max-steps", 1)).returncode == 0
    r = _check(segprep_cli(*base, "--out", run, "--config", conf, "--max-steps", 2, "--resume"))
    assert "step 2 (1 this run" in r.stdout, r.stdout
    # a checkpoint whose weights do not fit: one line naming it
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    ck = torch.load(broken / "checkpoint.pt", weights_only=False)
    gone = next(iter(ck["model"]))
    del ck["model"][gone]
    torch.save(ck, broken / "checkpoint.pt")
    r = segprep_cli("train", "--out", broken, "--resume", "--max-steps", 3)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {broken / 'checkpoint.pt'}: the weights do not fit") \
        and gone in r.stderr and r.stderr.count("\n") == 1, r.stderr
    # a library caller's changed setting is refused before config.json is rewritten; a bad option given with a
    # config file is not told as the file's
    from segprep.train.config import TrainConfig, resume_config
    from segprep.train.engine import train

    before = (run / "config.json").read_bytes()
    with pytest.raises(InputError, match="cannot change beta when resuming"):
        train(dataclasses.replace(TrainConfig.load(run / "config.json"), beta=5.0), run, resume=True)
    assert (run / "config.json").read_bytes() == before
    with pytest.raises(InputError, match="--workers must be >= 0") as e:
        resume_config(TrainConfig.load(run / "config.json"), {"workers": -1}, conf)
    assert e.value.path is None
    saved = json.loads((run / "config.json").read_text())
    edited = {**saved, "beta": 5.0, "max_steps": 3}
    (run / "config.json").write_text(json.dumps(edited))
    r = segprep_cli("train", "--out", run, "--resume")
    assert r.returncode == 2 and r.stderr == (f"error: {run / 'config.json'}: beta is 5.0, but checkpoint.pt was "
                                              "trained with 0.5 (only max_steps, workers, device, root, store, "
                                              "threads, prefetch_factor, val_every may change on resume)\n"), r.stderr

    # a one-cycle warm-up of exactly one step (torch's OneCycleLR divides by zero): refused before anything is written
    bad = tmp_path / "bad.yaml"
    bad.write_text("max_points: 1000\nthreads: 1\npct_start: 0.5\nepochs: 1\n")
    r = segprep_cli(*base, "--out", tmp_path / "fresh", "--config", bad)
    assert r.returncode == 2 and r.stderr.startswith("error: pct_start 0.5 of 2 steps is a warm-up of one step"), \
        r.stderr
    assert not (tmp_path / "fresh").exists()
    # a run killed before its first checkpoint (config.json only): refused without --resume, and with it started
    # over with any settings changed
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "config.json").write_text(json.dumps({**saved, "lr": 0.5, "max_steps": None}))
    r = segprep_cli(*base, "--out", killed, "--config", conf, "--max-steps", 1)
    assert r.returncode == 2 and "already holds a run that stopped before its first checkpoint (use --resume to " \
                                 "start it over, with any settings" in r.stderr, r.stderr
    r = _check(segprep_cli("train", "--out", killed, "--resume", "--lr", 1e-3, "--max-steps", 1))
    assert "step 1 (1 this run" in r.stdout and json.loads((killed / "config.json").read_text())["lr"] == 1e-3

    # settings refused from a config file name it
    for text, problem in (("batch_labeled: 0\n", "--batch-labeled must be at least 1"),
                          ("mode: foo\n", "unknown mode 'foo'"), ("backend: foo\n", "backend must be auto, torch or "
                                                                                     "spconv, got 'foo'")):
        conf.write_text(text)
        r = segprep_cli("train", "--dataset", "nuscenes", "--root", data["n_root"], "--store", data["n_store"],
                        "--out", tmp_path / "never", "--config", conf)
        assert r.returncode == 2 and r.stderr.startswith(f"error: {conf}: {problem}"), r.stderr
    assert not (tmp_path / "never").exists()


def test_a_val_split_is_checked_unused_and_amp_on_the_cpu_is_told(data, tmp_path):
    """A val_split no dataset version has is refused even with val_every 0 (a --val-every given on resume would
    meet it, and val_split cannot change then); --amp bf16 on the CPU trains in float32, with a warning line."""
    from segprep.errors import SegprepWarning
    from segprep.train.config import resolve_config
    from segprep.train.engine import Trainer

    with pytest.raises(InputError, match=r"val_split 'bogus' is no split of nuscenes \(expected one of all, "
                                         r"mini_train, mini_val, test, train, val\)"):
        resolve_config({**tiny(data).to_dict(), "val_split": "bogus"})
    with pytest.warns(SegprepWarning, match="--amp bf16 is for CUDA: on the cpu training runs in float32"):
        tr = Trainer(tiny(data, amp="bf16", max_steps=1, device="cpu"), tmp_path / "run")
    try:
        assert tr.amp_dtype is None
    finally:
        tr.close()
