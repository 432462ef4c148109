"""`segprep viz` and segprep.viz: the figures (masks, rays, render, bev, parallax), write_figures, the CLI.

Data (module fixture, built once): synthetic nuScenes, 1 scene x 2 keyframes, 6 cameras at 200 x 112
(--image-scale 0.125) -> calib --labeled-fraction 0.5 (1 labeled + 1 unlabeled train scan) -> masks
--generator slic -> rays --min-cover; a second store with calib only; two tiny runs (nerf and sup-only,
width 4, 2 steps, one thread) trained in-process. Figures are checked for their pixel size and for
not being blank (several colours, std > 0); the CLI for exit 0 + file written, and one bad input per
command (exit 2, one line, no traceback).
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from segprep.errors import InputError
from segprep.labels import IGNORE
from test_train import _check, segprep_cli

# one worker builds the module's store and runs (xdist_group), with one torch thread
pytestmark = [pytest.mark.xdist_group("viz"), pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def vdata(tmp_path_factory):
    from segprep.train.config import TrainConfig
    from segprep.train.engine import train

    base = tmp_path_factory.mktemp("viz")
    n, s = base / "n", base / "n.zarr"
    _check(segprep_cli("synth", "--format", "nuscenes", "--out", n, "--scans", 2, "--image-scale", 0.125))
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", n, "--store", s, "--labeled-fraction", 0.5))
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", n, "--store", base / "bare.zarr"))
    _check(segprep_cli("masks", "--dataset", "nuscenes", "--root", n, "--store", s, "--generator", "slic"))
    _check(segprep_cli("rays", "--dataset", "nuscenes", "--root", n, "--store", s, "--min-cover"))
    runs = {}
    for mode in ("nerf", "sup-only"):
        cfg = TrainConfig(dataset="nuscenes", root=str(n), store=str(s), mode=mode, width=4, epochs=1,
                          max_points=1500, rays_per_view=100, threads=1).validate()
        train(cfg, base / mode)
        runs[mode] = base / mode
    (base / "empty_run").mkdir()
    # a store of the same dataset whose scans have no labels (as nuScenes v1.0-test): lidarseg left out
    nolab = base / "nolab"
    shutil.copytree(n, nolab, ignore=shutil.ignore_patterns("lidarseg", "lidarseg.json"))
    _check(segprep_cli("calib", "--dataset", "nuscenes", "--root", nolab, "--store", base / "nolab.zarr"))
    shutil.copytree(s / "masks", base / "nolab.zarr" / "masks")  # the same views: the masks figure is due first
    return {"root": n, "store": s, "bare": base / "bare.zarr", "nolabels": base / "nolab.zarr",
            "nolabels_root": nolab, "runs": runs, "base": base}


def _png(path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _not_blank(img: np.ndarray, min_colors: int = 8) -> None:
    assert img.std() > 0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) >= min_colors


def _hw(vdata, view: int) -> tuple[int, int]:
    from segprep.store import open_store

    return tuple(int(x) for x in open_store(vdata["store"])["views"]["hw"][view])


# ---- pure functions -------------------------------------------------------------------------------

def test_palettes_and_segment_colors():
    from segprep.viz.colors import IGNORE_COLOR, class_palette, colorize_labels, segment_colors

    for ds, c in (("nuscenes", 16), ("semantickitti", 19), ("scribblekitti", 19)):
        pal = class_palette(ds)
        assert pal.shape == (c, 3) and pal.dtype == np.uint8 and len(np.unique(pal, axis=0)) == c
    assert tuple(class_palette("semantickitti")[0]) == (100, 150, 245)  # car, semantic-kitti.yaml BGR -> RGB
    lab = colorize_labels(np.array([[0, IGNORE], [15, 99]]), class_palette("nuscenes"))
    assert lab.shape == (2, 2, 3) and tuple(lab[0, 1]) == IGNORE_COLOR == tuple(lab[1, 1])
    seg = segment_colors(200)
    assert seg.shape == (201, 3) and tuple(seg[0]) == (0, 0, 0) and len(np.unique(seg[1:], axis=0)) == 200


def test_masks_overlay_tints_segments_and_draws_boundaries():
    from segprep.viz.colors import segment_colors
    from segprep.viz.masks import masks_overlay

    img = np.full((20, 30, 3), 100, np.uint8)
    seg = np.zeros((20, 30), np.uint16)
    seg[:, :10], seg[:, 10:20] = 1, 2  # columns 20.. unmasked
    out = masks_overlay(img, seg, alpha=0.5)
    assert np.all(out[:, 9] == 255) and np.all(out[:, 19] == 255)  # boundaries 1|2 and 2|none
    assert np.all(out[:, 25] == 100)  # no mask: untouched
    expect = np.round(0.5 * 100 + 0.5 * segment_colors(2)[1].astype(np.float32)).astype(np.uint8)
    assert np.array_equal(out[5, 3], expect) and not np.array_equal(out[5, 3], out[5, 13])


def test_bev_raster_orientation_and_highest_point_wins():
    from segprep.viz.bev import bev_axes, bev_raster

    pts = np.array([[10.0, 20.0, 0.0], [10.0, 20.0, 1.0], [-30.0, -40.0, 0.0]])  # nuScenes: x right, y forward
    right, up, _ = bev_axes(pts, "nuscenes")
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    img = bev_raster(right, up, pts[:, 2], colors, extent=50.0, size=100, dot=1)
    assert tuple(img[30, 60]) == (0, 255, 0)  # row (50 - 20) / 1, col (10 + 50) / 1; the higher point
    assert tuple(img[90, 20]) == (0, 0, 255)
    assert (np.any(img != 255, axis=2)).sum() == 2
    r, u, _ = bev_axes(np.array([[5.0, 2.0, 0.0]]), "semantickitti")  # KITTI: x forward, y left
    assert (r[0], u[0]) == (-2.0, 5.0)


@pytest.mark.parametrize("hw, k", [((23, 37), 4), ((900, 1600), 8), ((5, 3), 1), ((7, 11), 16)])
def test_stride_grid_shape_is_the_shape_of_the_stride_pixels(hw, k):
    """grid_rays returns the grid's shape for the figures: it must be stride_pixels' rows and columns."""
    from segprep.rays.bundle import stride_count, stride_grid_shape, stride_pixels

    uv = stride_pixels(hw, k)
    rows, cols = stride_grid_shape(hw, k)
    assert len(uv) == rows * cols == stride_count(hw, k)
    grid = uv.reshape(rows, cols, 2)  # row-major: v constant along a row, u along a column
    assert (grid[:, :, 1] == grid[:, :1, 1]).all() and (grid[:, :, 0] == grid[:1, :, 0]).all()


def test_upsample_grid_puts_each_value_on_its_pixel_centre():
    from segprep.rays.bundle import stride_pixels
    from segprep.viz.image import upsample_grid

    hw, k = (23, 37), 4
    uv = stride_pixels(hw, k)
    gh, gw = len(range((k - 1) // 2, hw[0], k)), len(range((k - 1) // 2, hw[1], k))
    vals = np.arange(gh * gw).reshape(gh, gw)
    up = upsample_grid(vals, hw, k)
    assert up.shape == hw
    assert np.array_equal(up[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)], vals.ravel())


# ---- figures --------------------------------------------------------------------------------------

def test_write_figures_checks_every_input_before_writing_one(vdata, tmp_path):
    from segprep.viz import write_figures

    common = dict(dataset="nuscenes", root=vdata["root"], store=vdata["store"])
    headless = tmp_path / "headless"  # a nerf run that lost its checkpoint: the render's run, past the BEV's two
    shutil.copytree(vdata["runs"]["nerf"], headless)
    (headless / "checkpoint.pt").unlink()
    sup = vdata["runs"]["sup-only"]
    for kw, problem in ((dict(runs=[vdata["runs"]["nerf"], tmp_path / "none"]), "no inference model here"),
                        (dict(runs=[sup, sup, headless]), "no checkpoint.pt in this run directory"),
                        (dict(runs=[], scan=99), "out of range"), (dict(runs=[], view=999), "out of range")):
        with pytest.raises(InputError, match=problem):
            write_figures(tmp_path / "figs", **common, **kw)
        assert not (tmp_path / "figs").exists()


def test_write_figures_checks_the_bev_scan_and_the_runs_dataset_before_writing_one(vdata, tmp_path):
    """A BEV scan without labels, a run of another dataset (only its rendering, or its BEV panel, would find out):
    refused before the first figure, not after the masks and rays figures are written."""
    import json

    from segprep.viz import write_figures

    other = tmp_path / "kitti_run"  # the nerf run, said to be trained on KITTI
    shutil.copytree(vdata["runs"]["nerf"], other)
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "dataset": "semantickitti"}))
    for kw, problem in ((dict(store=vdata["store"], runs=[other]), "the run was trained on semantickitti, the store "
                                                                   "holds nuscenes"),
                        (dict(store=vdata["nolabels"], root=vdata["nolabels_root"], runs=[], scan=0),
                         "scan 0 has no labels")):
        with pytest.raises(InputError, match=problem):
            write_figures(tmp_path / "figs", **{"dataset": "nuscenes", "root": vdata["root"], **kw})
        assert not (tmp_path / "figs").exists()


def test_write_figures_leaves_the_bev_out_on_a_store_without_labels_and_reports_each_figure(vdata, tmp_path):
    from segprep.viz import write_figures

    said = []
    paths = write_figures(tmp_path / "figs", dataset="nuscenes", root=vdata["nolabels_root"], store=vdata["nolabels"],
                          runs=[vdata["runs"]["sup-only"]], report=said.append)
    v = int(paths[0].name[len("masks_view"):-4])
    assert [p.name for p in paths] == [f"masks_view{v}.png", "parallax.png"] and said == paths
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(p.name for p in paths)


def test_the_bev_takes_a_run_of_other_datasets_with_the_same_classes_and_the_render_only_its_own(tmp_path):
    """ScribbleKITTI and SemanticKITTI share their 19 classes: a run of one predicts for a store of the other (as
    `viz bev` and `eval` accept); its NeRF head renders only for its own dataset's store."""
    import json

    from segprep.viz.render import check_run_dataset

    (tmp_path / "config.json").write_text(json.dumps({"dataset": "scribblekitti"}))
    check_run_dataset(tmp_path, "semantickitti", classes_only=True)
    check_run_dataset(tmp_path, "scribblekitti")
    for kw in ({}, {"classes_only": True}):
        with pytest.raises(InputError, match="the run was trained on scribblekitti, the store holds "):
            check_run_dataset(tmp_path, "nuscenes" if kw else "semantickitti", **kw)


