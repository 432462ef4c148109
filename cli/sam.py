"""Command `segprep export-sam`: SAM / HQ-SAM (official packages) -> an ONNX model directory."""

from __future__ import annotations

import time
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from segprep.cli.app import app


class Variant(str, Enum):
    sam = "sam"
    hq = "hq"


class ModelType(str, Enum):
    vit_b = "vit_b"
    vit_l = "vit_l"
    vit_h = "vit_h"


@app.command("export-sam")
def export_sam(
    variant: Variant = typer.Option(..., "--variant", help="sam (segment_anything) or hq (segment_anything_hq)."),
    out: Path = typer.Option(..., "--out", help="Model directory to write (created; must be empty unless --overwrite)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Official .pth checkpoint of --model-type."),
    model_type: Optional[ModelType] = typer.Option(None, "--model-type", help="Encoder of --checkpoint."),
    tiny: bool = typer.Option(False, "--tiny", help="Instead of a checkpoint: a tiny random model (tests, benchmarks)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**64 - 1,  # what numpy and torch.manual_seed both take
                             help="Seed of the --tiny model's weights."),
    opset: int = typer.Option(17, "--opset", min=13, help="ONNX opset."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing model directory."),
) -> None:
    """Export the image encoder and a batched prompt decoder to ONNX, checked against PyTorch."""
    if tiny == (checkpoint is not None):
        raise typer.BadParameter("give exactly one of --checkpoint FILE and --tiny")
    if checkpoint is not None and model_type is None:
        raise typer.BadParameter("--checkpoint needs --model-type vit_b|vit_l|vit_h")
    if tiny and model_type is not None:  # it would be ignored
        raise typer.BadParameter("--model-type names the encoder of --checkpoint; --tiny builds its own")
    from segprep.sam.export import export_sam as run_export

    t0 = time.perf_counter()
    meta = run_export(out, variant.value, model_type=None if tiny else model_type.value, checkpoint=checkpoint,
                      tiny=tiny, seed=seed, opset=opset, overwrite=overwrite)
    check = meta["export_check"]
    typer.echo(f"wrote {meta['variant']} {meta['model_type']} to {out} in {time.perf_counter() - t0:.1f} s; "
               f"max |onnx - torch| = {check['max_abs_error']:.2g} ({check['tolerance']})")
