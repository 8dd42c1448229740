"""Running ``echoguide`` in the test's own process, for the command-line tests."""

from __future__ import annotations

from pathlib import Path

from echoguide.cli import main


def run_main(argv, capsys) -> tuple[int, str, str]:
    """``main(argv)`` in this process: (exit status, stdout, stderr), argparse's SystemExit included."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def listing(folder: Path) -> list[str]:
    """Every path under ``folder``, relative and sorted (what a command left behind)."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
