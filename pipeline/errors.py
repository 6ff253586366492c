"""The error hierarchy and its user-facing messages.

Every error the pipeline raises on purpose derives from :class:`HeadmodelError`
and knows how to say, in one paragraph, what went wrong and what to do. The CLI
prints that paragraph (no traceback) and exits with :attr:`exit_code`; the
traceback goes to the run's log.

Exit codes
----------
0 success; 1 an unexpected internal error (a bug: please report it with the
log); 2 a bad run file or bad input (:class:`ConfigError`, :class:`InputError`);
3 not enough input for any route (:class:`PlanError`); 4 a processing stage
failed (:class:`StageError`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "ConfigError",
    "ConfigProblem",
    "HeadmodelError",
    "InputError",
    "PlanError",
    "StageError",
    "ToolkitError",
]


class HeadmodelError(Exception):
    """Base of every error headmodel raises on purpose."""

    exit_code: int = 1

    def user_message(self) -> str:
        """One paragraph for the user: what is wrong and what to do."""
        return str(self)


@dataclass(frozen=True)
class ConfigProblem:
    """One problem in a run file: a dotted key path and what is wrong there."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class ConfigError(HeadmodelError):
    """A run file (or a ``--set`` override) is invalid.

    All problems are collected and reported at once, each with its dotted path,
    e.g. ``stages.decimate.target_faces: must be > 0``.
    """

    exit_code = 2

    def __init__(self, problems: Iterable[ConfigProblem], source: str | Path | None = None):
        self.problems: tuple[ConfigProblem, ...] = tuple(problems)
        self.source = str(source) if source is not None else None
        super().__init__(self.user_message())

    def user_message(self) -> str:
        where = f" in {self.source}" if self.source else ""
        n = len(self.problems)
        head = f"The run file is invalid{where}: {n} problem{'s' if n != 1 else ''}."
        lines = [head] + [f"  - {p}" for p in self.problems]
        lines.append("Fix these keys (see `headmodel schema` for every key) and run again.")
        return "\n".join(lines)


class InputError(HeadmodelError):
    """An input file or folder is missing, unreadable or not what it should be.

    Parameters
    ----------
    file : path of the offending file or folder.
    problem : what is wrong with it.
    fix : what the user can do about it.
    """

    exit_code = 2

    def __init__(self, file: str | Path | None, problem: str, fix: str):
        self.file = str(file) if file is not None else None
        self.problem = problem
        self.fix = fix
        super().__init__(self.user_message())

    def user_message(self) -> str:
        where = f"{self.file}: " if self.file else ""
        return f"Input error: {where}{self.problem} {self.fix}".strip()


class PlanError(HeadmodelError):
    """No route can build what the run asks for from the inputs given.

    ``table`` is the planner's human-readable table of what each route needs
    and lacks; it is part of the message.
    """

    exit_code = 3

    def __init__(self, summary: str, table: str = ""):
        self.summary = summary
        self.table = table
        super().__init__(self.user_message())

    def user_message(self) -> str:
        msg = f"Planning failed: {self.summary}"
        if self.table:
            msg += "\n" + self.table
        return msg


class StageError(HeadmodelError):
    """A processing stage failed; wraps the cause and names stage and backend."""

    exit_code = 4

    def __init__(self, stage: str, backend: str | None, cause: BaseException | str):
        self.stage = stage
        self.backend = backend
        self.cause = cause
        super().__init__(self.user_message())

    def user_message(self) -> str:
        via = f" (backend {self.backend})" if self.backend else ""
        cause = self.cause
        if isinstance(cause, HeadmodelError):
            text = cause.user_message()
        else:
            text = f"{type(cause).__name__}: {cause}" if isinstance(cause, BaseException) else cause
        return f"Stage '{self.stage}'{via} failed: {text}"


class ToolkitError(HeadmodelError):
    """VTK or ITK reported an error that the library itself only logged."""

    exit_code = 4

    def __init__(self, toolkit: str, messages: Sequence[str]):
        self.toolkit = toolkit
        self.messages = tuple(messages)
        super().__init__(self.user_message())

    def user_message(self) -> str:
        # the reader's or filter's own words first: VTK's pipeline adds a generic "returned failure"
        # after them, with a dump of its request
        tidy = sorted((_tidy_toolkit_message(m) for m in self.messages), key=lambda m: m.endswith(_GENERIC_FAILURE))
        first = tidy[0] if tidy else "unknown error"
        more = f" (+{len(tidy) - 1} more in the log)" if len(tidy) > 1 else ""
        return f"{self.toolkit} error: {first}{more}"


_GENERIC_FAILURE = "returned failure"
# "ERROR: In vtkPLYReader.cxx, line 216 vtkPLYReader (0x5594b9336c70): Cannot read geometry"
_TOOLKIT_PREFIX = re.compile(r"^(?:ERROR|Warning|WARNING):\s+In\s+\S+,\s+line\s+\d+\s+")
_POINTER = re.compile(r"\s*\(0x[0-9a-fA-F]+\)")


def _tidy_toolkit_message(message: str) -> str:
    """A toolkit message without its source file, line and object addresses (which say nothing to a
    user and differ between runs); VTK's generic pipeline failure without its request dump."""
    text = _POINTER.sub("", _TOOLKIT_PREFIX.sub("", message.strip()))
    head, dump, _ = text.partition(f"{_GENERIC_FAILURE} for request")
    return head + _GENERIC_FAILURE if dump else text