def test_write_figures_writes_every_kind(vdata, tmp_path):
    from segprep.viz import write_figures

    runs = [vdata["runs"]["nerf"], vdata["runs"]["sup-only"]]
    paths = write_figures(tmp_path / "figs", dataset="nuscenes", root=vdata["root"], store=vdata["store"], runs=runs)
    names = [p.name for p in paths]
    v = int(names[0][len("masks_view"):-4])
    assert names[:3] == [f"masks_view{v}.png", f"rays_view{v}.png", f"render_view{v}.png"]
    assert names[3].startswith("bev_scan") and names[4] == "parallax.png"
    H, W = _hw(vdata, v)
    imgs = {p.name.split("_")[0].split(".")[0]: _png(p) for p in paths}
    assert imgs["masks"].shape == (H, W, 3) and imgs["rays"].shape == (H, W, 3)
    r = imgs["render"]
    assert r.shape[1] == 2 * W + 4 and r.shape[0] > 2 * H + 4  # 2 x 2 panels + legend strip
    assert imgs["bev"].shape[1] == 3 * 700 and imgs["bev"].shape[0] > 600  # 3 panels of 600 px + 1 in at 100 dpi
    for name, img in imgs.items():
        _not_blank(img, min_colors=8)
    assert np.any(np.all(imgs["masks"] == 255, axis=2))  # boundaries drawn
    assert np.any(np.all(imgs["rays"] == (255, 235, 0), axis=2))  # ray dots
    # only the store's figures without runs; a sup-only run is not rendered
    few = write_figures(tmp_path / "few", dataset="nuscenes", root=vdata["root"], store=vdata["bare"],
                        runs=[vdata["runs"]["sup-only"]])
    assert [p.name.split("_")[0].split(".")[0] for p in few] == ["bev", "parallax"]
    # the render is of the first run with a NeRF head, wherever it is given
    swapped = write_figures(tmp_path / "swapped", dataset="nuscenes", root=vdata["root"], store=vdata["store"],
                            runs=runs[::-1], view=v)
    assert [p.name for p in swapped][:3] == names[:3]
    assert np.array_equal(_png(swapped[2]), r)


