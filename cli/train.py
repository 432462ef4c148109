"""Commands `segprep train`, `segprep eval` and `segprep predict`."""

from __future__ import annotations

import signal
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from segprep.cli.app import Format, Split, app, progress


class Layout(str, Enum):  # segprep.train.predict.LAYOUTS
    dataset = "dataset"
    challenge = "challenge"


def _str(p):
    return None if p is None else str(p)


@app.command()
def train(
    dataset: Optional[Format] = typer.Option(None, "--dataset", help="Dataset format of --root (= the store's). "
                                                                        "Required, here or in --config."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root (scans and labels are read from it). "
                                                             "Required, here or in --config."),
    store: Optional[Path] = typer.Option(None, "--store", help="Store from `segprep calib` (+ masks, rays per mode). "
                                                               "Required, here or in --config."),
    out: Path = typer.Option(..., "--out", help="Run directory: config, metrics, checkpoint, model.pt."),
    mode: Optional[str] = typer.Option(None, "--mode", help="nerf (the paper; default) | sup-only | no-sam | "
                                                            "perspective."),
    version: Optional[str] = typer.Option(None, help="nuScenes version (default: the store's)."),
    labeled_fraction: Optional[float] = typer.Option(None, help="Labeled subset: floor(p * N) train scans "
                                                                "(default: the store's scans/labeled)."),
    labeled_list: Optional[Path] = typer.Option(None, help="Labeled subset from a LaserMix-style list file."),
    split_seed: Optional[int] = typer.Option(None, min=0, help="Seed of the --labeled-fraction draw (default 0)."),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON / YAML file of settings (TrainConfig fields); "
                                                                  "options given here override it."),
    epochs: Optional[int] = typer.Option(None, help="Epochs (default 40); gamma and the LR schedule follow them."),
    max_steps: Optional[int] = typer.Option(None, help="Stop after this many optimizer steps in total."),
    width: Optional[int] = typer.Option(None, help="Cylinder3D width (default 32)."),
    batch_labeled: Optional[int] = typer.Option(None, help="Labeled scans per batch and process (default 1)."),
    batch_unlabeled: Optional[int] = typer.Option(None, help="Unlabeled scans per batch and process (default 1)."),
    workers: Optional[int] = typer.Option(None, help="DataLoader worker processes (default 0); the validation "
                                                     "reads its scans in as many threads."),
    seed: Optional[int] = typer.Option(None, min=0, help="Seed of initialisation, sampling and augmentation "
                                                         "(default 0)."),
    device: Optional[str] = typer.Option(None, help="auto | cpu | cuda (default auto)."),
    lr: Optional[float] = typer.Option(None, help="Peak learning rate of the one-cycle schedule (default 1e-3)."),
    amp: Optional[str] = typer.Option(None, help="auto | bf16 | fp16 | off (CUDA only; default auto)."),
    grad_clip: Optional[float] = typer.Option(None, help="Clip the gradient norm to this value."),
    max_points: Optional[int] = typer.Option(None, help="Random subset of at most this many points per scan "
                                                        "(smoke runs)."),
    rays_per_view: Optional[int] = typer.Option(None, help="Random subset of at most this many stored rays per view."),
    entropy_threshold: Optional[float] = typer.Option(None, help="H_th (default 1.6 nuScenes, 1.8 KITTI)."),
    threads: Optional[int] = typer.Option(None, help="torch threads of the main process."),
    deterministic: Optional[bool] = typer.Option(None, "--deterministic/--no-deterministic",
                                                 help="torch.use_deterministic_algorithms (for exact resume on CUDA)."),
    augment: Optional[bool] = typer.Option(None, "--augment/--no-augment", help="Cylinder3D augmentation (on)."),
    val_every: Optional[int] = typer.Option(None, help="Validate every E epochs and after the last step: mIoU on "
                                                      "--val-split into val.jsonl, the best model as model_best.pt "
                                                      "(default 0: never)."),
    val_split: Optional[Split] = typer.Option(None, help="Split of the validations (default val)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
) -> None:
    """Train Cylinder3D with NeRF self-supervision (or an ablation) on a store's labeled + unlabeled scans."""
    from segprep.train.config import run_config
    from segprep.train.distributed import DistInfo
    from segprep.train.engine import train as run_train
    from segprep.train.run_dir import BEST_MODEL_NAME

    overrides = {
        "dataset": None if dataset is None else dataset.value, "root": _str(root), "store": _str(store),
        "mode": mode, "version": version, "labeled_fraction": labeled_fraction, "labeled_list": _str(labeled_list),
        "split_seed": split_seed, "epochs": epochs, "max_steps": max_steps, "width": width,
        "batch_labeled": batch_labeled, "batch_unlabeled": batch_unlabeled, "workers": workers, "seed": seed,
        "device": device, "lr": lr, "amp": amp, "grad_clip": grad_clip, "max_points": max_points,
        "rays_per_view": rays_per_view, "entropy_threshold": entropy_threshold, "threads": threads,
        "deterministic": deterministic, "augment": augment, "val_every": val_every,
        "val_split": None if val_split is None else val_split.value,
    }
    from segprep.errors import InputError

    here = DistInfo.from_env()
    rank0 = here.main  # torchrun's process 0 shows progress and the summary
    try:
        cfg = run_config(out, overrides, config, resume)
        if cfg.mode == "sup-only" and batch_unlabeled is not None and rank0:  # not silently either
            import warnings

            from segprep.errors import SegprepWarning

            warnings.warn(SegprepWarning("--batch-unlabeled is ignored by mode sup-only (it trains on the labeled "
                                         "scans only)"), stacklevel=1)
    except InputError:
        # the processes of one node have the same options and files: its first says it, once (a file another
        # node lacks is told on that node)
        if rank0 or here.local_rank == 0:
            raise
        import time

        from segprep.cli.main import PEER_EXIT_DELAY_S

        time.sleep(PEER_EXIT_DELAY_S)  # torchrun ends the job at the first exit: the line's printer prints first
        raise SystemExit(2) from None
    bar = None
    if rank0:
        from tqdm import tqdm

        bar = tqdm(desc=f"train {cfg.mode}", unit="step", leave=False, disable=None, file=sys.stderr)

    def on_step(m):
        if bar is None:
            return
        if bar.total is None:
            bar.total = m["steps_total"]
            bar.n = m["step"] - 1
        bar.update(1)
        post = {k: f"{m[k]:.3f}" for k in ("loss", "vox3d", "nerf3d", "nerf2d", "persp3d") if k in m}
        post["lr"] = f"{m['lr']:.1e}"
        bar.set_postfix(post, refresh=False)

    def on_validation(v):  # rank 0 only, as on_step
        miou = "n/a" if v["miou"] is None else f"{v['miou']:.2f}"
        best = f" (best: {out / BEST_MODEL_NAME})" if v["best"] else ""
        bar.write(f"{_when(v)}: {v['split']} mIoU {miou} over {v['scans']} scans{best}")

    try:
        s = run_train(cfg, out, resume=resume, progress=on_step, stop_on_signals=True, on_validation=on_validation)
    finally:
        if bar is not None:
            bar.close()
    if rank0:
        typer.echo(f"trained {cfg.mode} on {cfg.dataset}: step {s['steps']} ({s['steps_this_run']} this run, "
                   f"{s['steps_per_epoch']} per epoch, {s['epoch']} of {s['epochs']} epochs done), "
                   f"{s['labeled']} labeled + {s['unlabeled']} unlabeled scans, {s['world_size']} process(es) on "
                   f"{s['device']} ({s['backend']} backend), {s['seconds']:.1f} s, data wait "
                   f"{100 * s['data_wait_fraction']:.1f} %")
        typer.echo(f"  run {out}: config.json, metrics.jsonl, checkpoint.pt, model.pt (inference: backbone + vox head)"
                   + (", val.jsonl, model_best.pt" if s["best_val"] is not None else ""))
        if s["best_val"] is not None:
            b = s["best_val"]
            typer.echo(f"  best {b['split']} mIoU {b['miou']:.2f} at {_when(b)}: "
                       f"{out / BEST_MODEL_NAME}")
    if s["stopped"]:  # SIGTERM / SIGUSR1: the step finished, the checkpoint is written; 128 + signal, as a kill
        if rank0:
            typer.echo(f"error: stopped by {s['stopped']} after step {s['steps']}; the checkpoint is saved: rerun "
                       "with --resume to continue", err=True)
        raise typer.Exit(128 + (s["stop_signal"] or signal.SIGTERM))


