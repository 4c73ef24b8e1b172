"""Command line: a thin layer over the Python API (filled in as stages land)."""

from __future__ import annotations

import click

from . import __version__


@click.group()
@click.version_option(__version__, prog_name="qpg")
def main() -> None:
    """qpg: speech-driven gestures by quantized, phase-guided motion matching."""
