"""`python -m segprep` (and `torchrun -m segprep`) runs the command-line front end."""

from segprep.cli import entry_point

if __name__ == "__main__":
    entry_point()
