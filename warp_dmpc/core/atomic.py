"""Atomic folder writes: build a folder beside its target, then rename it into place.

A reader (or a run killed half-way) then sees the old folder or the new one, never half of one.
Checkpoints and datasets both write this way; the one-line reason of an OSError, which their
error messages end with, lives here too. Standard library only: core is the bottom layer.

    with atomic_folder(target, "saving", replace=True) as tmp:
        (tmp / "a.json").write_text(...)      # an exception here leaves `target` as it was
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

OLD = "old"  # suffix of a target moved aside while its replacement is renamed in


def one_line(exc: BaseException) -> str:
    """The reason of an exception on one line, for messages that must stay one line: an
    OSError's strerror (and the file it names, if any), else the first line of its message,
    else its type name."""
    if isinstance(exc, OSError) and exc.strerror:
        text = f"{exc.strerror}: {exc.filename}" if exc.filename is not None else exc.strerror
    else:
        text = str(exc)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's bytes, or a folder's entries, to disk: a rename is only as durable as the
    data it moves and the folder it is made in."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically: a hidden temp file beside it, flushed, then renamed over it,
    so a reader or a kill never sees half a file. Raises OSError (callers word it)."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{_token()}.tmp"
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _fsync_tree(root: Path) -> None:
    # Everything under root, files before the folders that hold them; links are not followed.
    for folder, _, files in os.walk(root, topdown=False):
        for name in files:
            file = os.path.join(folder, name)
            if not os.path.islink(file):
                fsync_path(file)
        fsync_path(folder)


def _remove(path: Path) -> None:
    # A folder with all it holds; a file or link by itself. Best effort: what is left is hidden.
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            path.unlink()


def _token() -> str:
    return uuid.uuid4().hex[:12]


def _siblings(path: Path, suffix: str) -> list[Path]:
    """The hidden siblings `.{name}.{token}.{suffix}` of `path`, oldest first. Matched exactly, so
    the temporaries of `a.ckpt.v2` are never taken for those of `a.ckpt`."""
    pattern = re.compile(rf"\.{re.escape(path.name)}\.[0-9a-f]{{12}}\.{re.escape(suffix)}")

    def mtime(p: Path) -> float:
        try:
            return p.lstat().st_mtime
        except OSError:  # removed meanwhile
            return 0.0

    try:
        found = [p for p in path.absolute().parent.iterdir() if pattern.fullmatch(p.name)]
    except OSError:  # no such parent folder: nothing to find
        return []
    return sorted(found, key=mtime)


def recover(path: str | os.PathLike, valid: Callable[[Path], bool] | None = None) -> bool:
    """Put back the folder that a replacing write killed between its two renames left aside.

    Such a kill leaves no `path` but the complete old folder as `.{name}.{token}.old`; the newest
    of those that `valid` accepts (any, without `valid`) takes the name again. Does nothing while
    `path` exists. Returns whether a folder was put back."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        return False
    for old in reversed(_siblings(path, OLD)):
        if old.is_dir() and (valid is None or valid(old)):
            try:
                os.rename(old, path)
            except OSError:
                return False
            return True
    return False


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, suffix: str = "writing", replace: bool = False) -> Iterator[Path]:
    """Yield a new empty hidden folder `.{name}.{token}.{suffix}` beside `path` to fill; when the
    block ends without an exception, flush it to disk and rename it to `path`.

    Temporaries of the same suffix left by killed runs are removed first (so two writers of one
    target at once are not supported). replace: an existing `path` is moved aside to
    `.{name}.{token}.old` first, put back if the final rename fails, and removed only once the new
    folder is in place (`recover` puts it back after a kill between the two renames). Without
    replace, the final rename fails on a non-empty `path`. On any exception the temporary is
    deleted and the exception propagates; an OSError is the caller's to turn into its own error."""
    path = Path(path)
    parent = path.absolute().parent
    for stale in _siblings(path, suffix):
        _remove(stale)
    tmp = parent / f".{path.name}.{_token()}.{suffix}"
    try:
        tmp.mkdir()
        yield tmp
        if replace:
            replace_folder(tmp, path)
        else:
            _fsync_tree(tmp)
            os.rename(tmp, path)
            fsync_path(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def replace_folder(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Rename the finished folder `src` to `dst`, flushed to disk first. An existing `dst` is
    moved aside to `.{name}.{token}.old`, put back if the rename fails, and removed only once `src`
    is in place (`recover` puts it back after a kill between the two renames). Raises OSError."""
    src, dst = Path(src), Path(dst)
    parent = dst.absolute().parent
    _fsync_tree(src)
    old: Path | None = None
    if dst.exists() or dst.is_symlink():
        old = parent / f".{dst.name}.{_token()}.{OLD}"
        os.rename(dst, old)
    try:
        os.rename(src, dst)
    except BaseException:
        if old is not None:
            os.rename(old, dst)  # if this fails too, `old` stays for `recover`
        raise
    try:
        fsync_path(parent)
    finally:
        if old is not None:
            _remove(old)


__all__ = ["atomic_folder", "fsync_path", "one_line", "recover", "replace_folder"]
