"""Folders headmodel writes whole: staged, owned, locked, replaced atomically.

A run folder (like a phantom folder or an estimate folder) is written into a hidden staging folder
beside its destination and renamed into place only once complete, so a reader sees the old folder or
the new one, never half of one. Four rules keep what a user owns safe:

- **Ownership.** A folder records what it holds when written, its *manifest*: every file's relative
  path, size and SHA-256 (:func:`manifest`). A later writer replaces the folder only while it holds
  exactly that (:func:`foreign_entries`); a file or folder the user added, or a file the user
  changed, makes the writer refuse, naming them.
- **One writer at a time.** :class:`FolderLock` takes an exclusive ``flock`` on a hidden lock file
  beside the destination; a second writer refuses at once, naming the process that holds it. The
  kernel drops the lock when its process ends, however it ends, so a lock is never stale.
- **No litter.** A staging folder's name carries the id of the process writing it
  (``.NAME.tmp-<pid>-<random>``); :func:`remove_stale_staging` removes those whose process has gone
  (killed with SIGKILL, a power cut), and leaves any other.
- **The umask.** Folders and files are made with the modes the user's umask gives (``mkdtemp`` and
  ``mkstemp`` make them private, 0700 and 0600, whatever the umask).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import hashlib
import os
import re
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

from pipeline.errors import InputError

__all__ = [
    "FolderLock",
    "file_mode",
    "file_sha256",
    "folder_mode",
    "foreign_entries",
    "is_staging_name",
    "make_staging",
    "manifest",
    "recorded_manifest",
    "remove_stale_staging",
    "replace_blockers",
    "replace_dir",
    "summarise_paths",
    "unwritable_error",
]

#: how many foreign paths a message lists before "and N more"
LISTED_PATHS = 8


# ------------------------------------------------------------------------------------- modes


def _umask() -> int:
    """The process's umask, read without changing it (Linux reports it in /proc; elsewhere it is
    set and restored at once)."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def folder_mode() -> int:
    """The mode a folder made by ``mkdir`` gets under the current umask.

    Returns
    -------
    int
        ``0o777 & ~umask`` (0755 under umask 022).
    """
    return 0o777 & ~_umask()


def file_mode() -> int:
    """The mode a file made by ``open(..., "w")`` gets under the current umask.

    Returns
    -------
    int
        ``0o666 & ~umask`` (0644 under umask 022).
    """
    return 0o666 & ~_umask()


# ---------------------------------------------------------------------------------- staging

_STAGING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)-[A-Za-z0-9_]+$")


def make_staging(dest: Path, kind: str = "tmp") -> Path:
    """A new, empty hidden folder beside ``dest`` (``.NAME.<kind>-<pid>-<random>``).

    The folder gets the mode the umask gives; its parent is made if missing.

    Parameters
    ----------
    dest : pathlib.Path
        The destination folder the staging folder is for.
    kind : {'tmp', 'old'}, optional
        ``tmp`` for a folder being written, ``old`` for a replaced folder on its way out.

    Returns
    -------
    pathlib.Path
        The staging folder.

    Raises
    ------
    OSError
        The parent cannot be made or written (see :func:`unwritable_error`).
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{dest.name}.{kind}-{os.getpid()}-", dir=dest.parent))
    os.chmod(staging, folder_mode())
    return staging


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    except OSError:
        return True
    return True


def is_staging_name(name: str) -> bool:
    """Whether ``name`` is a staging folder's (:func:`make_staging`).

    Parameters
    ----------
    name : str
        A file or folder name (not a path).

    Returns
    -------
    bool
        True for ``.NAME.tmp-<pid>-<random>`` and ``.NAME.old-<pid>-<random>``.

    Examples
    --------
    >>> is_staging_name(".ct.tmp-4242-ab3_x"), is_staging_name("ct")
    (True, False)
    """
    return _STAGING.match(name) is not None


def remove_stale_staging(parent: Path, name: str | None = None) -> list[str]:
    """Remove the staging folders in ``parent`` whose process has gone.

    Folders of a running process (or of this one), links, and entries named otherwise are left.

    Parameters
    ----------
    parent : pathlib.Path
        The folder to clean.
    name : str, optional
        Only the staging folders of this destination name; all of them when None.

    Returns
    -------
    list of str
        The names of the folders removed.
    """
    removed = []
    pattern = f".{glob_escape(name)}.*-*" if name is not None else ".*.*-*"
    with contextlib.suppress(OSError):
        for p in parent.glob(pattern):
            m = _STAGING.match(p.name)
            if m is None or (name is not None and m["name"] != name) or not p.is_dir() or p.is_symlink():
                continue
            pid = int(m["pid"])
            if pid == os.getpid() or _alive(pid):
                continue
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
    return removed


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters (``*``, ``?``, ``[``) escaped.

    Parameters
    ----------
    name : str
        A literal file name.

    Returns
    -------
    str
        A glob pattern that matches exactly ``name``.

    Examples
    --------
    >>> glob_escape("run[1]*")
    'run[[]1][*]'
    """
    return re.sub(r"([*?\[])", r"[\1]", name)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    if sys.platform != "linux":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return bool(rc == 0)


