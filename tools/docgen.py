"""Provenance for generated docs: every measured table is headed by the command that wrote it,
the commit it ran at and the date (a doc is rebuilt by running its command again)."""

from __future__ import annotations

import datetime as _dt
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def commit() -> str:
    """The checkout's short commit, '+modified' when tracked files differ from it; 'unknown' outside git."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=10", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+modified" if dirty else "")


def command_line() -> str:
    argv = ["ultraslow", *sys.argv[1:]] if Path(sys.argv[0]).name in ("ultraslow", "cli.py", "__main__.py") \
        else sys.argv
    return " ".join(shlex.quote(a) for a in argv)


def header(title: str, command: str | None = None) -> str:
    """'# title' and the provenance line (command, commit, UTC date)."""
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d")
    return (f"# {title}\n\nWritten by `{command or command_line()}` at commit `{commit()}` on {date}. "
            "Run the command again to rebuild this page.\n")
