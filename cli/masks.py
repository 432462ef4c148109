"""Command `segprep masks`: SAM (or SLIC) segment maps of every camera image into the store."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from segprep.cli.app import Format, app, left_to_others_note, progress, shard_option


class Generator(str, Enum):
    sam = "sam"
    slic = "slic"


class Provider(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"
    tensorrt = "tensorrt"


SAM_ONLY = ("points_per_side", "points_per_batch", "pred_iou_thresh", "stability_score_thresh", "stability_score_offset",
            "box_nms_thresh", "crop_n_layers", "crop_nms_thresh", "crop_overlap_ratio", "crop_n_points_downscale_factor",
            "min_mask_region_area")


@app.command()
def masks(
    ctx: typer.Context,
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root (must match the store)."),
    root: Path = typer.Option(..., "--root", help="Dataset root; the views' image paths are relative to it."),
    store: Path = typer.Option(..., "--store", help="Store written by `segprep calib`."),
    model: Optional[Path] = typer.Option(None, "--model", help="Exported SAM / HQ-SAM model directory (sam only)."),
    generator: Generator = typer.Option(Generator.sam, "--generator", help="sam (SAM masks) or slic (superpixels)."),
    points_per_side: int = typer.Option(32, min=1, help="SAM: prompt grid points per image side."),
    points_per_batch: int = typer.Option(64, min=1, help="SAM: prompts decoded per batch."),
    pred_iou_thresh: float = typer.Option(0.88, help="SAM: keep masks with predicted IoU above this."),
    stability_score_thresh: float = typer.Option(0.95, help="SAM: keep masks with stability at least this."),
    stability_score_offset: float = typer.Option(1.0, help="SAM: logit offset of the stability score."),
    box_nms_thresh: float = typer.Option(0.7, help="SAM: box NMS IoU threshold within a crop."),
    crop_n_layers: int = typer.Option(0, min=0, help="SAM: crop layers (0 = the full image only)."),
    crop_nms_thresh: float = typer.Option(0.7, help="SAM: box NMS IoU threshold across crops."),
    crop_overlap_ratio: float = typer.Option(512 / 1500, show_default="512/1500 as SAM",
                                             help="SAM: overlap of neighbouring crops."),
    crop_n_points_downscale_factor: int = typer.Option(1, min=1, help="SAM: grid downscale per crop layer."),
    min_mask_region_area: int = typer.Option(0, min=0, help="SAM: remove holes / islands smaller than this (px)."),
    slic_n_segments: int = typer.Option(150, min=1, help="SLIC: approximate number of superpixels."),
    slic_compactness: float = typer.Option(6.0, help="SLIC: compactness."),
    slic_sigma: float = typer.Option(3.0, help="SLIC: Gaussian smoothing sigma."),
    provider: Provider = typer.Option(Provider.auto, help="SAM: ONNX Runtime execution provider."),
    shard: str = typer.Option("0/1", "--shard", help="K/N: this process computes the Zarr shards j with "
                                                    "j % N == K, so N processes can fill one store at once."),
    resume: bool = typer.Option(False, "--resume", help="Continue an existing masks group, skipping finished views "
                                                        "(and recomputing finished shards that lost a file)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute: replace the masks group (with --shard "
                                                              "K/N, N > 1: this process's views if the group has "
                                                              "these parameters, else the whole group)."),
    views_per_shard: Optional[int] = typer.Option(None, min=1,
                                                  help="Views per Zarr shard file of a new group (default: 16, or "
                                                       "96 above 65,536 views); an existing group keeps its "
                                                       "own (another value is refused)."),
    prefetch: int = typer.Option(4, min=1, hidden=True, help="Images read ahead in background threads."),
) -> None:
    """Precompute segment maps of every camera image into group `masks` of the store (restartable, shardable)."""
    from segprep.masks.run import run_masks

    k_n = shard_option(shard)
    if resume and overwrite:
        raise typer.BadParameter("use either --resume or --overwrite, not both")
    # an option of the other generator would be ignored: refused instead
    given = [name for name in ctx.params if ctx.get_parameter_source(name).name == "COMMANDLINE"]
    foreign = [n for n in given if n.startswith("slic_")] if generator is Generator.sam else \
        [n for n in given if n in SAM_ONLY]
    if foreign:
        raise typer.BadParameter(f"--{foreign[0].replace('_', '-')} is for --generator "
                                 f"{'slic' if generator is Generator.sam else 'sam'}")
    if generator is Generator.slic:
        if model is not None:
            raise typer.BadParameter("--model is for --generator sam; slic needs no model")
        if provider is not Provider.auto:
            raise typer.BadParameter(f"--provider {provider.value} is for --generator sam; slic runs on the CPU")
        from segprep.masks.slic_generator import SlicMaskGenerator

        gen = SlicMaskGenerator(n_segments=slic_n_segments, compactness=slic_compactness, sigma=slic_sigma)
    else:
        if model is None:
            raise typer.BadParameter("--generator sam needs --model DIR (an exported model directory)")
        from segprep.masks.sam_generator import SamMaskGenerator

        gen = SamMaskGenerator(
            model, provider=provider.value, points_per_side=points_per_side, points_per_batch=points_per_batch,
            pred_iou_thresh=pred_iou_thresh, stability_score_thresh=stability_score_thresh,
            stability_score_offset=stability_score_offset, box_nms_thresh=box_nms_thresh,
            crop_n_layers=crop_n_layers, crop_nms_thresh=crop_nms_thresh, crop_overlap_ratio=crop_overlap_ratio,
            crop_n_points_downscale_factor=crop_n_points_downscale_factor,
            min_mask_region_area=min_mask_region_area)
    mode = "resume" if resume else "overwrite" if overwrite else "create"
    s = run_masks(store, root, gen, dataset=dataset.value, mode=mode, shard=k_n, views_per_shard=views_per_shard,
                  prefetch=prefetch, progress=progress(f"masks {shard}", "image"))
    typer.echo(format_masks_summary(str(store), s))


def format_masks_summary(store: str, s: dict) -> str:
    t = s["timings"]
    busy = sum(t.values())
    rate = s["processed"] / s["wall"] if s["wall"] > 0 else 0.0
    lines = [
        (f"masks {s['shard']} of {store}: {s['processed']} images processed, {s['skipped']} skipped (done before), "
         f"{s['shards_written']} shards written{left_to_others_note(s)}; store {s['done_in_store']}/{s['views']} views "
         "done"),
        f"  masks per image: mean {s['masks_mean']:.1f}, median {s['masks_median']:.0f}",
        (f"  time: encoder {t['encoder']:.1f} s, decoder {t['decoder']:.1f} s, post {t['post']:.1f} s "
         f"(generator {busy:.1f} s), waiting for images {s['read_wait']:.1f} s, wall {s['wall']:.1f} s "
         f"({rate:.2f} images/s)"),
    ]
    return "\n".join(lines)

