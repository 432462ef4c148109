"""Every `segprep` command line in README.md names a real command and only options it has.

README's commands for real data (checkpoints, nuScenes on disk, SLURM, torchrun across nodes) cannot
run here, so this test checks each one against the CLI's own command tree (values
are not checked and paths need not exist, but an unknown command or option fails). The synthetic
chain itself runs in CI (`segprep demo`, .ci/run) and in the other tests.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

from segprep.cli.main import app

README = Path(__file__).resolve().parents[1] / "README.md"
SHELL_OPS = {"&&", "||", ";", "|", "&", ">", ">>", "2>&1", "do", "done", "then", "fi"}


def shell_blocks(text: str) -> list[str]:
    """Bodies of the ```bash / ```sh fenced blocks, with line continuations joined."""
    blocks = re.findall(r"```(?:bash|sh|shell)\n(.*?)```", text, flags=re.S)
    return [b.replace("\\\n", " ") for b in blocks]


def segprep_invocations(block: str) -> list[list[str]]:
    """The argument lists of every `segprep ...` / `python -m segprep ...` / `torchrun ... -m segprep ...`."""
    out = []
    for line in block.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line or line.startswith("#"):
            continue
        line = re.sub(r"\$\{?(\w+)\}?", "X", line)  # shell variables: any value (not converted here)
        line = re.sub(r"\s(&&|\|\||;|&|\|)(\s|$)", r" \1 ", line)
        tokens = shlex.split(line)
        for i, tok in enumerate(tokens):
            if tok == "segprep" and (i == 0 or tokens[i - 1] in SHELL_OPS or tokens[i - 1] == "-m"
                                     or re.fullmatch(r"\w+=\S*", tokens[i - 1])):
                args = []
                for t in tokens[i + 1:]:
                    if t in SHELL_OPS:
                        break
                    args.append(t)
                out.append(args)
    return out


class UnknownCommandOrOption(Exception):
    pass


def check_args(args: list[str]) -> None:
    """Resolve the (sub)command and check every option name against it; raises UnknownCommandOrOption."""
    cmd = typer.main.get_command(app)  # Typer's (vendored) click command tree
    ctx = type(cmd).context_class(cmd, info_name="segprep")
    rest = list(args)
    while hasattr(cmd, "get_command") and rest and not rest[0].startswith("-"):
        sub = cmd.get_command(ctx, rest[0])
        if sub is None:
            raise UnknownCommandOrOption(f"no such command {rest[0]!r}")
        ctx = type(ctx)(sub, info_name=rest[0], parent=ctx)
        cmd, rest = sub, rest[1:]
    known = {o for p in cmd.get_params(ctx) for o in (*p.opts, *p.secondary_opts)}
    for tok in rest:
        name = tok.split("=", 1)[0]
        if re.fullmatch(r"--?[A-Za-z][\w-]*", name) and name not in known:
            raise UnknownCommandOrOption(f"{ctx.command_path}: no such option {name}")


INVOCATIONS = [args for block in shell_blocks(README.read_text()) for args in segprep_invocations(block)]


def test_readme_has_commands():
    names = {a[0] for a in INVOCATIONS if a}
    assert {"demo", "export-sam", "masks", "rays", "train", "eval", "predict", "calib"} <= names


@pytest.mark.parametrize("args", INVOCATIONS, ids=[" ".join(a)[:60] for a in INVOCATIONS])
def test_readme_command_parses(args):
    check_args(args)


def test_checker_catches_mistakes():
    check_args(["masks", "--dataset", "nuscenes", "--root", "R", "--store", "S", "--shard", "X/4", "--resume"])
    with pytest.raises(UnknownCommandOrOption):
        check_args(["masks", "--dataset", "nuscenes", "--no-such-option"])
    with pytest.raises(UnknownCommandOrOption):
        check_args(["no-such-command"])
    assert segprep_invocations("CUDA_VISIBLE_DEVICES=$g segprep masks --shard $g/4 --resume &\n") == [
        ["masks", "--shard", "X/4", "--resume"]]
    assert segprep_invocations("torchrun --nproc_per_node 8 -m segprep train --out r && segprep eval --run r") == [
        ["train", "--out", "r"], ["eval", "--run", "r"]]


def test_setup_commands_are_what_ci_runs():
    """README's set-up command 1 is the line CI extracts and runs (install + demo); command 2 is .ci/run."""
    text = README.read_text()
    setup = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    lines = setup.split("# 1. install", 1)[1].splitlines()
    first = next(ln for ln in lines if ln.startswith("python3 -m venv"))
    assert "pip install -e '.[dev,export,train]'" in first and "segprep demo" in first
    assert "bash .ci/run" in setup
    ci = (README.parent / ".ci" / "run").read_text()
    assert "/^# 1\\. install/" in ci and "python -m pytest" in ci
