"""Measured figures as documents: a markdown file headed by the command that produced it, the
commit and the date, so that a figure in the docs always says where it came from."""

from __future__ import annotations

import shlex
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def commit() -> str:
    """The checkout's commit (short hash, ``+dirty`` with uncommitted changes), or ``unknown``."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + ("+dirty" if dirty else "")


def header(title: str, argv: list[str], sha: str | None = None, date: str | None = None) -> str:
    """``# title`` and one line: the command, the commit and the date (UTC)."""
    cmd = "ultraslow " + " ".join(shlex.quote(a) for a in argv)
    sha = sha if sha is not None else commit()
    date = date if date is not None else time.strftime("%Y-%m-%d", time.gmtime())
    return f"# {title}\n\nCommand: `{cmd}` · commit {sha} · {date}\n"


def write_doc(path: str | Path, title: str, argv: list[str], body: str) -> Path:
    """Write ``header(title, argv)`` and ``body`` to ``path`` (folders created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(header(title, argv) + "\n" + body.rstrip() + "\n")
    return p
