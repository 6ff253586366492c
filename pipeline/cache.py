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
    """``$HEADMODEL_CACHE``, else ``$XDG_CACHE_HOME/headmodel/stages``, else ``~/.cache/headmodel/stages``
    (a folder of its own: ``~/.cache/headmodel`` also holds downloaded test data)."""
    env = os.environ.get("HEADMODEL_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "headmodel" / "stages"


class StageCache:
    """Stage results stored by key under ``root/<stage>/<key>/`` (see the module docstring).

    Parameters
    ----------
    root : the cache folder; default :func:`default_cache_dir`.
    enabled : False: every lookup misses and nothing is stored.

    Examples
    --------
    >>> cache = StageCache(Path("~/.cache/headmodel/stages").expanduser())  # doctest: +SKIP
    >>> cache.open()  # marks a new folder; warns and disables itself on any other  # doctest: +SKIP
    """

    def __init__(self, root: Path | None = None, enabled: bool = True):
        self.root = Path(root) if root is not None else default_cache_dir()
        self.enabled = enabled
        #: why the cache is off for this run (a warning the runner records), or None
        self.disabled_because: str | None = None
        self._damaged: list[str] = []

    # ------------------------------------------------------------------------------ the root

    def is_marked(self) -> bool:
        """Whether :attr:`root` carries the cache's marker file."""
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
        """Make the cache usable for a run: mark a new or empty folder (or one of bare entries), probe
        that it can be written; otherwise switch the cache off for this run with a warning (never an
        error: the cache only saves time)."""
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
        """The entry's meta (its outputs' hashes, warnings, summary), or None: absent, or damaged (then
        dropped, with a warning naming the stage and the file, so that the stage runs again)."""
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
        """The warnings about damaged entries since the last call (for the stage's record)."""
        out, self._damaged = self._damaged, []
        return out

    def load(self, stage: str, key: str, artifact: str) -> Any:
        return load_artifact(self._dir(stage, key) / artifact)

    def store(
        self,
        stage: str,
        key: str,
        outputs: dict[str, Any],
        meta: dict[str, Any],
        files: tuple[Path, list[str]] | None = None,
    ) -> None:
        """Store a stage's outputs and meta; ``files`` (a folder, paths relative to it): a sink's files."""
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
        """Copy a sink's cached files (verified by :meth:`lookup`) into ``dest``; False when one is
        missing (nothing copied, the entry dropped)."""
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
        """Delete every entry of a marked cache; returns the bytes freed and what was left (files the
        cache did not make, which it does not delete).

        Raises
        ------
        InputError : :attr:`root` exists and is not a headmodel cache (no marker): nothing is deleted.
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
        return _size(self.root)

    def entries(self) -> int:
        """How many complete entries the cache holds."""
        if not self.root.is_dir():
            return 0
        return sum(1 for _ in self.root.glob("*/*/meta.json"))


def _size(path: Path) -> int:
    if not path.exists():
        return 0
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())
