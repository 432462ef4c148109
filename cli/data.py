"""Commands that make and describe datasets and stores: synth, calib, inspect."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from segprep.cli.app import Format, Split, progress, app


@app.command()
def synth(
    format: Format = typer.Option(..., "--format", help="On-disk format to write."),
    out: Path = typer.Option(..., "--out", help="Output dataset root (created; must be new or an empty folder "
                                                "unless --overwrite)."),
    scans: int = typer.Option(2, min=1, help="Scans (keyframes) per sequence."),
    sequences: int = typer.Option(1, min=1, help="Sequences (nuScenes scenes / KITTI sequences)."),
    seed: int = typer.Option(0, min=0, help="Seed of the procedural scenes."),
    image_scale: float = typer.Option(1.0, min=0.05, max=1.0, help="Shrink images and intrinsics together."),
    overwrite: bool = typer.Option(False, help="Replace an existing synthetic dataset (one segprep synth wrote)."),
) -> None:
    """Write a synthetic dataset in the real nuScenes / SemanticKITTI / ScribbleKITTI layout."""
    from segprep.errors import write_error
    from segprep.synth import GT_DIR, synthesize

    t0 = time.perf_counter()
    try:
        synthesize(format.value, out, scans=scans, sequences=sequences, seed=seed, image_scale=image_scale,
                   overwrite=overwrite)
    except OSError as e:  # synthesize leaves nothing behind; say which dataset could not be written
        raise write_error(out, e, "cannot write the synthetic dataset") from None
    typer.echo(f"wrote synthetic {format.value} ({sequences} sequence(s) x {scans} scans) to {out} "
               f"in {time.perf_counter() - t0:.1f} s; ground truth in {out / GT_DIR}")


@app.command()
def calib(
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root."),
    root: Path = typer.Option(..., "--root", help="Dataset root directory."),
    store: Path = typer.Option(..., "--store", help="Store to create (a .zarr directory)."),
    version: Optional[str] = typer.Option(None, help="nuScenes version (v1.0-mini, v1.0-trainval, v1.0-test); default: the one present."),
    split: Split = typer.Option(Split.all, help="Official split to include."),
    labeled_fraction: Optional[float] = typer.Option(None, help="Labeled subset: floor(p * N) train scans drawn uniformly."),
    split_seed: Optional[int] = typer.Option(None, min=0, help="Seed of the --labeled-fraction draw (default 0)."),
    labeled_list: Optional[Path] = typer.Option(None, help="Labeled subset from a LaserMix-style list file."),
    check_points: bool = typer.Option(True, help="Read every scan to refuse corrupt or non-finite points (else check file sizes only)."),
    overwrite: bool = typer.Option(False, help="Replace an existing store."),
) -> None:
    """Write the calibration of every (scan, camera) view into a new store."""
    from segprep.store.calib import calibrate

    summary = calibrate(dataset.value, root, store, version=version, split=split.value,
                        labeled_fraction=labeled_fraction, split_seed=split_seed, labeled_list=labeled_list,
                        overwrite=overwrite, check_points=check_points, progress=progress("scans", "scan"))
    state = "unchanged" if summary["unchanged"] else "wrote"
    typer.echo(f"{state} {store}: {summary['scans']} scans, {summary['views']} views, "
               f"{summary['labeled']} in the labeled subset")


@app.command()
def inspect(
    store: Path = typer.Argument(..., help="A segprep store."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    verify: bool = typer.Option(False, "--verify", help="Also read every data file: the first corrupt one (checksum "
                                                        "or codec) is named, exit code 2."),
) -> None:
    """Print what a store holds: groups, counts, completeness, parameters."""
    from segprep import strict_json
    from segprep.store import open_store
    from segprep.store.store import group_problems
    from segprep.store.summary import format_summary, store_summary, verify_store

    root = open_store(store, reads=())  # a group that cannot be used is shown as such, beside the others
    problems = group_problems(store, root)
    arrays = verify_store(store, root) if verify and not problems else None
    summary = store_summary(root, problems)
    typer.echo(strict_json.dumps(summary, indent=1, default=str) if json_out else format_summary(str(store), summary))
    if problems:  # exit 2 with the first one's line, as every command reading the group says it
        raise next(iter(problems.values()))
    if arrays is not None and not json_out:
        typer.echo(f"verified  every data file of {arrays} arrays decodes")
