"""`segprep demo`: the whole chain on built-in synthetic data, nothing to download, small enough for a CPU.

Steps (each timed, each output path reported through the caller's `report` callback):

    synth       synthetic dataset (2 sequences x 3 scans at image scale 0.25: one train and one val
                sequence)                                                   -> DIR/data
    calib       the training store, labeled subset floor(0.5 x train scans), and the SAM store with
                the views of the first `sam_scans` scan(s)                  -> DIR/store.zarr, DIR/sam.zarr
    export-sam  a tiny random HQ-SAM exported to ONNX (`export-sam --tiny`)  -> DIR/sam-model
                (with `sam_model`: that exported model directory is checked and used instead)
    masks-sam   SAM automatic masks (tiny grid of prompts) into DIR/sam.zarr group masks
    masks-slic  SLIC superpixels into DIR/store.zarr group masks
    rays        `rays --min-cover` into DIR/store.zarr group rays (segment ids from the SLIC masks)
    train-nerf, train-sup-only
                two short runs (width 4, a few tens of steps)               -> DIR/runs/nerf, DIR/runs/sup-only
    eval-nerf, eval-sup-only
                LiDAR-only evaluation on the val split (the train split when the data has no val
                scans)                                                      -> DIR/runs/*/eval_<split>.json
    figures     segprep.viz.write_figures on the training store and both runs, plus the SAM store's
                masks of its first view                                     -> DIR/figures

**Why two stores, and why training uses SLIC.** A store holds one `masks` group. The demo's SAM is a
tiny model with random weights: its automatic masks are few and arbitrary (about one small or
near-whole-image mask per image), which would give the NeRF loss almost no segments per view. SLIC superpixels give training meaningful
segments, so DIR/store.zarr (the training store) holds SLIC masks and its rays carry SLIC segment ids;
the SAM masks go to a second store, DIR/sam.zarr, calibrated on the same dataset but holding only the
first `sam_scans` scan(s) (on a CPU the SAM decoder costs ~0.1-0.5 s per prompt, so all images would
dominate the demo). With a real checkpoint (`segprep export-sam --checkpoint`) one runs `segprep masks
--model` on the training store instead.

**Reruns.** DIR/demo.json records the settings and every finished step, written after each step. A
rerun on a DIR whose demo is unfinished continues it (finished steps skipped; masks and rays resume
their groups shard by shard (16 views each), training resumes from its checkpoint). A finished demo, a demo with other
settings is refused unless `overwrite`, which removes the demo's own outputs (the names above; nothing else
in DIR) and starts again. A non-empty directory without DIR/demo.json is refused even with `overwrite`.

The library never prints: `report(event, info)` receives "start" / "done" / "skip" events (the CLI
prints them) and `progress(desc, unit)` makes progress wrappers for iterables (the CLI's tqdm).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from segprep import strict_json
from segprep.atomic_file import atomic_write
from segprep.errors import InputError

__all__ = ["DemoSettings", "STEPS", "run_demo", "demo_outputs", "RECORD_NAME"]

RECORD_NAME = "demo.json"
FORMATS = ("nuscenes", "semantickitti")
# every entry of DIR the demo writes (what `overwrite` removes)
OWNED = ("data", "store.zarr", "sam.zarr", "sam-model", "runs", "figures", RECORD_NAME)


@dataclass
class DemoSettings:
    """Every setting of the demo; the defaults are the embedded default run (~2 minutes on 2 CPU cores)."""

    format: str = "nuscenes"  # nuscenes | semantickitti
    sequences: int = 2  # synth: sequence 0 is train, sequence 1 val
    scans: int = 3  # synth: scans per sequence
    image_scale: float = 0.25
    seed: int = 0
    labeled_fraction: float = 0.5  # calib: floor(p * train scans) labeled
    sam_variant: str = "hq"  # export-sam --tiny --variant
    sam_model: str | None = None  # an exported model directory (segprep export-sam) for the SAM store, outside
    #                               the demo directory; None: export a tiny random one into DIR/sam-model
    sam_scans: int = 1  # the SAM store holds the views of the first N scans
    sam_points_per_side: int = 2  # SAM prompt grid per image side
    slic_n_segments: int = 150
    width: int = 4  # Cylinder3D width
    nerf_steps: int = 20
    sup_steps: int = 20
    max_points: int | None = 6000  # random subset of points per scan during training
    rays_per_view: int | None = 128  # random subset of stored rays per view during training
    threads: int | None = None  # torch threads; None: torch's default (OMP_NUM_THREADS, else one per core)
    device: str = "auto"  # training and eval device

    def validate(self) -> DemoSettings:
        if self.format not in FORMATS:
            raise InputError(None, f"the demo runs on {' or '.join(FORMATS)}, not {self.format!r}")
        for name in ("sequences", "scans", "sam_scans", "sam_points_per_side", "slic_n_segments", "width",
                     "nerf_steps", "sup_steps"):
            if int(getattr(self, name)) < 1:
                raise InputError(None, f"demo setting {name} must be at least 1")
        if not 0 <= int(self.seed) < 2**64:  # what numpy and torch.manual_seed both take (as TrainConfig)
            raise InputError(None, f"demo setting seed must be a non-negative integer below 2**64, got {self.seed}")
        if self.sequences * self.scans < 2:
            raise InputError(None, "the demo needs at least 2 scans (1 labeled + 1 unlabeled train scan)")
        if self.sam_model is not None:
            self.sam_model = str(Path(self.sam_model).resolve())  # the record holds where it is, not how it was given
        if self.sam_variant not in ("sam", "hq"):
            raise InputError(None, f"sam_variant must be sam or hq, not {self.sam_variant!r}")
        return self

    @classmethod
    def from_overrides(cls, overrides: dict) -> DemoSettings:
        """Defaults with `overrides` (field -> value, values as strings are converted to the field's type)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        base = cls()
        doc = dataclasses.asdict(base)
        for key, value in overrides.items():
            key = key.replace("-", "_")
            if key not in fields:
                raise InputError(None, f"unknown demo setting {key!r} (expected one of {', '.join(fields)})")
            doc[key] = _convert(value, getattr(base, key), key) if isinstance(value, str) else value
        return cls(**doc).validate()


def _convert(text: str, default, key: str):
    if text.lower() in ("none", "null") and key in ("max_points", "rays_per_view", "threads", "sam_model"):
        return None
    try:
        if isinstance(default, bool):
            return text.lower() in ("1", "true", "yes", "on")
        if isinstance(default, int) or key in ("max_points", "rays_per_view", "threads"):
            return int(text)
        if isinstance(default, float):
            return float(text)
    except ValueError:
        raise InputError(None, f"demo setting {key}: {text!r} is not a number") from None
    return text


# ---- the run -----------------------------------------------------------------------------------

@dataclass
class Context:
    out: Path
    s: DemoSettings
    progress: Callable[[str, str], Callable[[Iterable], Iterable]]
    record: dict

    @property
    def data(self) -> Path:
        return self.out / "data"

    @property
    def store(self) -> Path:
        return self.out / "store.zarr"

    @property
    def sam_store(self) -> Path:
        return self.out / "sam.zarr"

    @property
    def sam_model(self) -> Path:
        return Path(self.s.sam_model) if self.s.sam_model else self.out / "sam-model"

    def run_dir(self, mode: str) -> Path:
        return self.out / "runs" / mode

    @property
    def figures(self) -> Path:
        return self.out / "figures"

    def eval_split(self) -> str:
        """val when the dataset has labeled val scans, else train (a 1-sequence demo)."""
        from segprep.datasets import open_dataset

        reader = open_dataset(self.s.format, self.data, split="val")
        return "val" if any(sc.label is not None for sc in reader.scans) else "train"


def _step_synth(c: Context) -> dict:
    from segprep.synth import synthesize

    s = c.s
    synthesize(s.format, c.data, scans=s.scans, sequences=s.sequences, seed=s.seed, image_scale=s.image_scale,
               overwrite=True)  # atomic and deterministic: a half-done earlier try left nothing behind
    return {"outputs": {"dataset": str(c.data), "ground truth": str(c.data / "segprep_gt")},
            "lines": [f"synthetic {s.format}: {s.sequences} sequence(s) x {s.scans} scans, image scale "
                      f"{s.image_scale}"]}


def _step_calib(c: Context) -> dict:
    from segprep.datasets import open_dataset
    from segprep.store.calib import calibrate, write_calibration

    s = c.s
    a = calibrate(s.format, c.data, c.store, labeled_fraction=s.labeled_fraction, progress=c.progress("calib", "scan"))
    # the SAM store: the same dataset, only the first sam_scans scans (see the module doc)
    sam_reader = open_dataset(s.format, c.data)
    sam_reader.scans = sam_reader.scans[:s.sam_scans]
    params = {"labeled_fraction": None, "split_seed": 0, "labeled_list": None, "demo_first_scans": s.sam_scans}
    b = write_calibration(sam_reader, c.sam_store, set(), params, progress=c.progress("calib sam", "scan"))
    return {"outputs": {"training store": str(c.store), "SAM store": str(c.sam_store)},
            "lines": [f"training store: {a['scans']} scans, {a['views']} views, {a['labeled']} labeled",
                      f"SAM store: the first {b['scans']} scan(s), {b['views']} views"]}


def _step_export_sam(c: Context) -> dict:
    if c.s.sam_model:  # run_demo verified its checksums when this run started
        from segprep.sam.model_dir import read_model_json

        meta = read_model_json(c.sam_model)
        return {"outputs": {"SAM model": str(c.sam_model)},
                "lines": [f"given {meta['variant']} {meta['model_type']} model (checksums verified), not exported"]}
    from segprep.sam.export import export_sam  # torch and the SAM packages: only to export

    meta = export_sam(c.sam_model, c.s.sam_variant, tiny=True, seed=c.s.seed, overwrite=True)
    check = meta["export_check"]
    return {"outputs": {"SAM model": str(c.sam_model)},
            "lines": [f"tiny random {meta['variant']} (encoder.onnx, decoder.onnx, model.json); max |onnx - torch| "
                      f"= {check['max_abs_error']:.2g}"]}


def _check_given_model(path: str, out: Path) -> dict:
    """model.json of a given model directory, its files' checksums verified; refused inside the demo directory."""
    from segprep.sam.model_dir import read_model_json, verify_files

    if Path(path).resolve().is_relative_to(out.resolve()):
        raise InputError(path, "the SAM model directory must be outside the demo directory (--overwrite replaces "
                               "the demo directory's contents)")
    meta = read_model_json(path)
    verify_files(path, meta)
    return meta


def _masks_lines(m: dict) -> list[str]:
    return [f"{m['done_in_store']}/{m['views']} views done ({m['processed']} now, {m['skipped']} before); masks per "
            f"image mean {m['masks_mean']:.1f}"]


def _step_masks_sam(c: Context) -> dict:
    from segprep.masks.run import run_masks
    from segprep.masks.sam_generator import SamMaskGenerator

    n = c.s.sam_points_per_side
    gen = SamMaskGenerator(c.sam_model, provider="auto", points_per_side=n)
    m = run_masks(c.sam_store, c.data, gen, dataset=c.s.format, mode="resume", progress=c.progress("masks sam", "image"))
    why = "training uses the SLIC masks" if c.s.sam_model else \
        "a tiny SAM with random weights gives few, arbitrary masks, so training uses the SLIC masks"
    return {"outputs": {"SAM masks": str(c.sam_store / "masks")},
            "lines": _masks_lines(m) + [f"{n}x{n} prompts per image; {why}"]}


def _step_masks_slic(c: Context) -> dict:
    from segprep.masks.run import run_masks
    from segprep.masks.slic_generator import SlicMaskGenerator

    gen = SlicMaskGenerator(n_segments=c.s.slic_n_segments)
    m = run_masks(c.store, c.data, gen, dataset=c.s.format, mode="resume", progress=c.progress("masks slic", "image"))
    return {"outputs": {"SLIC masks": str(c.store / "masks")},
            "lines": _masks_lines(m) + ["the training store's segments (NeRF pseudo-label segments)"]}


def _step_rays(c: Context) -> dict:
    from segprep.rays.run import run_rays

    r = run_rays(c.store, c.data, dataset=c.s.format, method="min-cover", mode="resume",
                 progress=c.progress("rays", "view"))
    vis = r["visible_total"]
    cover = f", {100.0 * r['covered_total'] / vis:.1f} % of {vis} visible voxels traversed" if vis else ""
    mean = f"rays per view mean {r['rays_mean']:.0f}" if r["processed"] else "nothing left to compute"
    return {"outputs": {"rays": str(c.store / "rays")},
            "lines": [f"{r['done_in_store']}/{r['views']} views done; {mean}{cover}"]}


def _train(c: Context, mode: str, steps: int) -> dict:
    from segprep.train.config import TrainConfig, resolve_config
    from segprep.train.data import MixedBatchSampler
    from segprep.train.engine import read_checkpoint, train
    from segprep.train.index import build_index
    from segprep.train.run_dir import CHECKPOINT_NAME, CONFIG_NAME, METRICS_NAME, MODEL_NAME

    s = c.s
    run = c.run_dir(mode)
    doc = {"dataset": s.format, "root": str(c.data), "store": str(c.store), "mode": mode, "width": s.width,
           "max_points": s.max_points, "rays_per_view": s.rays_per_view, "threads": s.threads, "device": s.device,
           "seed": s.seed, "checkpoint_every": 10, "extra": {"made_by": "segprep demo"}}
    cfg = resolve_config(doc)
    # epochs so that the one-cycle schedule (and gamma) ends at `steps`: steps per epoch as the run's sampler has
    index = build_index(cfg)
    per_epoch = MixedBatchSampler(index.labeled, index.unlabeled, cfg.batch_labeled, cfg.unlabeled_per_batch,
                                  cfg.seed).steps_per_epoch
    cfg = dataclasses.replace(cfg, epochs=max(1, math.ceil(steps / per_epoch)), max_steps=steps)
    resume = (run / CHECKPOINT_NAME).is_file()
    if resume:
        saved = TrainConfig.load(run / CONFIG_NAME)
        if dataclasses.replace(saved, threads=cfg.threads, device=cfg.device) != cfg:
            resume = False
    if not resume and run.exists():
        shutil.rmtree(run)  # an earlier try that wrote no checkpoint (or other settings): start again
    ticks = iter(c.progress(f"train {mode}", "step")(range(steps)))
    if resume:
        done = int(read_checkpoint(run / CHECKPOINT_NAME)["step"])
        for _ in range(min(done, steps)):
            next(ticks, None)
    r = train(cfg, run, resume=resume, progress=lambda m: next(ticks, None))
    for _ in ticks:
        pass
    return {"outputs": {"run": str(run), "model": str(run / MODEL_NAME), "metrics": str(run / METRICS_NAME)},
            "lines": [f"{mode}: step {r['steps']} ({r['steps_this_run']} this run), {r['labeled']} labeled + "
                      f"{r['unlabeled']} unlabeled scans, width {s.width}, {r['device']}"
                      + (" (resumed)" if resume else "")]}


def _step_train_nerf(c: Context) -> dict:
    return _train(c, "nerf", c.s.nerf_steps)


def _step_train_sup(c: Context) -> dict:
    return _train(c, "sup-only", c.s.sup_steps)


def _eval(c: Context, mode: str) -> dict:
    from segprep.train.evaluate import evaluate

    split = c.eval_split()
    r = evaluate(c.run_dir(mode), c.s.format, c.data, split=split, device=c.s.device,
                 progress=c.progress(f"eval {mode}", "scan"))
    miou = "n/a" if r["miou"] is None else f"{r['miou']:.2f}"
    note = "" if split == "val" else " (no val scans in this dataset: evaluated on train)"
    return {"outputs": {"eval table": r["files"][0], "confusion matrix": r["files"][1]},
            "miou": r["miou"], "split": split,
            "lines": [f"{mode} on {split}{note}: mIoU {miou} % over {r['classes_in_mean']} classes, "
                      f"{r['scans']} scans, {r['points_evaluated']} points"]}


def _step_eval_nerf(c: Context) -> dict:
    return _eval(c, "nerf")


def _step_eval_sup(c: Context) -> dict:
    return _eval(c, "sup-only")


def _step_figures(c: Context) -> dict:
    try:
        from segprep.viz import write_figures
    except ImportError as e:
        return {"outputs": {}, "lines": [f"skipped: segprep.viz is not available ({e})"], "figures": []}
    if c.figures.exists():
        shutil.rmtree(c.figures)
    files = write_figures(c.figures, dataset=c.s.format, root=c.data, store=c.store,
                          runs=[c.run_dir("nerf"), c.run_dir("sup-only")])
    try:  # the SAM masks of the SAM store's first view, beside the training store's SLIC figures
        from segprep.viz.masks import masks_figure
    except ImportError:
        pass
    else:
        files.append(masks_figure(c.figures / "sam_masks_view0.png", store=c.sam_store, root=c.data,
                                  dataset=c.s.format, view=0))
    files = [str(f) for f in files]
    return {"outputs": {"figures": str(c.figures)}, "figures": files,
            "lines": [f"{len(files)} figure(s)"] + [f"  {f}" for f in files]}


# (name, what it does, function)
STEPS: list[tuple[str, str, Callable[[Context], dict]]] = [
    ("synth", "synthetic dataset", _step_synth),
    ("calib", "calibration stores", _step_calib),
    ("export-sam", "tiny SAM to ONNX", _step_export_sam),
    ("masks-sam", "SAM masks", _step_masks_sam),
    ("masks-slic", "SLIC masks", _step_masks_slic),
    ("rays", "camera rays (--min-cover)", _step_rays),
    ("train-nerf", "training, mode nerf", _step_train_nerf),
    ("train-sup-only", "training, mode sup-only", _step_train_sup),
    ("eval-nerf", "evaluation of the nerf run", _step_eval_nerf),
    ("eval-sup-only", "evaluation of the sup-only run", _step_eval_sup),
    ("figures", "figures", _step_figures),
]


def _write_record(out: Path, record: dict) -> None:
    atomic_write(out / RECORD_NAME, (strict_json.dumps(record, indent=1) + "\n").encode())


def _read_record(out: Path) -> dict | None:
    path = out / RECORD_NAME
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        raise InputError(path, "is not a readable demo record (use --overwrite to start again)") from None
    if not isinstance(record, dict) or "settings" not in record or "steps" not in record:
        raise InputError(path, "is not a demo record (use --overwrite to start again)")
    return record


def _prepare(out: Path, settings: DemoSettings, overwrite: bool) -> tuple[dict, list[str]]:
    """The record to continue (or a new one), refusing what the module doc says; returns (record, steps done)."""
    import segprep

    wanted = dataclasses.asdict(settings)
    if out.exists() and not out.is_dir():
        raise InputError(out, "is not a directory")
    record = _read_record(out) if out.is_dir() and not overwrite else None
    if record is not None:
        if record.get("finished"):
            raise InputError(out, "already holds a finished demo (use --overwrite to run it again, or another --out)")
        if record["settings"] != wanted:
            diff = sorted(k for k in wanted if record["settings"].get(k) != wanted[k])
            raise InputError(out, f"holds an unfinished demo with other settings ({', '.join(diff)}); use "
                                  "--overwrite to start again")
        done = [name for name, _, _ in STEPS if name in record["steps"]]
        return record, done
    if out.is_dir() and any(out.iterdir()):
        if not (out / RECORD_NAME).is_file():  # its data/, runs/ ... are somebody else's, --overwrite or not
            raise InputError(out, f"is not empty and holds no demo ({RECORD_NAME}); not replacing anything in it "
                                  "(use an empty or new --out)")
        for name in OWNED:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(out, f"cannot create the demo directory ({e.strerror})") from None
    record = {"segprep_version": segprep.__version__, "settings": wanted, "steps": {}, "finished": False}
    _write_record(out, record)
    return record, []


def run_demo(
    out: str | Path,
    settings: DemoSettings | None = None,
    *,
    overwrite: bool = False,
    report: Callable[[str, dict], None] = lambda event, info: None,
    progress: Callable[[str, str], Callable[[Iterable], Iterable]] = lambda desc, unit: (lambda it: it),
) -> dict:
    """Run (or continue) the demo in `out`; returns the final record (also DIR/demo.json).

    `report(event, info)`: event "start" (info: index, total, name, what), "done" (also seconds,
    outputs, lines) or "skip" (a step finished by an earlier run; info as recorded)."""
    out = Path(out)
    settings = (settings or DemoSettings()).validate()
    if settings.sam_model:
        _check_given_model(settings.sam_model, out)  # before anything in `out` is replaced
    record, done = _prepare(out, settings, overwrite)
    c = Context(out=out, s=settings, progress=progress, record=record)
    total = len(STEPS)
    t_all = time.perf_counter()
    for k, (name, what, fn) in enumerate(STEPS, 1):
        base = {"index": k, "total": total, "name": name, "what": what}
        if name in done:
            report("skip", {**base, **record["steps"][name]})
            continue
        report("start", base)
        t0 = time.perf_counter()
        result = fn(c)
        result["seconds"] = time.perf_counter() - t0
        record["steps"][name] = result
        _write_record(out, record)
        report("done", {**base, **result})
    record["finished"] = True
    record["seconds_this_run"] = time.perf_counter() - t_all
    record["summary"] = demo_outputs(out, record)
    _write_record(out, record)
    return record


def demo_outputs(out: Path, record: dict) -> dict:
    """Where everything is: store, SAM store and model, runs with their eval tables and mIoU, figures."""
    steps = record["steps"]
    runs = {}
    for mode in ("nerf", "sup-only"):
        ev = steps.get(f"eval-{mode}", {})
        runs[mode] = {"run": str(out / "runs" / mode), "eval": ev.get("outputs", {}).get("eval table"),
                      "split": ev.get("split"), "miou": ev.get("miou")}
    return {
        "dataset": str(out / "data"), "store": str(out / "store.zarr"), "sam_store": str(out / "sam.zarr"),
        "sam_model": record["settings"].get("sam_model") or str(out / "sam-model"),
        "sam_model_given": bool(record["settings"].get("sam_model")), "runs": runs,
        "figures": steps.get("figures", {}).get("figures", []), "figures_dir": str(out / "figures"),
        "record": str(out / RECORD_NAME),
        "seconds": {name: round(steps[name]["seconds"], 2) for name, _, _ in STEPS if name in steps},
    }
