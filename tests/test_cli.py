"""The command-line contract: --help everywhere, --version, exit codes, one-line errors."""

import os
import shutil
import subprocess
import sys

import cli_process
import pytest

import segprep

COMMANDS = ["synth", "calib", "inspect", "export-sam", "masks", "rays", "parallax", "train", "eval", "predict", "demo",
            "viz", "viz all"]


def run(*args):
    return cli_process.run(args)


def test_version():
    r = run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"segprep {segprep.__version__}"


@pytest.mark.parametrize("command", COMMANDS)
def test_help(command):
    r = run(*command.split(), "--help")
    assert r.returncode == 0 and "Usage" in r.stdout


def test_every_command_summary_is_one_line():
    """`segprep --help` lists a command by its help's first paragraph, line breaks and all: keep it one line."""
    import typer.main

    from segprep.cli.main import app

    def commands(group, prefix=""):
        for name, command in getattr(group, "commands", {}).items():
            yield prefix + name, command
            yield from commands(command, prefix + name + " ")

    found = dict(commands(typer.main.get_command(app)))
    assert set(COMMANDS) <= set(found)
    for name, command in found.items():
        summary = (command.help or "").strip().split("\n\n")[0]
        assert summary and "\n" not in summary, (name, summary)


@pytest.mark.parametrize("args, problem", [
    (("calib", "--dataset", "nuscenes"), "calib: Missing option '--root'."),
    (("synth", "--format", "waymo", "--out", "/tmp/x"), "synth: Invalid value for '--format': "),
    (("masks", "--sam-model", "m"), "masks: No such option: --sam-model"),
    (("rays", "--resume", "--overwrite", "--dataset", "nuscenes", "--store", "s"), "rays: Invalid value: use either"),
    (("rays", "--dataset", "nuscenes", "--store", "s", "--root", "r", "--grid", "240,180"),
     "rays: Invalid value for '--grid': expected 3 comma-separated numbers, got 2 in '240,180'"),
    (("rays", "--dataset", "nuscenes", "--store", "s", "--root", "r", "--range", "0,-3,-4,50,-4,2"),
     "rays: Invalid value for '--range': grid range needs finite min < max per axis"),
    (("frobnicate",), "segprep: No such command 'frobnicate'."),
    (("eval", "--run"), "segprep eval: Option '--run' requires an argument."),  # told in the top context
    (("viz", "bev", "--out"), "segprep viz bev: Option '--out' requires an argument."),
    (("export-sam", "--tiny", "--variant", "sam", "--model-type", "vit_b", "--out", "/tmp/x"),
     "export-sam: Invalid value: --model-type names the encoder of --checkpoint; --tiny builds its own"),
])
def test_usage_error_is_one_line_exit_2(args, problem):
    """Bad options or arguments are bad input like any other: one stderr line naming the command, exit 2."""
    r = run(*args)
    assert r.returncode == 2 and r.stdout == ""
    [line] = r.stderr.splitlines()
    assert line.startswith("error: ") and problem in line and line.endswith(" --help`)"), line


@pytest.mark.parametrize("args, typo, suggestion", [
    (("masks", "--foo", "x"), "--foo", None),  # click: "(Possible options: --root)", from the shared `--` alone
    (("masks", "--outt", "x"), "--outt", None),  # masks has no --out
    (("train", "--stor", "x"), "--stor", "(Possible options: --store)"),  # click also offered --lr
    (("viz", "bev", "--sise", "3"), "--sise", "(Possible options: --size)"),
    (("calib", "--no-check-point"), "--no-check-point", "--no-check-points)"),
])
def test_an_unknown_option_is_told_with_the_options_close_to_it(args, typo, suggestion):
    r = run(*args)
    [line] = r.stderr.splitlines()
    assert r.returncode == 2 and f"No such option: {typo}" in line, line
    assert (suggestion in line) if suggestion else ("Possible options" not in line), line


@pytest.mark.parametrize("args", [(), ("viz",)])
def test_no_arguments_prints_the_help(args):
    r = run(*args)
    assert r.returncode == 2 and "Usage" in r.stdout and r.stderr == ""