def _when(line: dict) -> str:
    """`epoch 2 (step 4)` for a val.jsonl line of an epoch's end, `step 5 (1 step into epoch 3)` mid-epoch."""
    if line.get("step_in_epoch", 0) == 0:
        return f"epoch {line['epoch']} (step {line['step']})"
    n = line["step_in_epoch"]
    return f"step {line['step']} ({n} step{'s' * (n != 1)} into epoch {line['epoch'] + 1})"


@app.command("eval")
def eval_(
    run: Path = typer.Option(..., "--run", help="Run directory (its model.pt) or a model.pt file."),
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root."),
    root: Path = typer.Option(..., "--root", help="Dataset root."),
    version: Optional[str] = typer.Option(None, help="nuScenes version (default: the one present)."),
    split: Split = typer.Option(Split.val, help="Split to evaluate on."),
    device: str = typer.Option("auto", help="auto | cpu | cuda."),
    workers: int = typer.Option(0, min=0, help="Threads reading scans ahead (0: none)."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """LiDAR-only inference of a run's model on a split: per-class IoU, mIoU, confusion matrix."""
    from segprep import strict_json
    from segprep.train.evaluate import evaluate, format_table

    r = evaluate(run, dataset.value, root, version=version, split=split.value, device=device, workers=workers,
                 progress=progress(f"eval {split.value}", "scan"),
                 report=lambda r: typer.echo(strict_json.dumps(r, indent=1) if json_out else format_table(r)))
    if not json_out:
        typer.echo(f"wrote {', '.join(r['files'])}")


@app.command()
def predict(
    run: Path = typer.Option(..., "--run", help="Run directory (its model.pt) or a model.pt file."),
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root."),
    root: Path = typer.Option(..., "--root", help="Dataset root."),
    out: Path = typer.Option(..., "--out", help="Output directory for the prediction files."),
    version: Optional[str] = typer.Option(None, help="nuScenes version (default: the one present)."),
    split: Split = typer.Option(Split.val, help="Split to predict."),
    device: str = typer.Option("auto", help="auto | cpu | cuda."),
    workers: int = typer.Option(0, min=0, help="Threads reading scans ahead (0: none)."),
    layout: Layout = typer.Option(Layout.dataset, "--format",
                                  help="dataset: the dataset's own label format; challenge: the layout the "
                                       "benchmark's evaluation reads (nuScenes lidarseg: class indices 1-16 "
                                       "under lidarseg/<split>/, <split>/submission.json; KITTI: as dataset)."),
) -> None:
    """Per-point predictions in the dataset's own label format, or in the benchmark's layout.

    The dataset's own format: nuScenes lidarseg .bin, KITTI .label; the benchmark's: --format challenge."""
    from segprep.train.predict import prediction_files, predict_run

    s = predict_run(run, dataset.value, root, out, version=version, split=split.value, device=device, workers=workers,
                    progress=progress(f"predict {split.value}", "scan"), layout=layout.value)
    typer.echo(f"predicted {s['scans']} scans ({s['points']} points) of {dataset.value} {split.value} into {out}: "
               f"{prediction_files(dataset.value, layout.value, split.value)}, {s['seconds']:.1f} s")
