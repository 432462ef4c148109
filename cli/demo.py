"""Command `segprep demo`: the whole chain on built-in synthetic data (segprep.demo), step by step."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer
from segprep.cli.app import app, progress


class DemoFormat(str, Enum):
    nuscenes = "nuscenes"
    semantickitti = "semantickitti"


def _parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"--set takes KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _echo_step(event: str, info: dict) -> None:
    head = f"[{info['index']:>2}/{info['total']}] {info['name']:<15}"
    if event == "start":
        typer.echo(f"{head} {info['what']} ...")
        return
    if event == "skip":
        typer.echo(f"{head} done before ({info['seconds']:.1f} s then), skipped")
    else:
        typer.echo(f"{head} done in {info['seconds']:.1f} s")
    for line in info.get("lines", []):
        typer.echo(f"      {line}")
    for label, path in info.get("outputs", {}).items():
        typer.echo(f"      {label}: {path}")


@app.command()
def demo(
    out: Path = typer.Option(Path("segprep-demo"), "--out", help="Demo directory (created; an unfinished demo in it "
                                                                 "is continued)."),
    format: DemoFormat = typer.Option(DemoFormat.nuscenes, "--format", help="Synthetic dataset format."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the demo's outputs in --out (a finished demo "
                                                              "is refused without it)."),
    sam_model: Optional[Path] = typer.Option(None, "--sam-model", help="An exported model directory (segprep "
                                             "export-sam, e.g. HQ-SAM ViT-B) for the SAM store, instead of a tiny "
                                             "random HQ-SAM."),
    set_: Optional[List[str]] = typer.Option(None, "--set", hidden=True, help="KEY=VALUE: override a demo setting "
                                                                              "(segprep.demo.DemoSettings; tests)."),
) -> None:
    """The main job on built-in synthetic data, nothing to download.

    synth -> calib -> tiny SAM export -> SAM and SLIC masks -> rays -> short nerf and sup-only trainings -> eval ->
    figures. Prints each step, its time and its outputs, then a summary. Rerun on an interrupted demo to continue it."""
    from segprep.demo import DemoSettings, run_demo

    given = {"format": format.value, **({"sam_model": str(sam_model)} if sam_model else {})}
    settings = DemoSettings.from_overrides({**given, **_parse_sets(set_ or [])})
    typer.echo(f"segprep demo: {settings.format}, {settings.sequences} sequence(s) x {settings.scans} scans at image "
               f"scale {settings.image_scale}, into {out}")
    record = run_demo(out, settings, overwrite=overwrite, report=_echo_step,
                      progress=lambda desc, unit: progress(desc, unit))
    s = record["summary"]
    total = sum(s["seconds"].values())
    typer.echo(f"summary ({total:.1f} s over all steps, {record['seconds_this_run']:.1f} s this run):")
    typer.echo(f"  dataset         {s['dataset']}")
    typer.echo(f"  store           {s['store']}  (SLIC masks + rays: the training store)")
    kind = "SAM masks" if s.get("sam_model_given") else "tiny random SAM masks"
    typer.echo(f"  SAM store       {s['sam_store']}  ({kind}; model {s['sam_model']})")
    for mode, r in s["runs"].items():
        miou = "n/a" if r["miou"] is None else f"{r['miou']:.2f} %"
        typer.echo(f"  run {mode:<11} {r['run']}  mIoU ({r['split']}) {miou}; table {r['eval']}")
    if s["figures"]:
        typer.echo(f"  figures         {s['figures_dir']} ({len(s['figures'])} files)")
    else:
        typer.echo("  figures         none (segprep.viz not available)")
    typer.echo(f"  record          {s['record']}")
    typer.echo("  (random weights and a few tens of steps: the mIoU shows that the chain runs, not what it learns)")
