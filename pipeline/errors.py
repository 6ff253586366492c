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
failed (:class:`StageError`); 128 + the signal's number when interrupted
(130 Ctrl-C, 129 SIGHUP, 143 SIGTERM: :func:`signals_as_interrupts`).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

__all__ = [
    "QC_FAILED_EXIT",
    "ConfigError",
    "ConfigProblem",
    "HeadmodelError",
    "InputError",
    "Interrupted",
    "PlanError",
    "StageError",
    "ToolkitError",
    "signals_as_interrupts",
]


#: the exit code of a run whose model was written but failed its checks (``model.json``'s ``qc``)
QC_FAILED_EXIT = 6


class HeadmodelError(Exception):
    """Base of every error headmodel raises on purpose."""

    exit_code: int = 1

    def user_message(self) -> str:
        """One paragraph for the user: what is wrong and what to do.

        Returns
        -------
        str
            The message the CLI prints (no traceback); here ``str(self)``.
        """
        return str(self)


@dataclass(frozen=True)
class ConfigProblem:
    """One problem in a run file: a dotted key path, what is wrong there, and where it was given.

    ``given_in`` names the command-line option (``--set KEY=VALUE``) that gave the key, when the
    problem is not in the file itself.
    """

    path: str
    message: str
    given_in: str | None = None

    def __str__(self) -> str:
        text = f"{self.path}: {self.message}" if self.path else self.message
        return f"{text} (given by {self.given_in})" if self.given_in else text


class ConfigError(HeadmodelError):
    """A run file (or a ``--set`` override) is invalid.

    All problems are collected and reported at once, each with its dotted path,
    e.g. ``stages.decimate.target_faces: must be > 0``; a problem in a ``--set``
    option names the option.

    Parameters
    ----------
    problems : iterable of ConfigProblem
        Every problem found, in the order they are reported.
    source : str or pathlib.Path, optional
        The run file the problems are in, named in the message.
    """

    exit_code = 2

    def __init__(self, problems: Iterable[ConfigProblem], source: str | Path | None = None):
        self.problems: tuple[ConfigProblem, ...] = tuple(problems)
        self.source = str(source) if source is not None else None
        super().__init__(self.user_message())

    def user_message(self) -> str:
        """The problems as one message.

        A headline names the run file and/or the command-line options; one indented line per problem
        follows, then what to do.

        Returns
        -------
        str
            The multi-line message.
        """
        n = len(self.problems)
        count = f"{n} problem{'s' if n != 1 else ''}"
        from_set = sum(1 for p in self.problems if p.given_in)
        if from_set and from_set == n:
            head = f"The command-line option{'s are' if from_set != 1 else ' is'} invalid: {count}."
        elif from_set:
            where = f" {self.source}" if self.source else ""
            head = f"The run file{where} and its command-line options are invalid: {count}."
        else:
            head = f"The run file is invalid{' in ' + self.source if self.source else ''}: {count}."
        lines = [head] + [f"  - {p}" for p in self.problems]
        lines.append("Fix these keys (see `headmodel schema` for every key) and run again.")
        return "\n".join(lines)


class InputError(HeadmodelError):
    """An input file or folder is missing, unreadable or not what it should be.

    Parameters
    ----------
    file : str or pathlib.Path or None
        Path of the offending file or folder (None when the problem is not one file's).
    problem : str
        What is wrong with it.
    fix : str
        What the user can do about it.
    """

    exit_code = 2

    def __init__(self, file: str | Path | None, problem: str, fix: str):
        self.file = str(file) if file is not None else None
        self.problem = problem
        self.fix = fix
        super().__init__(self.user_message())

    def user_message(self) -> str:
        """``Input error: <file>: <problem> <fix>``.

        Returns
        -------
        str
            The one-line message.
        """
        where = f"{self.file}: " if self.file else ""
        return f"Input error: {where}{self.problem} {self.fix}".strip()