def test_render_view_arrays(vdata):
    from segprep.viz.render import render_view

    r = render_view(vdata["runs"]["nerf"], store=vdata["store"], root=vdata["root"], dataset="nuscenes", view=1,
                    stride=8, device="cpu")
    H, W = _hw(vdata, 1)
    shape = (len(range(3, H, 8)), len(range(3, W, 8)))
    assert r["classes"].shape == r["entropy"].shape == r["pseudo"].shape == r["segment"].shape == shape
    np.testing.assert_allclose(r["probs"].sum(-1), 1.0, atol=1e-5)
    assert np.all(r["entropy"] >= -1e-6) and np.all(r["entropy"] <= np.log(16) + 1e-5)
    assert np.array_equal(r["classes"], r["probs"].argmax(-1))
    seg, ps = r["segment"].ravel(), r["pseudo"].ravel()
    assert np.all(ps[seg == 0] == IGNORE)
    for s in np.unique(seg[ps != IGNORE]):  # a kept segment labels all its rays alike
        assert len(np.unique(ps[seg == s])) == 1


def test_render_refuses_a_run_without_nerf_head(vdata, tmp_path):
    from segprep.viz.render import render_figure, render_view

    with pytest.raises(InputError, match="no NeRF head"):
        render_figure(tmp_path / "x.png", vdata["runs"]["sup-only"], store=vdata["store"], root=vdata["root"], view=0)
    H, W = _hw(vdata, 1)
    with pytest.raises(InputError, match=f"--stride {2 * H + 1} leaves no pixel of view 1's {W} x {H} image"):
        render_view(vdata["runs"]["nerf"], store=vdata["store"], root=vdata["root"], view=1, stride=2 * H + 1,
                    device="cpu")
    r = render_view(vdata["runs"]["nerf"], store=vdata["store"], root=vdata["root"], view=1, stride=2 * H - 1,
                    device="cpu")  # the widest grid that still has a row: one pixel centre per column block
    assert r["classes"].shape == (1, len(range(H - 1, W, 2 * H - 1)))


