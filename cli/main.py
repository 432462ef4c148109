"""`segprep` entry point. Command modules register themselves on the shared Typer app.

Exit codes: 0 success, 1 failure (also an environment failure such as a full disk), 2 bad input or usage
(also an output location the user cannot write), 130 interrupted (Ctrl-C), 128 + signal: stopped by SIGTERM /
SIGUSR1 (`train` after its checkpoint, cli/train.py; the commands of STOPPED_AS_INTERRUPTED as by Ctrl-C).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
import traceback
import warnings

import typer
from typer.exceptions import TyperException

from segprep.cli import data  # noqa: F401  (registers synth, calib, inspect)
from segprep.cli import demo  # noqa: F401  (registers demo)
from segprep.cli import masks  # noqa: F401
from segprep.cli import sam  # noqa: F401  (registers export-sam)
from segprep.cli import rays  # noqa: F401  (registers rays, parallax)
from segprep.cli import train  # noqa: F401  (registers train, eval, predict)
from segprep.cli import viz  # noqa: F401  (registers viz masks|rays|render|bev|parallax|all)
from segprep.cli.app import app
from segprep.errors import (
    InputError, PeerFailure, ProcessLost, SegprepWarning, TrainingDiverged, failure_line, is_corrupt_chunk)
from segprep.interrupts import STOP_SIGNALS, StopRequest, Stopped, stops_raise

__all__ = ["app", "main"]


def main() -> None:
    """Console entry point: bad input is one line on stderr and exit code 2, never a traceback.

    Typer handles --help and --version. A usage error (click's, vendored by Typer), Ctrl-C (exit 130) and
    everything the library raises are turned into one line here.
    """
    # zarr reads through asyncio: a failed read leaves sibling coroutines that are collected unawaited,
    # and Python would print a RuntimeWarning after the error line (segprep itself has no coroutines)
    warnings.filterwarnings("ignore", message="coroutine .* was never awaited", category=RuntimeWarning)
    warnings.formatwarning = one_line_warnings(warnings.formatwarning)
    # OpenCV logs a warning of its own before segprep's error line for an undecodable image (read before cv2 is)
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    stoppable = command_of(sys.argv[1:]) in STOPPED_AS_INTERRUPTED
    stops = stops_raise() if stoppable else contextlib.nullcontext(StopRequest())
    try:
        with stops as stop:
            try:
                code = app(standalone_mode=False)
            finally:  # done, or failed: the exit code is the command's (set before `stops` ends: no default between)
                ignore_stops()
    except Stopped as e:  # a stop signal to a STOPPED_AS_INTERRUPTED command: as Ctrl-C, with the signal's exit code
        typer.echo(interrupted_line(sys.argv[1:], f"stopped by {e.name}"), err=True)
        _exit(128 + e.signal)
    except TyperException as e:  # bad options or arguments: one line, as for any other bad input
        if os.environ.get("LOCAL_RANK", "0") != "0":  # torchrun: every process of the node has the same options
            time.sleep(PEER_EXIT_DELAY_S)  # the node's first process says it, before torchrun ends the job
        elif type(e).__name__ != "NoArgsIsHelpError":  # `segprep` or `segprep viz` alone: the help is printed
            typer.echo(usage_error_line(e), err=True)
        _exit(e.exit_code)
    except typer.Abort:  # end of input at a prompt
        typer.echo("error: aborted", err=True)
        _exit(1)
    except PeerFailure as e:  # another process of a DDP run failed and prints its line; rank 0 says which
        if e.this_rank == 0:
            typer.echo(f"error: {e}", err=True)
        else:  # torchrun ends the job when the first process exits: leave the line's printer time to print it
            time.sleep(PEER_EXIT_DELAY_S)
        _exit(e.exit_code)
    except Exception as e:  # bad input (2), a diverged run, the environment failing (disk full), a bug (1)
        told = isinstance(e, (InputError, TrainingDiverged, ProcessLost)) or is_corrupt_chunk(e)
        bug = not told and not isinstance(e, OSError)
        if bug and stop.signal is not None:  # what the Stopped turned into (an import it cut short: TypeError)
            typer.echo(interrupted_line(sys.argv[1:], f"stopped by {stop.name}"), err=True)
            _exit(128 + stop.signal)
        if not told and os.environ.get("SEGPREP_DEBUG"):
            traceback.print_exc()
        line, code = failure_line(e, option_value(sys.argv[1:], "--store"))
        typer.echo(f"error: {line}" + (" (set SEGPREP_DEBUG=1 for a traceback)" if bug else ""), err=True)
        _exit(code)
    if code == INTERRUPTED:  # Typer's exit code for Ctrl-C, after which it prints nothing
        # Ctrl-C reaches every torchrun process of the node: the node's first says it
        if command_of(sys.argv[1:]) != "train" or os.environ.get("LOCAL_RANK", "0") == "0":
            typer.echo(interrupted_line(sys.argv[1:]), err=True)
        _exit(INTERRUPTED)
    sys.exit(code if isinstance(code, int) else 0)  # --help, --version: 0


INTERRUPTED = 130
PEER_EXIT_DELAY_S = 1.0
RESUMABLE = {"masks", "rays", "train"}  # finished views / the last epoch's checkpoint are kept: --resume continues
# a stop signal ends these as Ctrl-C does (their writes are atomic: synth's dataset, export-sam's model, a figure,
# a prediction file, built beside their path, are deleted, not left behind by the signal's default kill); train
# stops after its step
STOPPED_AS_INTERRUPTED = {"calib", "masks", "rays", "synth", "export-sam", "eval", "predict", "parallax", "viz"}


def option_value(argv: list[str], option: str) -> str | None:
    """The value given to `option` in `argv` (`--store S` or `--store=S`; the last one), or None."""
    value = None
    for i, a in enumerate(argv):
        if a == option and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(option + "="):
            value = a[len(option) + 1:]
    return value


def command_of(argv: list[str]) -> str:
    """The command named in `argv` (the first argument that is no option), or ""."""
    return next((a for a in argv if not a.startswith("-")), "")


def interrupted_line(argv: list[str], what: str = "interrupted") -> str:
    """The one line for Ctrl-C (or a stop signal, `what`): what the user can do next."""
    command = command_of(argv)
    if command in RESUMABLE:
        return f"error: {what}; what is finished is kept: rerun with --resume to continue"
    if command == "demo":
        again = "rerun it without --overwrite" if "--overwrite" in argv else "rerun the same command"
        return f"error: {what}; {again} to continue the demo"
    return f"error: {what}"


def one_line_warnings(format_warning):
    """warnings.formatwarning that prints segprep's own warnings as `warning: <message>` (others unchanged)."""
    def formatted(message, category, filename, lineno, line=None):
        if issubclass(category, SegprepWarning):
            return f"warning: {message}\n"
        return format_warning(message, category, filename, lineno, line)
    return formatted


def usage_error_line(e: TyperException) -> str:
    """`error: COMMAND: MESSAGE (see `COMMAND --help`)` on one line, instead of click's usage box."""
    ctx = getattr(e, "ctx", None)
    command = ctx.command_path if ctx is not None else "segprep"
    if command == "segprep":  # an option without its value is told in the top context: name its command
        command = " ".join(["segprep", *_command_words(sys.argv[1:])])
    if getattr(e, "possibilities", None) is not None and ctx is not None:  # NoSuchOption
        e.possibilities = close_options(e.option_name, ctx.command)
    return f"error: {command}: {' '.join(e.format_message().split())} (see `{command} --help`)"


def close_options(typo: str, command) -> list[str]:
    """The command's long options close to `typo`, compared without their leading dashes: with them, every
    option shares a `--` prefix and click suggests unrelated ones (`--foo`: "Possible options: --root")."""
    from difflib import get_close_matches

    options = {o.lstrip("-"): o for p in command.params for o in (*p.opts, *p.secondary_opts) if o.startswith("--")}
    return [options[m] for m in get_close_matches(typo.lstrip("-"), options)]


def _command_words(argv: list[str]) -> list[str]:
    """The leading words of `argv` that name a command and its subcommands (`viz bev`)."""
    import typer.main

    group, words = typer.main.get_command(app), []
    for word in argv:
        group = getattr(group, "commands", {}).get(word)
        if group is None:
            break
        words.append(word)
    return words


def ignore_stops() -> None:
    """From now on a stop signal finds the command done (SLURM's SIGTERM as a job ends): it is ignored, and the
    process exits with the command's code, instead of being killed during the interpreter's shutdown, exit 143
    without a line, which a scheduler takes for a failure and requeues. (An exit-at-once handler would not do:
    Python resets its own handlers to the default before it tears its modules down, which takes a second with
    torch loaded; an ignored signal stays ignored. A shutdown that hangs, on a thread stuck in I/O, then ends by the
    scheduler's SIGKILL.)"""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def _exit(code: int) -> None:
    """Exit after an error line, keeping it the only line. A zarr read that failed leaves coroutines pending
    on zarr's event loop; interpreter shutdown would print an "Exception ignored in" traceback or a "Task was
    destroyed" line for each. Everything segprep writes is closed by the time the error gets here (atomic
    writes, finally blocks, locks released with their files), so the shutdown is skipped. Child processes
    (DataLoader workers) would outlive a skipped shutdown by seconds, holding stderr open: stopped first."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed pipe
            stream.flush()
    mp = sys.modules.get("multiprocessing")
    if mp is not None:
        children = mp.active_children()
        for p in children:
            p.kill()  # DataLoader workers ignore SIGTERM (segprep.train.data); they hold nothing to flush
        for p in children:
            p.join(timeout=5)
    os._exit(code)
