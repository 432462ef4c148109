"""The `segprep` command-line front end (Typer). Installed as `segprep.cli`."""

import sys


def entry_point() -> None:
    """The console entry point. The front end is imported in here, so that Ctrl-C while Python is still
    loading it (the first ~0.1 s) is one line and exit 130 too, not an import traceback."""
    try:
        from segprep.cli.main import main as run
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted\n")
        raise SystemExit(130) from None
    run()