def test_masks_and_rays_figures_do_not_import_torch(vdata, tmp_path):
    code = ("import sys\n"
            "from segprep.viz.masks import masks_figure\n"
            "from segprep.viz.rays import rays_figure\n"
            f"masks_figure({str(tmp_path / 'm.png')!r}, store={str(vdata['store'])!r}, root={str(vdata['root'])!r}, "
            "camera='CAM_FRONT', scan=0)\n"
            f"rays_figure({str(tmp_path / 'r.png')!r}, store={str(vdata['store'])!r}, root={str(vdata['root'])!r}, "
            "view=2)\n"
            "assert 'torch' not in sys.modules and 'matplotlib' not in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.png").is_file() and (tmp_path / "r.png").is_file()


# ---- CLI ------------------------------------------------------------------------------------------

def test_cli_commands_write_their_figures(vdata, tmp_path):
    from typer.testing import CliRunner

    from segprep.cli.main import app

    common = ["--dataset", "nuscenes", "--root", str(vdata["root"]), "--store", str(vdata["store"])]
    cases = {
        "masks": ["viz", "masks", *common, "--view", "3"],
        "rays": ["viz", "rays", *common, "--camera", "CAM_BACK", "--scan", "1"],
        "render": ["viz", "render", *common, "--view", "1", "--run", str(vdata["runs"]["nerf"]), "--stride", "6",
                   "--device", "cpu"],
        "bev": ["viz", "bev", *common, "--run", str(vdata["runs"]["sup-only"]), "--scan", "0", "--size", "200",
                "--device", "cpu"],
        "parallax": ["viz", "parallax", *common],
        "report": ["parallax", *common, "--summary-only", "--plot"],
    }
    runner = CliRunner()
    for name, args in cases.items():
        out = tmp_path / f"{name}.png"
        res = runner.invoke(app, [*args, str(out)] if name == "report" else [*args, "--out", str(out)])
        assert res.exit_code == 0, (name, res.output, res.exception)
        assert out.is_file(), name
        _not_blank(_png(out))
    assert _png(tmp_path / "masks.png").shape[:2] == _hw(vdata, 3)
    bev = _png(tmp_path / "bev.png")
    assert bev.shape[1] == 2 * 300 and bev.shape[0] > 200  # ground truth + one run, 200 px + 1 in each


