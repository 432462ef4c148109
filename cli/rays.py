"""Commands `segprep rays` (camera ray bundles into the store) and `segprep parallax` (the report)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Optional

import typer
from segprep.cli.app import Format, app, left_to_others_note, png_path, progress, shard_option
from segprep.rays.bundle import DEFAULT_FAR, DEFAULT_NEAR, DEFAULT_SAMPLES


@app.command()
def rays(
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root (must match the store)."),
    root: Optional[Path] = typer.Option(None, "--root", help="Dataset root (the scans' points are read from it)."),
    store: Path = typer.Option(..., "--store", help="Store written by `segprep calib`."),
    min_cover: bool = typer.Option(False, "--min-cover", help="Fewest rays such that every visible voxel a ray "
                                                             "through the image can reach is traversed (the default)."),
    stride: Optional[int] = typer.Option(None, "--stride", min=1, help="Instead: rays through the centres of every "
                                                                      "N-th pixel in both directions."),
    near: Optional[float] = typer.Option(None, help=f"Nearest sample distance from the camera centre (m; "
                                                    f"default {DEFAULT_NEAR:g})."),
    far: Optional[float] = typer.Option(None, help=f"Farthest sample distance (m; default {DEFAULT_FAR:g})."),
    samples: Optional[int] = typer.Option(None, help="Samples per ray, uniform from near to far (both included; "
                                                     f"2 to 10000, default {DEFAULT_SAMPLES})."),
    grid: Optional[str] = typer.Option(None, "--grid", help="Cylindrical grid bins n_rho,n_phi,n_z "
                                                           "(default 240,180,20, the dataset's preset)."),
    range_: Optional[str] = typer.Option(None, "--range", help="Grid range rho0,phi0,z0,rho1,phi1,z1 "
                                                              "(default 0,-pi,-4,50,pi,2)."),
    shard: str = typer.Option("0/1", "--shard", help="K/N: this process computes the Zarr shards j with j % N == K, "
                                                    "so N processes can fill one store at once."),
    resume: bool = typer.Option(False, "--resume", help="Continue an existing rays group, skipping finished views "
                                                        "(and recomputing finished shards that lost a file)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute: replace the rays group (with --shard "
                                                              "K/N, N > 1: this process's views if the group has "
                                                              "these parameters, else the whole group)."),
    segments_only: bool = typer.Option(False, "--segments-only", help="Only (re)fill the mask segment ids of "
                                                                      "finished rays from group masks."),
    views_per_shard: Optional[int] = typer.Option(None, min=1,
                                                  help="Views per Zarr shard file of a new group (default: 16, or "
                                                       "96 above 65,536 views); an existing group keeps its "
                                                       "own (another value is refused)."),
) -> None:
    """Precompute the camera ray bundle of every image into group `rays` (restartable, shardable)."""
    k_n = shard_option(shard)
    if resume and overwrite:
        raise typer.BadParameter("use either --resume or --overwrite, not both")
    if min_cover and stride is not None:
        raise typer.BadParameter("use either --min-cover or --stride N, not both")
    if segments_only:
        given = (stride, near, far, samples, grid, range_, root)
        if min_cover or overwrite or any(v is not None for v in given):
            raise typer.BadParameter("--segments-only keeps the rays as they are: it takes no --min-cover, "
                                     "--stride, --near, --far, --samples, --grid, --range, --root or --overwrite")
        from segprep.rays.run import run_segments_only

        s = run_segments_only(store, dataset=dataset.value, shard=k_n, progress=progress(f"segments {shard}", "shard"))
        typer.echo(format_segments_summary(s))
        return
    if root is None:
        raise typer.BadParameter("--root is required (the scans' points are read from the dataset)")
    from segprep.rays.run import run_rays

    voxel_grid = grid_option(dataset.value, grid, range_)
    mode = "resume" if resume else "overwrite" if overwrite else "create"
    s = run_rays(store, root, dataset=dataset.value, method="stride" if stride is not None else "min-cover",
                 stride=stride, near=DEFAULT_NEAR if near is None else near, far=DEFAULT_FAR if far is None else far,
                 samples=DEFAULT_SAMPLES if samples is None else samples, grid=voxel_grid, mode=mode, shard=k_n,
                 views_per_shard=views_per_shard, progress=progress(f"rays {shard}", "view"))
    typer.echo(format_rays_summary(s))


def grid_option(dataset: str, grid: str | None, range_: str | None):
    """The dataset's preset VoxelGrid with the `--grid n_rho,n_phi,n_z` and `--range rho0,phi0,z0,rho1,phi1,z1`
    overrides; a bad value is a usage error naming its option."""
    from segprep.errors import InputError
    from segprep.voxel_grid import VoxelGrid

    out = VoxelGrid.preset(dataset)
    option = "--grid"
    try:
        if grid is not None:
            out = dataclasses.replace(out, size=tuple(numbers_option(grid, 3, int)))
        option = "--range"
        if range_ is not None:
            bounds = numbers_option(range_, 6, float)
            out = dataclasses.replace(out, lo=tuple(bounds[:3]), hi=tuple(bounds[3:]))
    except (InputError, ValueError) as e:  # VoxelGrid's checks: sizes >= 2, finite min < max
        raise typer.BadParameter(str(e), param_hint=f"'{option}'") from None
    return out


def numbers_option(text: str, n: int, kind) -> list:
    """`text` as n comma-separated ints or floats; a float may be pi or -pi, as the presets' phi range is written.
    ValueError says what is wrong."""
    def number(part: str):
        if kind is float and part.lower() in ("pi", "+pi", "-pi"):
            return -math.pi if part.startswith("-") else math.pi
        return kind(part)

    what = "integers" if kind is int else "numbers (or pi, -pi)"
    values = []
    for part in text.replace(" ", "").split(","):
        try:
            values.append(number(part))
        except ValueError:
            raise ValueError(f"expected {n} comma-separated {what}, {part!r} is not one (got {text!r})") from None
    if len(values) != n:
        raise ValueError(f"expected {n} comma-separated numbers, got {len(values)} in {text!r}")
    return values


def format_rays_summary(s: dict) -> str:
    n = s["processed"]
    per = 1e3 * (s["compute_s"] + s["read_s"]) / n if n else 0.0
    lines = [
        f"rays {s['shard']} of {s['store']}: {n} views processed, {s['skipped']} skipped (done before), "
        f"{s['shards_written']} shards written{left_to_others_note(s)}; store {s['done_in_store']}/{s['views']} "
        "views done",
    ]
    if n:
        seen = s["seen_points_total"]
        share = f"; {100.0 * s['rays_total'] / seen:.1f} % of one ray per seen point" if seen else ""
        lines.append(f"  {s['mode']}: rays per view mean {s['rays_mean']:.1f}, median {s['rays_median']:.0f}{share}")
        vis = s["visible_total"]
        pct = 100.0 * s["covered_total"] / vis if vis else 100.0
        lines.append(f"  coverage: {s['covered_total']}/{vis} visible voxels traversed ({pct:.1f} %), worst view "
                     f"{100.0 * s['worst_coverage']:.1f} %" + (f"; {s['aimed_total']} voxels no point's ray reached "
                                                                  "got rays aimed inside them" if s["aimed_total"]
                                                                  else ""))
        if s["unreachable_total"]:
            n_un = s["unreachable_total"]
            lines.append(f"  {n_un} visible voxel{'s' * (n_un != 1)} no ray through the image can traverse (points "
                         "seen, cell outside the view), left uncovered")
        if s["have_masks"]:
            lines.append(f"  segments: {s['with_segments']} views with mask segment ids, {n - s['with_segments']} "
                         "waiting for their masks (fill them later with --segments-only)")
        else:
            lines.append("  segments: the store has no masks yet; segment ids are 0 (fill them later with "
                         "`segprep rays --segments-only`)")
        lines.append(f"  time: {per:.1f} ms per view ({1e3 * s['compute_s'] / n:.1f} computing, "
                     f"{1e3 * s['read_s'] / n:.1f} reading scans), wall {s['wall_s']:.1f} s")
    return "\n".join(lines)


def format_segments_summary(s: dict) -> str:
    return (f"segments {s['shard']} of {s['store']}: {s['filled']} views filled from masks, {s['unchanged']} already "
            f"up to date, {s['waiting_for_masks']} waiting for their masks, {s['not_computed']} without rays yet; "
            f"{s['shards_written']} shards written{left_to_others_note(s)} in {s['wall_s']:.1f} s")


@app.command()
def parallax(
    dataset: Format = typer.Option(..., "--dataset", help="Dataset format of --root (must match the store)."),
    root: Path = typer.Option(..., "--root", help="Dataset root (the scans' points are read from it)."),
    store: Path = typer.Option(..., "--store", help="Store written by `segprep calib`."),
    near: float = typer.Option(DEFAULT_NEAR, help="Points nearer to the camera than this (m) are left out."),
    far: float = typer.Option(DEFAULT_FAR, help="Points farther than this (m) are left out."),
    per_view: bool = typer.Option(True, "--per-view/--summary-only", help="Print the per-view table (JSON: views) too."),
    json_out: bool = typer.Option(False, "--json", help="Print the report as JSON."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Also write a PNG plot of it.", callback=png_path),
) -> None:
    """Parallax report: per view the LiDAR-camera time offset, the camera's motion and the pixel shift of plain projection.

    The shift is the median distance between projecting the scan's points with views/T_lidar_cam
    and with views/T_lidar_cam_lidar_time; a per-camera summary table follows.
    """
    from segprep import strict_json
    from segprep.parallax import format_parallax, parallax_json, parallax_report

    if plot is not None:  # before the report, which reads every scan
        from segprep.viz.source import refuse_inside_inputs

        refuse_inside_inputs(plot, "--plot", root=root, store=store)
    report = parallax_report(store, root, dataset=dataset.value, near=near, far=far,
                             progress=progress("parallax", "view"))
    if json_out:
        typer.echo(strict_json.dumps(parallax_json(report, per_view), indent=1))
    else:
        typer.echo(format_parallax(report, per_view=per_view))
    if plot is not None:
        from segprep.viz.parallax import parallax_plot

        typer.echo(f"wrote {parallax_plot(report, plot)}", err=json_out)
