"""Tables in Markdown, headed by where their figures come from, for ``docs/validation.md``.

Every table of measured figures in the docs is printed by the script that measures it (a benchmark
under ``tests/bench/``, ``headmodel regress --markdown``, the fuzz campaign), with one line above it
saying which command measured it, on what machine, on which day and at which commit: the only place
in the project where dates and commit hashes stand.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["markdown_table", "measured_on"]

ROOT = Path(__file__).resolve().parents[2]


def _commit() -> str:
    try:
        p = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                           timeout=10, check=False)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return p.stdout.strip() or "unknown"


def measured_on(command: str) -> str:
    """The line that heads a table: the command, the machine, the day and the commit.

    Parameters
    ----------
    command : the command line that measured the table (``python tests/bench/bench_ct.py``).

    Returns
    -------
    str
        e.g. ``Measured by `python tests/bench/bench_ct.py` on 2 cores (x86_64, Linux), YYYY-MM-DD,
        commit 1a5d64a.``

    Examples
    --------
    >>> measured_on("headmodel regress runs/regress").startswith("Measured by `headmodel regress")
    True
    """
    machine = f"{os.cpu_count()} cores ({platform.machine()}, {platform.system()})"
    return f"Measured by `{command}` on {machine}, {time.strftime('%Y-%m-%d')}, commit {_commit()}."


def _cell(v: Any, digits: int) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(
    header: Sequence[str], rows: Iterable[Sequence[Any]], *, command: str | None = None, digits: int = 3
) -> str:
    """A Markdown table (GitHub's pipe syntax), headed by :func:`measured_on` when ``command`` is given.

    Parameters
    ----------
    header : the column names.
    rows : one sequence of cells per row; floats are written with ``digits`` decimals, None as "–",
        booleans as yes / no.
    command : the command that measured the figures (the heading line), or None for none.
    digits : decimals of float cells.

    Returns
    -------
    str
        The table's lines, ending in a newline.

    Examples
    --------
    >>> print(markdown_table(("route", "mean mm"), [("ct", 0.21)]), end="")
    | route | mean mm |
    |---|---|
    | ct | 0.210 |
    """
    lines = [] if command is None else [measured_on(command), ""]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    lines += ["| " + " | ".join(_cell(v, digits) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"