def test_ctrl_c_while_the_front_end_loads_is_one_line():
    """The console script's entry point imports Typer and the commands inside itself: a KeyboardInterrupt
    raised by that import (here from an import hook, as Ctrl-C in the first ~0.1 s) is one line, exit 130."""
    code = ("import sys\n"
            "class CtrlC:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'typer':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, CtrlC())\n"
            "from importlib.metadata import entry_points\n"
            "[ep] = [e for e in entry_points(group='console_scripts') if e.name == 'segprep']\n"
            "ep.load()()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (130, "", "error: interrupted\n")


@pytest.mark.parametrize("signame, code", [("SIGTERM", 143), ("SIGUSR1", 138)])
def test_a_stop_signal_that_turned_into_another_error_is_still_the_stop_line(signame, code, tmp_path):
    """A SIGTERM (or SLURM's --signal=USR1) to calib raises Stopped where Python is. Code that catches it may
    raise another error (an import cut short raises TypeError "expected a message argument"): still the stop's
    line and exit 128 + signal, not an unexplained failure with exit 1."""
    script = ("import os, signal, time\n"
              "import segprep.datasets as datasets\n"
              "def open_dataset(*args, **kwargs):\n"
              "    try:\n"
              f"        os.kill(os.getpid(), signal.{signame})\n"
              "        time.sleep(30)\n"
              "    except BaseException:\n"
              "        raise TypeError('expected a message argument') from None\n"
              "datasets.open_dataset = open_dataset\n"
              "from segprep.cli import entry_point\n"
              "entry_point()\n")
    r = subprocess.run([sys.executable, "-c", script, "calib", "--dataset", "nuscenes", "--root", str(tmp_path),
                        "--store", str(tmp_path / "s.zarr")], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout, r.stderr) == (code, "", f"error: stopped by {signame}\n")


@pytest.mark.parametrize("when", ["atexit", "module teardown"])
@pytest.mark.parametrize("args", [("--version",), ("synth", "--format", "semantickitti", "--scans", "1",
                                                 "--image-scale", "0.05")])
def test_a_stop_signal_after_the_command_finished_is_its_exit_code(args, when, tmp_path):
    """SLURM's SIGTERM as a job ends can come while the interpreter shuts down, after the summary: the work is
    done, so the exit code is the command's, not 143 without a line (a scheduler would requeue it). The signal
    comes from an atexit handler here, or from a finalizer as the modules are torn down, after Python has reset
    its own signal handlers to the default (an exit-at-once handler was killed there: 143, no line)."""
    send = "os.kill(os.getpid(), signal.SIGTERM), time.sleep(1)"
    late = (f"atexit.register(lambda: ({send}))\n" if when == "atexit" else
            f"class Late:\n    def __del__(self):\n        {send}\nlate = Late()\n")
    script = ("import atexit, os, signal, time\n" + late +
              "from segprep.cli import entry_point\n"
              "entry_point()\n")
    extra = ("--out", str(tmp_path / "d")) if args[0] == "synth" else ()
    r = subprocess.run([sys.executable, "-c", script, *args, *extra], capture_output=True, text=True, timeout=120)
    assert (r.returncode, r.stderr) == (0, ""), r.stderr
    assert r.stdout.strip() == f"segprep {segprep.__version__}" if args[0] == "--version" else "wrote" in r.stdout


@pytest.mark.parametrize("when", ["build", "delete of the old"])
@pytest.mark.parametrize("command", ["synth", "export-sam"])
def test_a_sigterm_leaves_the_old_output_or_the_new_one_and_nothing_half_built(command, when, tmp_path):
    """synth and export-sam build their output beside it, then swap it in (--overwrite): a scheduler's SIGTERM
    is the stop line and exit 143; during the build the old output stays and the half-built one is deleted,
    during the old one's delete the new one is in place (not a half-deleted old one)."""
    out = tmp_path / "out"
    out.mkdir()  # what --overwrite replaces: a dataset synth wrote, a model directory
    (out / "segprep_gt").mkdir() if command == "synth" else (out / "model.json").write_text("{}")
    target = ("segprep.synth.nuscenes", "write_nuscenes") if command == "synth" else ("segprep.sam.export",
                                                                                     "export_model")
    code = ("import os, signal, sys, time\n"
            f"import {target[0]} as module\n"
            "import segprep.atomic_file as atomic_file\n"
            "from pathlib import Path\n"
            "def stop():\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(30)\n"
            "def build(*args, **kwargs):\n"
            "    new = next(a for a in (*args, *kwargs.values()) if isinstance(a, Path))\n"
            "    (new / 'new').write_bytes(b'x' * 1000)\n"
            f"    {'stop()' if when == 'build' else 'pass'}\n"
            "    return {'checksums': {}}\n"
            f"module.{target[1]} = build\n"
            f"atomic_file._remove = lambda path: stop()\n"
            "from segprep.cli import entry_point\n"
            "entry_point()\n")
    args = (["synth", "--format", "nuscenes"] if command == "synth" else ["export-sam", "--variant", "sam", "--tiny"])
    r = subprocess.run([sys.executable, "-c", code, *args, "--out", str(out), "--overwrite"], capture_output=True,
                       text=True, timeout=120)
    assert (r.returncode, r.stdout, r.stderr) == (143, "", "error: stopped by SIGTERM\n")
    if when == "build":
        assert [p.name for p in tmp_path.iterdir()] == ["out"]
        assert [p.name for p in out.iterdir()] == ["segprep_gt" if command == "synth" else "model.json"]
    else:
        assert "new" in [p.name for p in out.iterdir()]
        [aside] = [p for p in tmp_path.iterdir() if p.name != "out"]  # its delete was stopped: the next swap's
        assert aside.name.startswith(".out.old-")


def test_a_peer_failure_is_said_by_rank_0_only_with_the_failing_rank_and_its_exit_code(tmp_path):
    """A DDP process stopping for another's failure (segprep.train.distributed): rank 0 names the failing
    rank and its error, another rank prints nothing; both exit with the failing process's code. A diverged
    run is one line too, exit 1."""
    def train_failing_on(this_rank, exit_code, error=None):
        error = error or f"PeerFailure(1, 'node3/store.zarr: cannot read', {exit_code}, this_rank={this_rank})"
        code = ("import segprep.train.engine as engine\n"
                "from segprep.errors import PeerFailure, TrainingDiverged\n"
                "def train(*args, **kwargs):\n"
                f"    raise {error}\n"
                "engine.train = train\n"
                "from segprep.cli import entry_point\n"
                "entry_point()\n")
        return subprocess.run([sys.executable, "-c", code, "train", "--dataset", "nuscenes", "--root", str(tmp_path),
                               "--store", str(tmp_path / "s.zarr"), "--out", str(tmp_path / "run")],
                              capture_output=True, text=True, timeout=60)

    r = train_failing_on(0, 2)
    assert (r.returncode, r.stdout, r.stderr) == (2, "", "error: rank 1: node3/store.zarr: cannot read\n")
    r = train_failing_on(2, 1)
    assert (r.returncode, r.stdout, r.stderr) == (1, "", "")
    r = train_failing_on(0, 1, "TrainingDiverged('runs/x: the loss is not finite at step 3 (nan)')")
    assert (r.returncode, r.stdout, r.stderr) == (1, "", "error: runs/x: the loss is not finite at step 3 (nan)\n")


def test_missing_store_is_one_line_exit_2(tmp_path):
    r = run("inspect", str(tmp_path / "nope.zarr"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"error: {tmp_path / 'nope.zarr'}: no segprep store here (run `segprep calib` first)"]


def test_progress_bars_start_no_monitor_thread():
    """tqdm's monitor thread writes to stderr by itself; the CLI turns it off before DataLoader workers fork."""
    import subprocess
    import sys

    code = ("import sys, threading; from segprep.cli.app import progress; from tqdm import tqdm; "
            "list(progress('x', 'it')(range(3))); tqdm(total=2, file=sys.stderr, disable=False).update(1); "
            "print(sorted(t.name for t in threading.enumerate()))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "['MainThread']", (r.stdout, r.stderr)


def test_library_never_imports_the_cli():
    code = ("import sys, segprep, segprep.store, segprep.store.calib, segprep.datasets.subsets, segprep.synth; "
            "print(any(m.startswith('segprep.cli') for m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.stdout.strip() == "False", r.stderr


def test_a_fork_of_the_test_server_gives_what_a_fresh_interpreter_gives(tmp_path):
    """The tests run commands as forks of a server that has imported segprep (tests/cli_process.py); here the
    same commands in fresh interpreters, as users run them: same exit code, stdout and stderr, and the
    same bytes written."""
    from segprep.synth import synthesize

    root, store = synthesize("nuscenes", tmp_path / "ds", scans=1, image_scale=0.25), tmp_path / "s.zarr"

    def written():
        return sorted((p.relative_to(store), p.read_bytes()) for p in store.rglob("*") if p.is_file())

    for argv in ([["--version"], ["inspect", tmp_path / "nope.zarr"], ["calib", "--dataset", "nuscenes"],
                  ["calib", "--dataset", "nuscenes", "--root", root, "--store", store], ["inspect", store],
                  ["train", "--dataset", "nuscenes", "--root", root, "--store", store, "--out", tmp_path / "run"]]):
        forked = cli_process.run(argv)
        writes = argv[0] == "calib" and forked.returncode == 0
        if writes:
            stored = written()
            shutil.rmtree(store)
        fresh = subprocess.run([sys.executable, "-m", "segprep", *map(str, argv)], capture_output=True, text=True)
        assert (forked.returncode, forked.stdout, forked.stderr) == (fresh.returncode, fresh.stdout, fresh.stderr), argv
        if writes:
            assert written() == stored
    assert fresh.returncode == 2 and fresh.stderr.count("\n") == 1 and "mode nerf needs" in fresh.stderr  # torch loaded


def test_option_choices_are_the_librarys():
    """The CLI's choice lists (Typer enums, so that --help lists them) name exactly what the library accepts."""
    from segprep.cli.app import Format, Split
    from segprep.cli.demo import DemoFormat
    from segprep.cli.masks import Provider
    from segprep.cli.sam import ModelType, Variant
    from segprep.cli.train import Layout
    from segprep.datasets import DATASETS
    from segprep.datasets.nuscenes import SPLITS_OF_VERSION
    from segprep.demo import FORMATS as DEMO_FORMATS
    from segprep.sam.export import ENCODERS
    from segprep.sam.model_dir import PROVIDERS, VARIANTS
    from segprep.synth import FORMATS as SYNTH_FORMATS
    from segprep.train.predict import LAYOUTS

    values = lambda enum: [e.value for e in enum]  # noqa: E731
    assert values(Format) == list(DATASETS) == list(SYNTH_FORMATS)
    assert values(DemoFormat) == list(DEMO_FORMATS)
    assert values(Provider) == ["auto", *PROVIDERS]
    assert values(Variant) == list(VARIANTS) and values(ModelType) == [e for e in ENCODERS if e != "tiny"]
    assert values(Layout) == list(LAYOUTS)
    assert set(values(Split)) == {s for splits in SPLITS_OF_VERSION.values() for s in splits}


def _seed_options():
    """(command, option) of every option of every command whose name says it is a seed."""
    import typer.main

    from segprep.cli.main import app

    def walk(group, path):
        for name, cmd in getattr(group, "commands", {}).items():
            yield from walk(cmd, (*path, name))
        for p in getattr(group, "params", []):
            if "seed" in p.name:
                yield " ".join(path), max(p.opts, key=len)

    return sorted(walk(typer.main.get_command(app), ()))


def test_seed_options_are_known():
    assert _seed_options() == [("calib", "--split-seed"), ("export-sam", "--seed"), ("synth", "--seed"),
                               ("train", "--seed"), ("train", "--split-seed")]


@pytest.mark.parametrize("command, option", _seed_options())
def test_a_negative_seed_is_a_usage_error(command, option):
    """numpy seeds non-negative integers only: every seed option refuses a negative one as bad usage (one line,
    exit 2), told before the options the command misses (before: a ValueError, exit 1, once train had written its
    run directory)."""
    r = run(*command.split(), option, -1)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    [line] = r.stderr.splitlines()
    assert line.startswith("error: ") and f"{command}: Invalid value for '{option}': " in line, line


def test_a_tiny_sam_seed_torch_cannot_take_is_a_usage_error():
    r = run("export-sam", "--tiny", "--variant", "sam", "--seed", 2**64)  # torch.manual_seed: below 2**64
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "export-sam: Invalid value for '--seed': " in r.stderr


def test_under_torchrun_ctrl_c_is_said_by_each_nodes_first_process(tmp_path):
    """Ctrl-C reaches every torchrun process of a node: the line is said by the node's first (LOCAL_RANK 0). Each
    process here trains alone (no process group: WORLD_SIZE is not set), as long as it takes to be interrupted."""
    import signal
    import time

    root, store = tmp_path / "nu", tmp_path / "s.zarr"
    assert run("synth", "--format", "nuscenes", "--scans", 2, "--image-scale", 0.1, "--out", root).returncode == 0
    assert run("calib", "--dataset", "nuscenes", "--root", root, "--store", store, "--labeled-fraction", 1,
               "--no-check-points").returncode == 0
    said = {}
    for local in ("0", "1"):
        out = tmp_path / f"run{local}"
        p = cli_process.start(["train", "--dataset", "nuscenes", "--root", root, "--store", store, "--out", out,
                               "--mode", "sup-only", "--width", 4, "--epochs", 10000, "--device", "cpu"],
                              env={**os.environ, "LOCAL_RANK": local})
        deadline = time.monotonic() + 120
        while not (out / "metrics.jsonl").exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # training: its first step is logged
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        said[local] = (p.returncode, err.splitlines())
    assert said == {"0": (130, ["error: interrupted; what is finished is kept: rerun with --resume to continue"]),
                    "1": (130, [])}, said


def test_under_torchrun_a_bad_option_is_said_by_each_nodes_first_process(tmp_path):
    """The options and --config are read before the processes connect: the first process of each node says what
    is wrong (a file one node lacks), the others exit 2 silently."""
    args = ["train", "--dataset", "nuscenes", "--root", tmp_path, "--store", tmp_path, "--out", tmp_path / "run",
            "--config", tmp_path / "missing.yaml"]
    said = {}
    for rank, local in (("0", "0"), ("2", "0"), ("3", "1")):
        p = cli_process.start(args, env={**os.environ, "RANK": rank, "LOCAL_RANK": local, "WORLD_SIZE": "4"})
        out, err = p.communicate(timeout=60)
        assert p.returncode == 2, err
        said[rank] = err.splitlines()
    assert said["0"] == said["2"] and said["3"] == [], said
    assert len(said["0"]) == 1 and said["0"][0].startswith(f"error: {tmp_path / 'missing.yaml'}: "), said


def test_an_unexpected_failure_whose_message_has_several_lines_is_one_line():
    """An error segprep did not foresee (OpenCV's assertions span lines), or one it tells with a library's message
    inside, is still one line."""
    from segprep.errors import failure_line

    line, code = failure_line(RuntimeError("OpenCV(5.1.0) loadsave.cpp:1313: error: (-215:Assertion failed)\n"
                                           "  !buf.empty() in function 'imdecode_'\n"))
    assert code == 1 and line == ("RuntimeError: OpenCV(5.1.0) loadsave.cpp:1313: error: (-215:Assertion failed) "
                                  "!buf.empty() in function 'imdecode_'")
    from segprep.errors import InputError

    line, code = failure_line(InputError("s.zarr", "cannot open the store (ValueError: line one\n  line two)"))
    assert code == 2 and line == "s.zarr: cannot open the store (ValueError: line one line two)"


def test_a_file_this_user_may_not_read_is_bad_input_and_a_failing_disk_is_not():
    import errno

    from segprep.errors import failure_line

    assert failure_line(PermissionError(errno.EACCES, "Permission denied", "s.zarr/views/K/c/0/0/0")) == (
        "s.zarr/views/K/c/0/0/0: Permission denied", 2)
    assert failure_line(OSError(errno.EIO, "Input/output error", "s.zarr/views/K/c/0/0/0")) == (
        "s.zarr/views/K/c/0/0/0: Input/output error", 1)
