"""The Typer application object and what every command module shares."""

from __future__ import annotations

import sys
from pathlib import Path
from enum import Enum

import typer
from tqdm import tqdm

import segprep

# No tqdm monitor thread: it refreshes bars from a thread of its own, and a fork (DataLoader workers) while it
# holds stderr's lock leaves the child blocked on its first write to stderr (CPython gh-84579).
tqdm.monitor_interval = 0

app = typer.Typer(
    help="segprep: driving datasets -> Zarr store -> NeRF self-supervised LiDAR segmentation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class Format(str, Enum):
    nuscenes = "nuscenes"
    semantickitti = "semantickitti"
    scribblekitti = "scribblekitti"


class Split(str, Enum):
    all = "all"
    train = "train"
    val = "val"
    test = "test"
    mini_train = "mini_train"
    mini_val = "mini_val"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"segprep {segprep.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
) -> None:
    """segprep: driving datasets -> Zarr store -> NeRF self-supervised LiDAR segmentation."""


def progress(desc: str, unit: str):
    """A tqdm wrapper for library calls that take `progress=`: on stderr, hidden when not a terminal."""
    return lambda it: tqdm(it, desc=desc, unit=unit, leave=False, disable=None, file=sys.stderr)


def shard_option(value: str) -> tuple[int, int]:
    """Typer parser of `--shard K/N`."""
    from segprep.store.sharded import parse_shard

    try:
        return parse_shard(value)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None


def left_to_others_note(summary: dict) -> str:
    """The masks / rays summary's note of shards another process was writing (and this one left to it)."""
    n = summary.get("shards_left_to_others", 0)
    return f" ({n} left to another process writing them)" if n else ""


def png_path(value: Path | None) -> Path | None:
    """Typer callback of a figure's path: the figures are PNG files, so the name must say so."""
    if value is not None and value.suffix.lower() != ".png":
        raise typer.BadParameter(f"{value}: figures are PNG files; give a name ending in .png")
    return value
