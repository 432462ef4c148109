"""Commands `segprep viz masks|rays|render|bev|parallax|all`: PNG figures (library: segprep.viz)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from segprep.cli.app import Format, app, png_path, progress
from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR

viz = typer.Typer(help="PNG figures: masks, rays, rendered semantics, BEV error maps, parallax.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
app.add_typer(viz, name="viz")

_DATASET = typer.Option(..., "--dataset", help="Dataset format of --root (must match the store).")
_ROOT = typer.Option(..., "--root", help="Dataset root (images and scans are read from it).")
_STORE = typer.Option(..., "--store", help="Store written by `segprep calib` (+ masks, rays).")
_OUT = typer.Option(..., "--out", help="PNG file to write.", callback=png_path)
_VIEW = typer.Option(None, "--view", help="Views row of the store (see `segprep inspect`).")
_CAMERA = typer.Option(None, "--camera", help="Instead of --view: camera name, with --scan.")
_SCAN = typer.Option(None, "--scan", help="Scan: store scan row or scan id (with --camera: the view's scan).")
_VERSION = typer.Option(None, "--version", help="nuScenes version (default: the store's).")
_DEVICE = typer.Option("auto", "--device", help="auto | cpu | cuda.")


def _done(path: Path) -> None:
    typer.echo(f"wrote {path}")


@viz.command("masks")
def masks_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE, out: Path = _OUT,
              view: Optional[int] = _VIEW, camera: Optional[str] = _CAMERA, scan: Optional[str] = _SCAN,
              alpha: float = typer.Option(0.5, min=0.0, max=1.0, help="Opacity of the segment colours.")) -> None:
    """Masks over the camera image: one colour per segment, boundaries in white (group masks)."""
    from segprep.viz.masks import masks_figure

    _done(masks_figure(out, store=store, root=root, dataset=dataset.value, view=view, camera=camera, scan=scan,
                       alpha=alpha))


@viz.command("rays")
def rays_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE, out: Path = _OUT,
             view: Optional[int] = _VIEW, camera: Optional[str] = _CAMERA, scan: Optional[str] = _SCAN) -> None:
    """The view's stored ray pixels over its image, with the share of visible voxels covered (group rays)."""
    from segprep.viz.rays import rays_figure

    _done(rays_figure(out, store=store, root=root, dataset=dataset.value, view=view, camera=camera, scan=scan))


@viz.command("render")
def render_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE, out: Path = _OUT,
               run: Path = typer.Option(..., "--run", help="Run directory of `segprep train` (mode nerf or no-sam)."),
               view: Optional[int] = _VIEW, camera: Optional[str] = _CAMERA, scan: Optional[str] = _SCAN,
               stride: int = typer.Option(4, "--stride", min=1, help="Render every N-th pixel in both directions."),
               version: Optional[str] = _VERSION, device: str = _DEVICE) -> None:
    """Rendered pixel semantics of a view, their entropy and the refined pseudo-labels (run's NeRF head)."""
    from segprep.viz.render import render_figure

    _done(render_figure(out, run, store=store, root=root, dataset=dataset.value, version=version, view=view,
                        camera=camera, scan=scan, stride=stride, device=device))


@viz.command("bev")
def bev_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE, out: Path = _OUT,
            run: Optional[Path] = typer.Option(None, "--run", help="Run directory whose model is shown."),
            run2: Optional[Path] = typer.Option(None, "--run2", help="A second run, side by side."),
            scan: Optional[str] = typer.Option(None, "--scan", help="Scan: store scan row or scan id."),
            view: Optional[int] = typer.Option(None, "--view", help="Instead of --scan: "
                                                                             "the scan of this views row."),
            extent: float = typer.Option(50.0, "--extent", min=1.0, help="Half-width of the map (m)."),
            size: int = typer.Option(600, "--size", min=64, max=8192, help="Pixels per panel side."),
            version: Optional[str] = _VERSION, device: str = _DEVICE) -> None:
    """Bird's-eye-view error map of a scan: ground truth, then correct / incorrect points per run."""
    from segprep.viz.bev import bev_figure

    if run2 is not None and run is None:
        raise typer.BadParameter("--run2 needs --run")
    runs = [r for r in (run, run2) if r is not None]
    _done(bev_figure(out, runs, store=store, root=root, dataset=dataset.value, version=version, scan=scan,
                     view=view, extent=extent, size=size, device=device))


@viz.command("parallax")
def parallax_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE, out: Path = _OUT,
                 near: float = typer.Option(DEFAULT_NEAR, help="Points nearer to the camera than this (m) are left "
                                                                  "out."),
                 far: float = typer.Option(DEFAULT_FAR, help="Points farther than this (m) are left out.")) -> None:
    """The parallax report as a plot: median pixel shift of plain projection per camera."""
    from segprep.viz.parallax import parallax_figure

    _done(parallax_figure(out, store=store, root=root, dataset=dataset.value, near=near, far=far,
                          progress=progress("parallax", "view")))


@viz.command("all")
def all_cmd(dataset: Format = _DATASET, root: Path = _ROOT, store: Path = _STORE,
            out_dir: Path = typer.Option(..., "--out-dir", help="Directory for the PNG files."),
            run: Optional[list[Path]] = typer.Option(None, "--run", help="Run directories (repeat; the first "
                                                                         "with a NeRF head is rendered, the first two "
                                                                         "are in the BEV)."),
            view: Optional[int] = _VIEW, scan: Optional[int] = typer.Option(None, "--scan", help="Store scan row of "
                                                                                                 "the BEV figure."),
            version: Optional[str] = _VERSION) -> None:
    """Every figure the inputs allow (segprep.viz.write_figures)."""
    from segprep.viz import write_figures

    write_figures(out_dir, dataset=dataset.value, root=root, store=store, runs=list(run or []), version=version,
                  view=view, scan=scan, report=_done)