def replace_dir(staging: Path, dest: Path) -> None:
    """Move the complete folder ``staging`` to ``dest``, replacing it atomically where the kernel can swap two paths.

    The old content is removed after (where paths cannot be swapped, ``dest`` is renamed aside first, so
    there is a moment without it). The caller has checked that ``dest`` (if any) holds only what it may
    replace (:func:`foreign_entries`).

    Parameters
    ----------
    staging : pathlib.Path
        The complete new folder, on the same file system as ``dest``.
    dest : pathlib.Path
        The destination, absent or a folder to replace.
    """
    if not dest.exists():
        os.rename(staging, dest)
        return
    if _exchange(staging, dest):
        shutil.rmtree(staging)  # staging now holds the old folder
        return
    old = make_staging(dest, "old")
    os.rmdir(old)
    os.rename(dest, old)
    os.rename(staging, dest)
    shutil.rmtree(old, ignore_errors=True)


# --------------------------------------------------------------------------------- ownership


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, read in 4 MiB blocks.

    Parameters
    ----------
    path : pathlib.Path
        A regular file.

    Returns
    -------
    str
        The hex digest (64 characters).
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def manifest(folder: Path, exclude: Iterable[str] = ()) -> dict[str, dict[str, Any]]:
    """Every file under ``folder`` with its size and SHA-256, and every folder, but ``exclude``.

    Links are left out.

    Parameters
    ----------
    folder : pathlib.Path
        The folder to list.
    exclude : iterable of str, optional
        Relative POSIX paths to leave out (the record file that holds the manifest).

    Returns
    -------
    dict of str to dict
        Relative POSIX path (folders with a trailing ``/``) to ``{"bytes": int, "sha256": str}``
        (``{}`` for folders), sorted:
        ``{"model/": {}, "model/skin.vtp": {"bytes": 123456, "sha256": "ab12..."}, ...}``.
    """
    skip = set(exclude)
    out: dict[str, dict[str, Any]] = {}
    for f in sorted(folder.rglob("*")):
        rel = f.relative_to(folder).as_posix()
        if rel in skip or f.is_symlink():
            continue
        if f.is_dir():
            out[rel + "/"] = {}
        elif f.is_file():
            out[rel] = {"bytes": f.stat().st_size, "sha256": file_sha256(f)}
    return out


def foreign_entries(folder: Path, recorded: dict[str, dict[str, Any]], own: Iterable[str] = ()) -> list[str]:
    """What ``folder`` holds beyond its manifest ``recorded`` (:func:`manifest`).

    Foreign are files and folders it does not list (a folder listed, or holding a listed file, is the
    writer's; an unlisted folder is reported whole, not descended into), links, and listed files whose
    size or content changed (marked "(changed)").

    Parameters
    ----------
    folder : pathlib.Path
        The existing folder a writer wants to replace.
    recorded : dict
        Its manifest, as :func:`manifest` made it.
    own : iterable of str, optional
        Names that are the writer's without a record (the manifest's own file).

    Returns
    -------
    list of str
        The foreign entries' relative paths; empty when the folder may be replaced.
    """
    skip = set(own)
    folders = {rel.rstrip("/") for rel in recorded if rel.endswith("/")}
    folders |= {p.as_posix() for rel in recorded for p in Path(rel).parents if str(p) != "."}
    out = []
    for root, dirs, files in os.walk(folder):
        base = Path(root)
        keep = []
        for d in sorted(dirs):
            p = base / d
            rel = p.relative_to(folder).as_posix()
            if p.is_symlink() or rel not in folders:
                out.append(rel + "/")  # not descended into: the whole folder is the user's
            else:
                keep.append(d)
        dirs[:] = keep
        for name in sorted(files):
            p = base / name
            rel = p.relative_to(folder).as_posix()
            if rel in skip:
                continue
            rec = recorded.get(rel)
            if rec is None or p.is_symlink():
                out.append(rel)
            elif p.stat().st_size != rec.get("bytes") or file_sha256(p) != rec.get("sha256"):
                out.append(f"{rel} (changed)")
    return out