class PlanError(HeadmodelError):
    """No route can build what the run asks for from the inputs given.

    ``table`` is the planner's human-readable table of what each route needs
    and lacks; it is part of the message.

    Parameters
    ----------
    summary : str
        One sentence: why planning failed.
    table : str, optional
        The planner's table of routes and what each lacks.
    """

    exit_code = 3

    def __init__(self, summary: str, table: str = ""):
        self.summary = summary
        self.table = table
        super().__init__(self.user_message())

    def user_message(self) -> str:
        """``Planning failed: <summary>``, followed by the table when there is one.

        Returns
        -------
        str
            The message.
        """
        msg = f"Planning failed: {self.summary}"
        if self.table:
            msg += "\n" + self.table
        return msg


class StageError(HeadmodelError):
    """A processing stage failed; wraps the cause and names stage and backend.

    Parameters
    ----------
    stage : str
        The stage's registered name (``decimate``).
    backend : str or None
        The backend that ran, when the stage has backends.
    cause : BaseException or str
        The exception the stage raised, or a description of the failure.
    """

    exit_code = 4

    def __init__(self, stage: str, backend: str | None, cause: BaseException | str):
        self.stage = stage
        self.backend = backend
        self.cause = cause
        super().__init__(self.user_message())

    def user_message(self) -> str:
        """``Stage '<stage>' (backend <backend>) failed: <cause>``.

        A :class:`HeadmodelError` cause contributes its own user message, another exception its type and text.

        Returns
        -------
        str
            The message.
        """
        via = f" (backend {self.backend})" if self.backend else ""
        cause = self.cause
        if isinstance(cause, HeadmodelError):
            text = cause.user_message()
        else:
            text = f"{type(cause).__name__}: {cause}" if isinstance(cause, BaseException) else cause
        return f"Stage '{self.stage}'{via} failed: {text}"


class ToolkitError(HeadmodelError):
    """VTK or ITK reported an error that the library itself only logged.

    Parameters
    ----------
    toolkit : str
        Which toolkit and operation (``VTK (read PLY)``).
    messages : sequence of str
        The error messages the toolkit reported, in order.
    """

    exit_code = 4

    def __init__(self, toolkit: str, messages: Sequence[str]):
        self.toolkit = toolkit
        self.messages = tuple(messages)
        super().__init__(self.user_message())

    def user_message(self) -> str:
        # the reader's or filter's own words first: VTK's pipeline adds a generic "returned failure"
        # after them, with a dump of its request
        """The toolkit's most specific message, and how many more the log holds.

        Source files, lines and object addresses are left out of the message.

        Returns
        -------
        str
            ``<toolkit> error: <first message> (+N more in the log)``.
        """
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


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the program is, as Ctrl-C raises :class:`KeyboardInterrupt`.

    So every ``finally`` and cleanup runs (a run's staging folder is removed) for all three alike.

    Parameters
    ----------
    signum : int
        The signal's number (``signal.SIGTERM``).
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: the signals that end a run like Ctrl-C (a terminal closed, ``timeout``, a scheduler's kill)
TERMINATING_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


def _raise_interrupted(signum: int, _frame: FrameType | None) -> None:
    raise Interrupted(signum)


def _default_in_child() -> None:
    """A forked child (a process pool's worker) gets the signals' default action back: its parent ends
    it with SIGTERM and waits, which our handler would turn into an exception it never handles."""
    for s in TERMINATING_SIGNALS:
        if signal.getsignal(s) is _raise_interrupted:
            signal.signal(s, signal.SIG_DFL)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_default_in_child)


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise :class:`Interrupted`; the handlers are restored after.

    Only the main thread can set handlers: elsewhere the block runs as it is.

    Yields
    ------
    None

    Examples
    --------
    >>> with signals_as_interrupts():  # doctest: +SKIP
    ...     run(config)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _raise_interrupted) for s in TERMINATING_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def interrupt_exit_code(exc: KeyboardInterrupt) -> int:
    """The exit code for an interruption: 128 + the signal's number (the shell's convention).

    Parameters
    ----------
    exc : KeyboardInterrupt
        Ctrl-C's :class:`KeyboardInterrupt` or an :class:`Interrupted` (which carries ``signum``).

    Returns
    -------
    int
        130 for Ctrl-C (SIGINT), 143 for SIGTERM, 129 for SIGHUP.

    Examples
    --------
    >>> interrupt_exit_code(KeyboardInterrupt())
    130
    """
    return 128 + int(getattr(exc, "signum", signal.SIGINT))
