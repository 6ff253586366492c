"""The content-addressed stage cache: stage results stored by key under ``root/<stage>/<key>/``.

What makes it safe to share and to clear
----------------------------------------
- **It marks its own root.** A cache folder carries ``CACHEDIR.TAG`` (the Cache Directory Tagging
  convention, which backup tools also honour), written when the cache is made in a new or empty
  folder. A folder without it is never used as a cache (a warning; the run goes on uncached) and
  never cleared: ``HEADMODEL_CACHE`` or ``--dir`` mistyped onto a folder of patient files deletes
  nothing.
- **Entries are complete or absent.** An entry is written into a hidden temporary folder and renamed
  into place, so a crash never leaves a half entry that looks complete; the temporary folder's name
  carries its process id, and one whose process has gone is removed by the next store.
- **Every read is verified.** An entry's ``meta.json`` records the SHA-256 of each of its files when
  it is written; a lookup re-hashes them. A changed, truncated or missing file is a warning naming
  the stage; the entry is dropped and the stage recomputed, so a damaged cache can cost time but
  never serve a wrong result.
- **An unwritable cache is not an error.** A cache folder that cannot be made or written (a
  read-only mount) is a warning and the run goes on without it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
from pathlib import Path
from typing import Any

from pipeline.artifacts import load_artifact, save_artifact
from pipeline.atomic import write_text_atomic
from pipeline.errors import InputError
from pipeline.folders import file_sha256, is_staging_name, make_staging, remove_stale_staging

__all__ = ["CACHE_TAG", "StageCache", "default_cache_dir"]

log = logging.getLogger("headmodel.cache")

#: the marker file of a cache root (https://bford.info/cachedir/): its first line is the signature
CACHE_TAG = "CACHEDIR.TAG"
_TAG_TEXT = (
    "Signature: 8a477f597d28d172789f06886806bc55\n"
    "# This folder is a headmodel stage cache: results it can recompute at any time.\n"
    "# `headmodel cache clear --dir <this folder>` empties it.\n"
)
_SIGNATURE = _TAG_TEXT.splitlines()[0]
#: an entry's folder name: the hex digest of its key (``pipeline.data.hash_json``)
_KEY = re.compile(r"^[0-9a-f]{16,128}$")


def default_cache_dir() -> Path:
    """The default stage cache folder.

    ``$HEADMODEL_CACHE``, else ``$XDG_CACHE_HOME/headmodel/stages``, else ``~/.cache/headmodel/stages``
    (a folder of its own: ``~/.cache/headmodel`` also holds downloaded test data).

    Returns
    -------
    pathlib.Path
        The folder (``~`` expanded in ``$HEADMODEL_CACHE``); it need not exist.
    """
    env = os.environ.get("HEADMODEL_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "headmodel" / "stages"


class StageCache:
    """Stage results stored by key under ``root/<stage>/<key>/`` (see the module docstring).

    Parameters
    ----------
    root : pathlib.Path, optional
        The cache folder; default :func:`default_cache_dir`.
    enabled : bool, optional
        False: every lookup misses and nothing is stored.

    Examples
    --------
    >>> cache = StageCache(Path("~/.cache/headmodel/stages").expanduser())  # doctest: +SKIP
    >>> cache.open()  # marks a new folder; warns and disables itself on any other  # doctest: +SKIP
    >>> meta = cache.lookup("decimate", key)  # doctest: +SKIP
    >>> surfaces = cache.load("decimate", key, "surfaces") if meta else None  # doctest: +SKIP
    """

    def __init__(self, root: Path | None = None, enabled: bool = True):
        self.root = Path(root) if root is not None else default_cache_dir()
        self.enabled = enabled
        #: why the cache is off for this run (a warning the runner records), or None
        self.disabled_because: str | None = None
        self._damaged: list[str] = []

    # ------------------------------------------------------------------------------ the root

    def is_marked(self) -> bool:
        """Whether :attr:`root` carries the cache's marker file.

        Returns
        -------
        bool
            True when ``CACHEDIR.TAG`` exists and starts with the tagging convention's signature.
        """
        try:
            return (self.root / CACHE_TAG).read_text(encoding="utf-8", errors="replace").startswith(_SIGNATURE)
        except OSError:
            return False

    def _looks_like_entries(self) -> bool:
        """An unmarked folder holding nothing but ``<stage>/<key>/`` entries: a cache made before caches
        were marked, adopted by marking it."""
        try:
            stages = list(self.root.iterdir())
            keys = [k for s in stages for k in s.iterdir()] if all(s.is_dir() for s in stages) else []
        except OSError:
            return False
        return bool(keys) and all(
            k.is_dir() and (k.name.startswith(".tmp-") or (_KEY.match(k.name) and (k / "meta.json").is_file()))
            for k in keys
        )

    def open(self) -> None:
        """Make the cache usable for a run, or switch it off for this run with a warning.

        A new or empty folder (or one of bare ``<stage>/<key>/`` entries) is marked, and the marked
        folder is probed for writing. A file, a foreign non-empty folder or an unwritable one sets
        :attr:`enabled` to False and :attr:`disabled_because` to the warning (never an error: the cache
        only saves time).
        """
        if not self.enabled:
            return
        why = None
        try:
            if self.root.exists() and not self.root.is_dir():
                why = "it is a file, not a folder"
            elif not self.is_marked():
                empty = not self.root.exists() or not any(self.root.iterdir())
                if not (empty or self._looks_like_entries()):
                    why = (
                        f"it is not empty and is not a headmodel cache (no {CACHE_TAG}); headmodel keeps its "
                        "cache only in a folder of its own"
                    )
                else:
                    self.root.mkdir(parents=True, exist_ok=True)
                    write_text_atomic(self.root / CACHE_TAG, _TAG_TEXT)  # never half a marker
            if why is None:  # marked: can we write in it?
                probe = make_staging(self.root / "probe")
                probe.rmdir()
        except OSError as exc:
            why = f"it cannot be written ({exc.strerror or exc})"
        if why is not None:
            self.enabled = False
            self.disabled_because = (
                f"the stage cache {self.root} is not used: {why}. The run goes on without it (every stage "
                "computed); set cache.dir or HEADMODEL_CACHE to a new or empty folder to cache results."
            )
            log.warning("%s", self.disabled_because)

    # ---------------------------------------------------------------------------- entries

    def _dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def lookup(self, stage: str, key: str) -> dict[str, Any] | None:
        """The entry's meta (its outputs' hashes, warnings, summary), after verifying its files.

        Every file the entry's ``meta.json`` lists is re-hashed; a damaged entry (unreadable meta, no
        checksums, a file missing, unreadable or changed) is dropped, with a warning naming the stage and
        the file, so that the stage runs again.

        Parameters
        ----------
        stage : str
            The stage's name.
        key : str
            The entry's key, the hex digest of the stage's inputs, parameters and version.

        Returns
        -------
        dict or None
            The meta as stored (with ``checksums``, and ``files`` for a sink's files); None when the cache
            is disabled, the entry is absent or it was damaged.
        """
        if not self.enabled:
            return None
        d = self._dir(stage, key)
        try:
            meta = json.loads((d / "meta.json").read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            self._drop(stage, key, "its meta.json is unreadable")
            return None
        checksums = meta.get("checksums") if isinstance(meta, dict) else None
        if not isinstance(checksums, dict):
            self._drop(stage, key, "it records no checksums (written by an older headmodel)", quiet=True)
            return None
        for rel, digest in checksums.items():
            f = d / rel
            try:
                ok = file_sha256(f) == digest
            except FileNotFoundError:
                self._drop(stage, key, f"{rel} is missing")
                return None
            except OSError as exc:
                self._drop(stage, key, f"{rel} is unreadable ({exc.strerror})")
                return None
            if not ok:
                self._drop(stage, key, f"{rel} changed since it was written (truncated or overwritten)")
                return None
        return meta  # type: ignore[no-any-return]

    def _drop(self, stage: str, key: str, why: str, quiet: bool = False) -> None:
        msg = f"the cached result of stage {stage} is damaged: {why}; it is dropped and the stage runs again"
        if quiet:
            log.info("%s", msg)
        else:
            log.warning("%s", msg)
            self._damaged.append(msg)
        shutil.rmtree(self._dir(stage, key), ignore_errors=True)

    def take_damaged(self) -> list[str]:
        """The warnings about damaged entries since the last call (for the stage's record).

        Returns
        -------
        list of str
            The warnings; the list is emptied.
        """
        out, self._damaged = self._damaged, []
        return out

    def load(self, stage: str, key: str, artifact: str) -> Any:
        """Load one output artefact of a cached entry.

        Parameters
        ----------
        stage : str
            The stage's name.
        key : str
            The entry's key.
        artifact : str
            The artefact's name (``surfaces``).

        Returns
        -------
        object
            The data object, as :func:`~pipeline.artifacts.load_artifact` reads it.
        """
        return load_artifact(self._dir(stage, key) / artifact)

    def store(
        self,
        stage: str,
        key: str,
        outputs: dict[str, Any],
        meta: dict[str, Any],
        files: tuple[Path, list[str]] | None = None,
    ) -> None:
        """Store a stage's outputs and meta as a new entry, atomically.

        The entry is written into a staging folder, its files' SHA-256 recorded in ``meta.json``, and
        renamed into place. An existing entry is kept; an ``OSError`` (a full disk, a race with another
        run) is a warning and the result is simply not cached. Nothing happens when the cache is disabled.

        Parameters
        ----------
        stage : str
            The stage's name.
        key : str
            The entry's key.
        outputs : dict of str to object
            Artefact name to data object.
        meta : dict
            JSON-ready facts about the result (hashes, warnings, summary).
        files : tuple of (pathlib.Path, list of str), optional
            A sink's files: the folder they are in and their paths relative to it; copied into the entry's
            ``files/`` and listed in the meta.
        """
        if not self.enabled:
            return
        final = self._dir(stage, key)
        if final.exists():
            return
        tmp = None
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            remove_stale_staging(final.parent)  # entries of runs killed while storing
            tmp = make_staging(final)
            for name, obj in outputs.items():
                save_artifact(obj, tmp / name)
            if files is not None:
                src, rel = files
                for r in rel:
                    (tmp / "files" / r).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src / r, tmp / "files" / r)
                meta = {**meta, "files": rel}
            checksums = {f.relative_to(tmp).as_posix(): file_sha256(f) for f in sorted(tmp.rglob("*")) if f.is_file()}
            (tmp / "meta.json").write_text(json.dumps({**meta, "checksums": checksums}, indent=1, default=str))
            os.rename(tmp, final)
        except OSError as exc:
            # a full disk or a race with another run: the result is still valid, only not cached
            log.warning("could not cache %s (%s); continuing without caching it", stage, exc)
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)

    def restore_files(self, stage: str, key: str, rel: list[str], dest: Path) -> bool:
        """Copy a sink's cached files (verified by :meth:`lookup`) into ``dest``.

        Parameters
        ----------
        stage : str
            The stage's name.
        key : str
            The entry's key.
        rel : list of str
            The files' paths relative to the entry's ``files/`` and to ``dest``.
        dest : pathlib.Path
            The run folder to copy them into.

        Returns
        -------
        bool
            True when every file was copied; False when one is missing (nothing copied, the entry dropped).
        """
        src = self._dir(stage, key) / "files"
        if not all((src / r).is_file() for r in rel):
            self._drop(stage, key, "some of its files are missing")
            return False
        for r in rel:
            (dest / r).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / r, dest / r)
        return True

    # ------------------------------------------------------------------------- housekeeping

    def clear(self) -> tuple[int, list[str]]:
        """Delete every entry of a marked cache.

        Only what the cache made is deleted (``<stage>/<key>/`` entries and staging folders); anything else
        is left and reported.

        Returns
        -------
        freed : int
            The bytes freed.
        left : list of str
            What was left (files the cache did not make, which it does not delete).

        Raises
        ------
        InputError
            :attr:`root` exists and is not a headmodel cache (no marker): nothing is deleted.

        Examples
        --------
        >>> freed, left = StageCache().clear()  # doctest: +SKIP
        """
        if not self.root.exists():
            return 0, []
        if not self.is_marked():
            raise InputError(
                self.root,
                f"is not a headmodel stage cache (it has no {CACHE_TAG} marker); nothing in it was deleted.",
                "Check HEADMODEL_CACHE and --dir: they must name the cache folder itself (default "
                "~/.cache/headmodel/stages). A cache made by headmodel always carries the marker.",
            )
        freed = 0
        left: list[str] = []
        for stage_dir in sorted(self.root.iterdir()):
            if stage_dir.name == CACHE_TAG:
                continue
            if not stage_dir.is_dir() or stage_dir.is_symlink():
                left.append(stage_dir.name)
                continue
            for entry in sorted(stage_dir.iterdir()):
                ours = (
                    entry.is_dir()
                    and not entry.is_symlink()
                    and bool(_KEY.match(entry.name) or is_staging_name(entry.name) or entry.name.startswith(".tmp-"))
                )
                if not ours:
                    left.append(f"{stage_dir.name}/{entry.name}")
                    continue
                freed += _size(entry)
                shutil.rmtree(entry, ignore_errors=True)
            with contextlib.suppress(OSError):
                stage_dir.rmdir()  # only when empty
        return freed, left

    def size_bytes(self) -> int:
        """The size of the cache folder.

        Returns
        -------
        int
            The bytes of every regular file under :attr:`root` (links not followed); 0 when it does not exist.
        """
        return _size(self.root)

    def entries(self) -> int:
        """How many complete entries the cache holds.

        Returns
        -------
        int
            The number of ``<stage>/<key>/meta.json`` files.
        """
        if not self.root.is_dir():
            return 0
        return sum(1 for _ in self.root.glob("*/*/meta.json"))


def _size(path: Path) -> int:
    if not path.exists():
        return 0
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())