def test_a_figure_name_that_is_not_png_is_refused(vdata, tmp_path):
    common = ["--dataset", "nuscenes", "--root", str(vdata["root"]), "--store", str(vdata["store"])]
    for args in (["viz", "masks", *common, "--view", "3", "--out", tmp_path / "x.jpg"],
                 ["parallax", *common, "--summary-only", "--plot", tmp_path / "x.jpeg"]):
        r = segprep_cli(*args, timeout=120)
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert "figures are PNG files; give a name ending in .png" in r.stderr, r.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("case", ["masks", "rays", "render", "bev", "bev size", "parallax", "view and scan",
                                  "scan and view", "extent inf", "name too long"])
def test_cli_bad_input_is_one_line_exit_2(vdata, tmp_path, case):
    root, store = str(vdata["root"]), str(vdata["store"])
    out = ["--out", str(tmp_path / "x.png")]
    args = {
        "masks": ["viz", "masks", "--dataset", "nuscenes", "--root", root, "--store", str(vdata["bare"]),
                  "--view", "0"],
        "rays": ["viz", "rays", "--dataset", "nuscenes", "--root", root, "--store", store, "--view", "999"],
        "render": ["viz", "render", "--dataset", "nuscenes", "--root", root, "--store", store, "--view", "0",
                   "--run", str(vdata["base"] / "empty_run")],
        "bev": ["viz", "bev", "--dataset", "nuscenes", "--root", root, "--store", store, "--scan", "7"],
        "bev size": ["viz", "bev", "--dataset", "nuscenes", "--root", root, "--store", store, "--scan", "0",
                     "--size", "100000"],  # a raster of tens of GiB: refused, not a MemoryError
        "parallax": ["viz", "parallax", "--dataset", "nuscenes", "--root", root, "--store", str(tmp_path / "none")],
        # a figure of another view or scan than the one asked for, before: --scan (--view) was left unread
        "view and scan": ["viz", "masks", "--dataset", "nuscenes", "--root", root, "--store", store, "--view", "2",
                          "--scan", "1"],
        "scan and view": ["viz", "bev", "--dataset", "nuscenes", "--root", root, "--store", store, "--scan", "1",
                          "--view", "2"],
        "extent inf": ["viz", "bev", "--dataset", "nuscenes", "--root", root, "--store", store, "--extent", "inf"],
        "name too long": ["viz", "masks", "--dataset", "nuscenes", "--root", root, "--store", store, "--view", "2"],
    }[case]
    expect = {"masks": "no masks group", "rays": "out of range", "render": "no checkpoint.pt",
              "bev": "out of range", "bev size": "less than or equal to 8192", "parallax": "no segprep store",
              "view and scan": "not both", "scan and view": "not both", "extent inf": "--extent must be a finite",
              "name too long": "cannot write the figure (File name too long)"}[case]
    if case == "name too long":  # the user's to fix (exit 2), not the machine's
        out = ["--out", str(tmp_path / ("a" * 300 + ".png"))]
    r = segprep_cli(*args, *out, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x.png").exists()


def test_a_stop_signal_while_a_figure_is_written_leaves_no_file(vdata, tmp_path):
    """A scheduler's SIGTERM during the PNG write ends viz as Ctrl-C does: one line, exit 143, and the figure's
    temporary file deleted (the signal's default kill left it beside --out)."""
    script = ("import os, signal, time\n"
              "from PIL import Image\n"
              "def save(self, fp, *args, **kwargs):\n"
              "    open(fp, 'wb').write(b'\\x89PNG')\n"
              "    os.kill(os.getpid(), signal.SIGTERM)\n"
              "    time.sleep(30)\n"
              "Image.Image.save = save\n"
              "from segprep.cli import entry_point\n"
              "entry_point()\n")
    out = tmp_path / "figs" / "m.png"
    r = subprocess.run([sys.executable, "-c", script, "viz", "masks", "--dataset", "nuscenes", "--root",
                        str(vdata["root"]), "--store", str(vdata["store"]), "--view", "2", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert (r.returncode, r.stdout, r.stderr) == (143, "", "error: stopped by SIGTERM\n")
    assert list(out.parent.iterdir()) == []


def test_a_view_edited_after_calib_is_refused(vdata, tmp_path):
    """views/K with a zero focal length written into the store after calib: one line naming the view."""
    import zarr

    store = tmp_path / "edited.zarr"
    shutil.copytree(vdata["store"], store)
    K = zarr.open_group(str(store), mode="r+")["views"]["K"]
    row = K[2]
    row[0, 0] = 0.0
    K[2] = row
    r = segprep_cli("viz", "rays", "--dataset", "nuscenes", "--root", str(vdata["root"]), "--store", str(store),
                    "--view", "2", "--out", str(tmp_path / "x.png"), timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.startswith(f"error: {store / 'views'}: view 2 (") and len(r.stderr.splitlines()) == 1, r.stderr
    assert "K is not a pinhole camera's" in r.stderr and not (tmp_path / "x.png").exists()


# ---- outputs never among the inputs, model files that do not fit ---------------------------------

@pytest.mark.parametrize("case", ["masks", "rays", "render", "bev", "parallax", "all"])
def test_a_figure_inside_the_root_or_the_store_is_refused(vdata, tmp_path, case):
    """--out (--out-dir) inside --root, also through a link, or inside --store: one line naming it, exit 2,
    nothing written there."""
    root, store = vdata["root"], vdata["store"]
    (tmp_path / "link").symlink_to(root)
    extra = {"masks": ["--view", "0"], "rays": ["--view", "0"], "bev": ["--scan", "0"], "parallax": [], "all": [],
             "render": ["--view", "0", "--run", str(vdata["runs"]["nerf"])]}[case]
    before = sorted(p for d in (root, store) for p in d.rglob("*"))
    cases = [(tmp_path / "link" / "samples" / "x.png", f"is inside the dataset root (--root {root})"),
             (store / "views" / "x.png", f"is inside the store (--store {store})")]
    option = "--out-dir" if case == "all" else "--out"
    if case == "all":
        cases = [(out.parent, what) for out, what in cases] + [(store, f"is the store (--store {store})")]
    for out, what in cases:
        r = segprep_cli("viz", case, "--dataset", "nuscenes", "--root", root, "--store", store, *extra, option, out,
                        timeout=120)
        assert r.returncode == 2, r.stdout + r.stderr
        assert r.stderr == f"error: {out}: {what}, which a figure must not write into; pick another {option}\n"
    assert sorted(p for d in (root, store) for p in d.rglob("*")) == before


def test_a_parallax_plot_inside_the_root_is_refused(vdata):
    root, store = vdata["root"], vdata["store"]
    out = root / "samples" / "x.png"
    r = segprep_cli("parallax", "--dataset", "nuscenes", "--root", root, "--store", store, "--summary-only",
                    "--plot", out, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith(f"error: {out}: is inside the dataset root"), r.stderr
    assert r.stdout == "" and not out.exists()


def test_render_refuses_a_checkpoint_whose_weights_do_not_fit_and_a_model_file(vdata, tmp_path):
    import re

    import torch

    run = tmp_path / "run"
    shutil.copytree(vdata["runs"]["nerf"], run)
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    first = next(iter(state["model"]))
    del state["model"][first]
    torch.save(state, run / "checkpoint.pt")
    common = ["--dataset", "nuscenes", "--root", vdata["root"], "--store", vdata["store"], "--view", "1",
              "--out", tmp_path / "x.png"]
    r = segprep_cli("viz", "render", "--run", run, *common, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.fullmatch(rf"error: {re.escape(str(run / 'checkpoint.pt'))}: the weights do not fit the "
                        rf"SegmentationModel: 1 of its \d+ keys missing \(first: {re.escape(first)}\)\n", r.stderr)
    model = vdata["runs"]["nerf"] / "model.pt"
    r = segprep_cli("viz", "render", "--run", model, *common, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr == (f"error: {model}: is a file, not a run directory: rendering needs the NeRF head in the "
                        "run's checkpoint.pt (the inference model has none); pass the run directory\n")
    # a checkpoint whose configuration says another width than its weights
    from segprep.viz.render import load_run_model

    state = torch.load(vdata["runs"]["nerf"] / "checkpoint.pt", weights_only=False)
    state["config"]["width"] = 8
    torch.save(state, run / "checkpoint.pt")
    with pytest.raises(InputError, match=r"conv1\.weight has shape \(4, .* where the model has \(8, ") as e:
        load_run_model(run)
    assert e.value.path == str(run / "checkpoint.pt") and "\n" not in e.value.message
    assert not (tmp_path / "x.png").exists()


def test_the_bev_ground_truth_of_a_scribblekitti_scan_is_its_full_labels_not_its_scribbles(tmp_path):
    """What eval scores: SemanticKITTI's labels/ (the scribbles are training's annotation only)."""
    from segprep.datasets import open_dataset
    from segprep.store import open_store
    from segprep.store.calib import calibrate
    from segprep.synth import synthesize
    from segprep.viz.source import load_ground_truth_scan, load_scan

    root = synthesize("scribblekitti", tmp_path / "ds", scans=1, image_scale=0.25)
    calibrate("scribblekitti", root, tmp_path / "s.zarr", split="train", check_points=False)
    top = open_store(tmp_path / "s.zarr")
    full = open_dataset("semantickitti", root, split="train", cameras=False)
    want = full.load(full.scans[0]).labels
    got = load_ground_truth_scan(top, root, 0, "scribblekitti")
    scribbles = load_scan(top, root, 0, "scribblekitti").labels
    np.testing.assert_array_equal(got.labels, want)
    assert (scribbles == IGNORE).mean() > (want == IGNORE).mean() + 0.5  # the scribbles label few points
