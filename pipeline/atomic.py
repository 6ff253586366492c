"""Atomic file writes: a reader sees the old file or the new one, never half of one.

A file is written under a unique temporary name in its own folder (same file system, so the
rename is atomic on POSIX) and renamed over the destination only once complete; on any failure
the temporary file is removed and the destination is left as it was. Folders that a run stages
whole (``runner``'s staging folder, the cache's entries) are made atomic by renaming the folder;
this module is for the single files written outside such a folder (``run.json``, the report, a
batch's summary, run files, the schema).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pipeline.folders import file_mode


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` that replaces it when the block ends without error.

    For writers that take a file name (VTK, SimpleITK, ``csv`` on an opened file). The
    temporary name is hidden and ends with the destination's suffix (``.skin.<random>.tmp.vtp``),
    as writers that choose the format by suffix (SimpleITK) need. On an exception the temporary
    file is removed and ``path`` is left as it was; on success the file gets the umask's mode.

    Parameters
    ----------
    path : str or pathlib.Path
        The destination file; its folder must exist.

    Yields
    ------
    pathlib.Path
        The temporary file to write.

    Examples
    --------
    >>> with atomic_path(out / "skin.vtp") as tmp:  # doctest: +SKIP
    ...     writer.SetFileName(str(tmp)); writer.Write()
    """
    dest = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{dest.stem}.", suffix=f".tmp{dest.suffix}", dir=dest.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, file_mode())  # mkstemp's 0600 is for the unfinished file: the umask decides, as for any file
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text_atomic(path: str | Path, text: str, *, encoding: str = "utf-8", newline: str | None = None) -> Path:
    r"""Write ``text`` to ``path`` atomically (see the module docstring).

    Parameters
    ----------
    path : str or pathlib.Path
        The destination file.
    text : str
        The whole content.
    encoding : str, optional
        The text encoding (UTF-8 by default).
    newline : str or None, optional
        As :func:`open`'s: ``""`` for CSV text that already holds its line ends.

    Returns
    -------
    pathlib.Path
        ``path``.

    Examples
    --------
    >>> write_text_atomic(run_dir / "notes.txt", "done\n")  # doctest: +SKIP
    PosixPath('.../notes.txt')
    """
    dest = Path(path)
    with atomic_path(dest) as tmp, open(tmp, "w", encoding=encoding, newline=newline) as fh:
        fh.write(text)
    return dest


def write_json_atomic(path: str | Path, doc: Any, *, indent: int = 2) -> Path:
    """Write ``doc`` as JSON to ``path`` atomically.

    Parameters
    ----------
    path : str or pathlib.Path
        The destination file.
    doc : object
        A JSON-serialisable document; values JSON does not know (paths, dates) are written as ``str``.
    indent : int, optional
        Indentation of the JSON text.

    Returns
    -------
    pathlib.Path
        ``path``.
    """
    return write_text_atomic(path, json.dumps(doc, indent=indent, default=str))
