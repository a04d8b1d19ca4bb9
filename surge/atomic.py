"""Writes that appear whole or not at all: one file, or one folder of files (a checkpoint).

``write_folder(target, write)`` lets ``write`` fill a hidden staging folder next to the target
(``.NAME.partial-XXXX``), flushes every file to disk and commits it with one rename: onto a new
target a plain rename, onto an existing one an atomic exchange of the two folders (Linux
``renameat2(RENAME_EXCHANGE)``), after which the previous contents, now under the staging name, are
removed. A process killed at any point leaves either the old folder or the new one at ``target``,
never a mix, plus at most a hidden leftover that the next write of the same target removes
(:func:`clean_leftovers`). Where the exchange is not available (another OS or file system) the old
folder is first renamed aside (``.NAME.old-XXXX``) and the new one renamed in: between the two
renames the target is absent (both versions survive as hidden leftovers until the next write).

One writer at a time per target: a second process writing the same target concurrently may remove
the first one's staging folder.
"""

from __future__ import annotations

import ctypes
import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterable

__all__ = ["write_file", "write_text", "write_folder", "clean_leftovers", "leftovers", "FolderNotOwned"]

STAGING = "partial"
RETIRED = "old"


class FolderNotOwned(FileExistsError):
    """The target folder holds entries the writer did not make: replacing it would delete them."""


def _hidden(target: Path, kind: str) -> str:
    return f".{target.name}.{kind}-"


def leftovers(target: Path) -> list[Path]:
    """What interrupted writes of ``target`` left next to it: staging and retired folders, temp files."""
    parent = Path(target).parent
    if not parent.is_dir():
        return []
    name = Path(target).name
    patterns = (f"{_hidden(Path(name), STAGING)}*", f"{_hidden(Path(name), RETIRED)}*", f".{name}.*.tmp")
    return sorted({p for pattern in patterns for p in parent.glob(pattern)})


def clean_leftovers(target: Path) -> list[Path]:
    """Removes :func:`leftovers` of ``target``; returns what it removed."""
    removed = leftovers(target)
    for path in removed:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    return removed


def _fsync(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        handle = os.open(path, flags)
    except OSError:  # some platforms cannot open a directory; the data files were synced already
        return
    try:
        os.fsync(handle)
    except OSError:
        pass
    finally:
        os.close(handle)


def write_file(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """``write(temporary)`` into a hidden file next to ``path``, flushed, then renamed onto ``path``."""
    path = Path(path)
    clean_leftovers(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    temporary = Path(temporary)
    temporary.chmod(0o666 & ~_umask())  # mkstemp makes it private; the file it becomes should not be
    try:
        write(temporary)
        _fsync(temporary)
        os.replace(temporary, path)
        _fsync(path.parent, directory=True)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_file(path, lambda temporary: temporary.write_text(text, encoding="utf-8"))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swaps two paths (Linux renameat2 RENAME_EXCHANGE); False where that is not available."""
    rename = getattr(_libc(), "renameat2", None) if os.name == "posix" else None
    if rename is None:
        return False
    at_cwd, exchange = -100, 2
    if rename(at_cwd, os.fsencode(a), at_cwd, os.fsencode(b), exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
        return False  # this kernel or file system cannot exchange: use the two-rename fallback
    raise OSError(code, f"cannot exchange {a} and {b}: {os.strerror(code)}")


_LIBC: list = []


def _libc():
    if not _LIBC:
        try:
            _LIBC.append(ctypes.CDLL(None, use_errno=True))
        except OSError:
            _LIBC.append(None)
    return _LIBC[0]


def _commit(staging: Path, target: Path) -> None:
    if not target.exists():
        os.replace(staging, target)  # a directory onto an absent path: one atomic rename
    elif _exchange(staging, target):
        shutil.rmtree(staging, ignore_errors=True)  # the previous contents, now under the staging name
    else:
        retired = Path(tempfile.mkdtemp(dir=target.parent, prefix=_hidden(target, RETIRED)))
        os.replace(target, retired / target.name)
        os.replace(staging, target)
        shutil.rmtree(retired, ignore_errors=True)
    _fsync(target.parent, directory=True)


def _foreign(target: Path, owned: Iterable[str]) -> list[str]:
    owned = set(owned)
    return sorted(p.name for p in target.iterdir() if p.name not in owned and not _is_own_temporary(p.name, owned))


def _is_own_temporary(name: str, owned: set[str]) -> bool:
    return name.endswith(".tmp") and any(name.startswith(f".{o}.") for o in owned)


def write_folder(target: str | os.PathLike, write: Callable[[Path], None], *, owned: Iterable[str] | None = None) -> Path:
    """``write(staging)`` fills a new folder that then replaces ``target`` as a whole, atomically.

    ``owned``: the entry names the writer makes. An existing target holding anything else (besides
    hidden temp files of those names) is refused with :class:`FolderNotOwned`, since the commit would
    delete it; ``None`` replaces whatever is there.
    """
    target = Path(target).expanduser()
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists() and not target.is_dir():
        raise FileExistsError(f"{target} exists and is not a folder")
    if owned is not None and target.is_dir():
        foreign = _foreign(target, owned)
        if foreign:
            raise FolderNotOwned(
                f"{target} holds {', '.join(map(repr, foreign[:5]))}{' ...' if len(foreign) > 5 else ''}, which "
                f"this write does not make; it replaces the whole folder: write into a new or empty folder"
            )
    clean_leftovers(target)
    staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=_hidden(target, STAGING)))
    staging.chmod(0o777 & ~_umask())  # mkdtemp makes it private; a result folder should not be
    try:
        write(staging)
        for path in staging.rglob("*"):
            if path.is_file():
                _fsync(path)
        _commit(staging, target)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return target
