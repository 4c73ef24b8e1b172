"""``python -m qpg_cli``: the same command line as ``qpg``."""

from .cli import main

main(prog_name="qpg")