def recorded_manifest(folder: Path, record: str) -> dict[str, dict[str, Any]] | None:
    """The manifest (``files``) in the folder's JSON record ``record``.

    Parameters
    ----------
    folder : pathlib.Path
        A folder headmodel wrote (a run, phantom or estimate folder).
    record : str
        The name of its record file (``run.json``, ``phantom.json``, ``estimate.json``).

    Returns
    -------
    dict or None
        The ``files`` mapping; None when there is no such record, it is not valid JSON or it lists no
        files.
    """
    import json

    try:
        doc = json.loads((folder / record).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    files = doc.get("files") if isinstance(doc, dict) else None
    return files if isinstance(files, dict) else None


def replace_blockers(folder: Path, record: str) -> list[str] | None:
    """What stops a writer from replacing ``folder``, whose record of itself is the JSON file ``record``.

    Parameters
    ----------
    folder : pathlib.Path
        The destination folder.
    record : str
        The name of its record file, which holds its manifest (``run.json``).

    Returns
    -------
    list of str or None
        None when it may be replaced (absent, empty, or holding exactly what its manifest lists); an
        empty list when it holds something but no manifest (not such a folder at all); else its foreign
        entries (:func:`foreign_entries`).
    """
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return None
    recorded = recorded_manifest(folder, record) if folder.is_dir() else None
    if recorded is None:
        return []
    return foreign_entries(folder, recorded, own=(record,)) or None


def summarise_paths(paths: list[str], limit: int = LISTED_PATHS) -> str:
    """``a, b, c and 4 more`` for a message.

    Parameters
    ----------
    paths : list of str
        The paths to list.
    limit : int, optional
        How many are named before "and N more".

    Returns
    -------
    str
        The comma-separated list.

    Examples
    --------
    >>> summarise_paths(["a", "b", "c", "d"], limit=2)
    'a, b and 2 more'
    """
    head = ", ".join(paths[:limit])
    return head + (f" and {len(paths) - limit} more" if len(paths) > limit else "")


# ------------------------------------------------------------------------------------ errors


def unwritable_error(path: Path, exc: OSError, what: str = "the output folder") -> InputError:
    """The clear error for a folder headmodel cannot make or write: which path, why, what to do.

    Parameters
    ----------
    path : pathlib.Path
        The folder that was to be made or written.
    exc : OSError
        The error the attempt raised; its ``errno`` picks the message (a file in the way, a read-only
        file system, permission denied, a name too long, a full disk).
    what : str, optional
        What the folder is, for the message.

    Returns
    -------
    InputError
        The error to raise (it is returned, not raised).
    """
    where = Path(exc.filename) if getattr(exc, "filename", None) else path
    if exc.errno in (errno.ENOTDIR, errno.EEXIST) or _file_on_the_way(path):
        blocker = _file_on_the_way(path) or where
        problem = f"{what} cannot be made: {blocker} is a file, not a folder."
    elif exc.errno == errno.EROFS:
        problem = f"{what} cannot be written: {where} is on a read-only file system."
    elif exc.errno in (errno.EACCES, errno.EPERM):
        problem = f"{what} cannot be written: permission denied in {where}."
    elif exc.errno == errno.ENAMETOOLONG:
        problem = f"{what} cannot be made: a name in its path is longer than the file system allows."
    elif exc.errno == errno.ENOSPC:
        problem = f"{what} cannot be written: the disk holding {where} is full."
    else:
        problem = f"{what} cannot be written: {exc.strerror or exc} ({where})."
    return InputError(path, problem, "Choose a folder you can write to (e.g. --set output=runs/new).")


def _file_on_the_way(path: Path) -> Path | None:
    """The first ancestor of ``path`` (or itself) that exists and is not a folder."""
    for p in [path, *path.parents][::-1]:
        try:
            if p.exists() and not p.is_dir():
                return p
        except OSError:  # a name too long: nothing below it exists
            return None
    return None


# -------------------------------------------------------------------------------------- lock


class FolderLock:
    """An exclusive lock on a destination folder, held for a ``with`` block.

    The lock is an ``flock`` on ``.NAME.lock`` beside the folder, which holds who took it; the file
    is removed on release. Where ``fcntl`` is missing (Windows) the block runs unlocked.

    Parameters
    ----------
    dest : pathlib.Path
        The destination folder to lock (it need not exist; its parent is made).
    what : str, optional
        What the folder is, for the messages.

    Raises
    ------
    InputError
        Another process holds the lock (named, with when it took it), the lock file
        cannot be made (see :func:`unwritable_error`), or other runs keep replacing the lock file.

    Examples
    --------
    >>> with FolderLock(Path("runs/ct")):  # doctest: +SKIP
    ...     ...  # check, stage and replace runs/ct
    """

    def __init__(self, dest: Path, what: str = "the output folder") -> None:
        self.dest = dest
        self.what = what
        self.path = dest.parent / f".{dest.name}.lock"
        self._fd: int | None = None

    def __enter__(self) -> FolderLock:
        try:
            import fcntl
        except ImportError:
            return self
        for _attempt in range(5):
            try:
                self.dest.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, file_mode())
            except OSError as exc:  # named by the folder, not by our lock file in it
                at = OSError(exc.errno, exc.strerror, str(self.path.parent))
                raise unwritable_error(self.dest, at, self.what) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 200).decode("utf-8", "replace").strip() or "another process"
                os.close(fd)
                raise InputError(
                    self.dest,
                    f"another headmodel run is writing {self.what} now ({holder}).",
                    "Wait for it to finish, or choose another output (e.g. --set output=runs/new).",
                ) from None
            # the holder before us may have removed the file after we opened it: lock the file that is there
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except OSError:
                same = False
            if same:
                started = time.strftime("%H:%M:%S", time.localtime())
                os.ftruncate(fd, 0)
                os.write(fd, f"process {os.getpid()} on {socket.gethostname()}, since {started}".encode())
                self._fd = fd
                return self
            os.close(fd)
        raise InputError(self.dest, f"{self.what} is being locked and unlocked by other runs.", "Run again.")

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still holding it: a waiting run then locks a new file
        os.close(self._fd)
        self._fd = None
