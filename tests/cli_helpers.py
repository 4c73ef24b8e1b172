"""The command line in-process, and the check of its one-line errors (not a test module)."""

from __future__ import annotations

from click.testing import CliRunner

from qpg_cli.cli import main


def invoke(*args: object):
    """Run ``qpg ARGS...`` in this process (arguments turned into text)."""
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_error_line(result, *expected: str) -> str:
    """Exit code 2 and exactly one line, ``error: ...``, holding every expected text."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]
