"""No patient identifier in what a run writes: the inputs' and output's paths are withheld.

The DICOM reader already keeps only what the pipeline needs (no names, IDs or
dates), but clinics name folders after patients (``/data/DOE_JOHN_0042/CT``),
so a path is an identifier too. Everything a run writes about itself —
``run.json``, ``log.txt``, ``report.html``, a cohort's ``summary.csv`` /
``summary.json`` — goes through a :class:`Redactor`, which replaces each
input's path with ``<inputs.NAME>`` and the run folder's with ``<output>``
(files inside them keep their relative part: ``<inputs.ct>/IM0005.dcm``).
Provenance does not need the paths: ``run.json`` records each input's content
hash and file count, which identify the data without naming anyone.

A cohort's subject ids name run folders and summary rows, and a folder pattern takes them from
folder names: :func:`patient_identifier_in` tells whether an id holds the patient's name or ID
from its DICOM header (the batch then refuses it; ``pattern.ids: hashed`` gives pseudonyms).

Messages on the console are not redacted: the user who typed the paths sees
them in the errors that name the file to fix. ``record_paths: true`` in the
run file keeps the paths in ``run.json`` and ``log.txt`` (for anonymised
research data); the report, the document most often passed on, never shows them.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["Redactor", "config_paths", "patient_identifier_in"]


class Redactor:
    """Replace known paths in text, JSON-like documents and log records.

    Parameters
    ----------
    paths : iterable of (path, placeholder)
        Each path (absolute; its resolved form is added) is replaced by its
        placeholder wherever it appears; longer paths first, so a file inside
        an input keeps its relative part.
    """

    def __init__(self, paths: Iterable[tuple[Path | str, str]] = ()) -> None:
        pairs: dict[str, str] = {}
        names: dict[str, str] = {}
        for p, placeholder in paths:
            if _is_file_name(str(p)):  # a bare file name: replaced where it stands as a word of its own
                names.setdefault(str(p), placeholder)
                continue
            for form in {str(p), str(Path(p).expanduser().resolve())}:
                # only absolute forms: a relative "ct" would match ordinary words
                if Path(form).is_absolute() and form != Path(form).anchor:
                    pairs.setdefault(form, placeholder)
        self._pairs = sorted(pairs.items(), key=lambda kv: -len(kv[0]))
        self._names = [
            (re.compile(rf"(?<![\w.\-]){re.escape(n)}(?![\w.\-])"), ph)
            for n, ph in sorted(names.items(), key=lambda kv: -len(kv[0]))
        ]

    def __bool__(self) -> bool:
        return bool(self._pairs or self._names)

    def __call__(self, value: Any) -> str:
        """``str(value)`` redacted (``None``: the empty string)."""
        return self.text("" if value is None else str(value))

    def text(self, s: str) -> str:
        """``s`` with every known path replaced by its placeholder.

        Parameters
        ----------
        s : str
            Any text (a log line, a message).

        Returns
        -------
        str
            The redacted text.
        """
        for form, placeholder in self._pairs:
            if form in s:
                s = s.replace(form, placeholder)
        for pattern, placeholder in self._names:
            s = pattern.sub(placeholder, s)
        return s

    def doc(self, obj: Any) -> Any:
        """A copy of a JSON-like document (dicts, lists, strings) with every string redacted.

        Parameters
        ----------
        obj : object
            A dict, list, tuple, str or :class:`~pathlib.Path` (nested); dict keys that are strings are
            redacted too, other leaves are kept.

        Returns
        -------
        object
            The redacted copy (tuples become lists, paths strings).
        """
        if isinstance(obj, str):
            return self.text(obj)
        if isinstance(obj, dict):
            return {self.text(k) if isinstance(k, str) else k: self.doc(v) for k, v in obj.items()}
        if isinstance(obj, list | tuple):
            return [self.doc(v) for v in obj]
        if isinstance(obj, Path):
            return self.text(str(obj))
        return obj

    def formatter(self, fmt: str) -> logging.Formatter:
        """A log formatter whose lines (message and traceback) are redacted.

        A formatter, not a filter: a filter would change the record for the console's handler too.

        Parameters
        ----------
        fmt : str
            The :class:`logging.Formatter` format string.

        Returns
        -------
        logging.Formatter
            The redacting formatter.
        """
        red = self

        class _Formatter(logging.Formatter):
            def format(self, record: logging.LogRecord) -> str:
                return red.text(super().format(record))

        return _Formatter(fmt)


def _string_leaves(obj: Any, prefix: str) -> Iterable[tuple[str, str]]:
    """(dotted key, value) of every string in a nested dict/list."""
    if isinstance(obj, str):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _string_leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from _string_leaves(v, f"{prefix}[{i}]")


def config_paths(config_doc: dict[str, Any]) -> list[tuple[str, str]]:
    """(path, placeholder) of a run configuration's input paths, simulation files and run folder.

    ``config_doc`` is the configuration's JSON form (``config.model_dump(mode="json")``, or
    ``run.json``'s ``config``); placeholders are the keys: ``<inputs.ct>``,
    ``<inputs.photos.frontal>``, ``<simulate.estimate.targets>``, ``<output>``, ``<cache.dir>``.
    An input file's own name is listed too (files are named after patients as folders are), and
    simulation strings only when they hold a path separator.

    Parameters
    ----------
    config_doc : dict
        The configuration as JSON-ready data.

    Returns
    -------
    list of tuple of (str, str)
        The pairs a :class:`Redactor` takes.

    Examples
    --------
    >>> config_paths({"inputs": {"ct": "/data/DOE_JOHN/CT"}, "output": "/runs/r1"})
    [('/data/DOE_JOHN/CT', '<inputs.ct>'), ('/runs/r1', '<output>')]
    """
    out = [(v, f"<{k}>") for k, v in _string_leaves(config_doc.get("inputs") or {}, "inputs")]
    # an input file's own name too (files are named after patients as folders are: DOE_JOHN_lateral.png)
    out += [(Path(v).name, f"<{k}>") for k, v in _string_leaves(config_doc.get("inputs") or {}, "inputs")
            if _is_file_name(Path(v).name)]  # fmt: skip
    sim = _string_leaves(config_doc.get("simulate") or {}, "simulate")
    out += [(v, f"<{k}>") for k, v in sim if "/" in v or os.sep in v]
    if isinstance(config_doc.get("output"), str):
        out.append((config_doc["output"], "<output>"))
    cache_dir = (config_doc.get("cache") or {}).get("dir")
    if isinstance(cache_dir, str):  # a cache kept beside a patient's data names them as its folder does
        out.append((cache_dir, "<cache.dir>"))
    return out


_TOKEN = re.compile(r"[^A-Z0-9]+")


def _is_file_name(text: str) -> bool:
    """A bare file name with a suffix (``lateral.png``), not a path nor a plain word."""
    return "/" not in text and os.sep not in text and bool(Path(text).suffix) and len(text) >= 5


def patient_identifier_in(label: str, dicom_folder: Path, max_files: int = 20) -> str | None:
    """Whether ``label`` (a subject id) holds the patient's name or ID from a DICOM header in the folder.

    Matching ignores case and separators: a name component (family, given, middle; 3 letters or more)
    or the patient ID (3 characters or more) equal to one of the label's words, or, from 4 (name) /
    5 (ID) characters on, anywhere inside it ("JohnDoe0042"). The first file whose header carries a
    name or ID decides. The values are not returned: they must not reach a message.

    Parameters
    ----------
    label : str
        The subject id.
    dicom_folder : pathlib.Path
        The subject's DICOM folder (not a folder: None).
    max_files : int, optional
        How many files to try, at most, for a header with a name or ID.

    Returns
    -------
    {'name', 'ID'} or None
        What the label holds, or None (also when no header there carries a name or ID).
    """
    import pydicom

    from pipeline.data import InputPath

    folder = Path(dicom_folder)
    if not folder.is_dir():
        return None
    words = [w for w in _TOKEN.split(label.upper()) if w]
    joined = "".join(words)
    tried = 0
    for f in InputPath(folder, "ct").files():
        if tried >= max_files:
            break
        tried += 1
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True, specific_tags=["PatientName", "PatientID"])
        except Exception:  # not DICOM, truncated: the reader reports those; here only the names matter
            continue
        name, pid = str(ds.get("PatientName", "") or ""), str(ds.get("PatientID", "") or "")
        if not name and not pid:
            continue
        parts = [w for w in _TOKEN.split(name.upper()) if len(w) >= 3]
        if any(w in words or (len(w) >= 4 and w in joined) for w in parts):
            return "name"
        key = "".join(_TOKEN.split(pid.upper()))
        if len(key) >= 3 and (key in words or (len(key) >= 5 and key in joined)):
            return "ID"
        return None
    return None
