"""Every write is a temp file (or folder) beside the target, renamed over it on success.

Temp files and folders are named `.<target name>.<pid>.<random>.tmp`. A writer killed hard (kill -9, power
loss) leaves its temp file behind; the next write of the same target removes it: one whose pid no longer
runs here, or, for a name without a pid (an older writer's), one untouched for STALE_TMP_AGE_S.

Filesystem errors (a full or read-only disk, no permission, a parent that is a file) become one
UserError naming the path (`write_error`); `check_writable` finds most of them before a long job.
"""
from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterator

from geo_common.errors import UserError

STALE_TMP_AGE_S = 60.0

_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EFBIG: "file too large for the file system",
    errno.EISDIR: "it is a folder",
}


def _file_ancestor(path: Path) -> Path | None:
    """The first ancestor of `path` (or `path`'s own parent chain) that exists and is not a folder."""
    for parent in reversed(Path(path).parents):
        if parent.exists() and not parent.is_dir():
            return parent
    return None


def reason(path: str | os.PathLike, exc: BaseException) -> str:
    """A short, plain reason for a filesystem error while writing `path`."""
    code = getattr(exc, "errno", None)
    if code in (errno.ENOTDIR, errno.EEXIST) or isinstance(exc, (NotADirectoryError, FileExistsError)):
        blocker = _file_ancestor(Path(path))
        if blocker is not None:
            return f"{blocker} is a file, not a folder"
    if code in _REASONS:
        return _REASONS[code]
    return getattr(exc, "strerror", None) or (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def write_error(path: str | os.PathLike, exc: BaseException, what: str = "") -> UserError:
    """UserError: cannot write PATH (reason)[; what]."""
    return UserError(f"cannot write {path} ({reason(path, exc)}){'; ' + what if what else ''}")


def refuse_input(target: str | os.PathLike, inputs, flag: str) -> None:
    """A UserError now if `target` is (resolves to, symlinks followed) one of `inputs`, the files the command
    reads: an output never replaces an input."""
    resolved = Path(target).expanduser().resolve()
    for path in inputs:
        if path and Path(path).expanduser().resolve() == resolved:
            raise UserError(f"cannot write {target}: it is {path}, an input of this command (nothing was written); "
                            f"choose another {flag}")


def refuse_foreign(target: str | os.PathLike, ours: Callable[[Path], bool], what: str, flag: str) -> None:
    """A UserError now if `target` exists and is not a file this tool made (`ours`: told by its contents, the marker
    or footer the tool writes, not its format alone; `what` names such a file): an output replaces only what a
    tool of ours wrote, never someone else's file, even one of the same format."""
    path = Path(target).expanduser()
    if path.is_file() and not ours(path):
        raise UserError(f"cannot write {target}: it exists and is not {what} (nothing was written); "
                        f"move it or choose another {flag}")


def begins_with(path: Path, *magics: bytes) -> bool:
    """Whether the file begins with one of `magics` (a format's first bytes); False where it cannot be read."""
    try:
        with path.open("rb") as f:
            head = f.read(max(map(len, magics)))
    except OSError:
        return False
    return any(head.startswith(m) for m in magics)


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid runs on this machine (one we may not signal counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_temps(target: str | os.PathLike) -> list[Path]:
    """Remove the temp files a killed writer of `target` left beside it (module docstring); the removed paths."""
    target = Path(target)
    pattern = re.compile(re.escape(f".{target.name}.") + r"(?:(\d+)\.)?[A-Za-z0-9_]+\.tmp")
    removed: list[Path] = []
    try:
        candidates = list(target.parent.glob(f".{glob_escape(target.name)}.*.tmp"))
    except OSError:
        return removed
    now = time.time()
    for path in candidates:
        match = pattern.fullmatch(path.name)
        if match is None:
            continue
        pid = match.group(1)
        try:
            # A pid-named temp file: stale once its writer is gone. Without a pid (mkstemp's random part alone):
            # stale once untouched for a minute (a live writer keeps touching it).
            stale = not pid_alive(int(pid)) if pid is not None else now - path.stat().st_mtime > STALE_TMP_AGE_S
            if stale and path.is_dir() and not path.is_symlink():  # atomic_folder's
                shutil.rmtree(path)
                removed.append(path)
            elif stale and path.is_file():
                path.unlink()
                removed.append(path)
        except OSError:
            continue
    return removed


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


def ensure_folder(folder: Path, target: Path) -> list[Path]:
    """Make `folder` (and its parents); the folders this call made, innermost first, for a failed write to remove
    (one made meanwhile by another writer is theirs: made one at a time, outermost first, each kept only if ours)."""
    made: list[Path] = []
    for missing in reversed([p for p in (folder, *folder.parents) if not p.exists() and not p.is_symlink()]):
        try:
            missing.mkdir()
            made.insert(0, missing)
        except FileExistsError:
            pass
        except OSError as exc:
            remove_empty(made)
            raise write_error(target, exc) from None
    if not folder.is_dir():
        raise UserError(f"cannot write {target} ({folder} is a file, not a folder)")
    return made


def remove_empty(folders: list[Path]) -> None:
    """rmdir each (innermost first) while it is empty: what a failed write made, never what another writer filled.
    One already gone is passed over."""
    for folder in folders:
        try:
            folder.rmdir()
        except FileNotFoundError:
            continue
        except OSError:
            return


def check_writable(target: str | os.PathLike, what: str = "", folder: bool = False) -> None:
    """Raise a UserError now if `target` (a file; with folder=True, a folder to write files in) could not be
    written later: a probe file is created and removed in its folder, or, where that folder does not exist
    yet, in the nearest existing ancestor (nothing is created)."""
    target = Path(target)
    tail = f"; {what}" if what else ""
    if not folder and target.is_dir():
        raise UserError(f"cannot write {target} (it is a folder){tail}")
    blocker = _file_ancestor(target / "x" if folder else target)
    if blocker is not None:
        raise UserError(f"cannot write {target} ({blocker} is a file, not a folder){tail}")
    place = target if folder else target.parent
    while not place.exists() and place != place.parent:
        place = place.parent
    try:
        fd, probe = tempfile.mkstemp(prefix=".geo-write-probe.", dir=place)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise write_error(target, exc, what) from None


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path in the target's folder; rename it onto `target` only if the block succeeds.

    An OSError in the block or the rename (the writer's: disk full, read-only, ...) becomes a UserError naming
    `target`; the temp file is removed and an earlier `target` is left as it was.
    """
    target = Path(target)
    made = ensure_folder(target.parent, target)  # removed again if nothing is written (a failed download's)
    clean_stale_temps(target)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp", dir=target.parent)
        os.close(fd)
    except OSError as exc:
        remove_empty(made)
        raise write_error(target, exc) from None
    tmp, written = Path(name), False
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would make every output private to its writer
        yield tmp
        if target.is_dir():
            raise IsADirectoryError(errno.EISDIR, "Is a directory", str(target))
        os.replace(tmp, target)
        written = True
    except OSError as exc:  # a UserError from the block is no OSError: it passes as it is
        raise write_error(target, exc) from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if not written:
            remove_empty(made)


def _umask() -> int:
    """The process's umask (reading it means setting it: set back at once)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask


@contextlib.contextmanager
def atomic_folder(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temp folder beside `target`; on success it becomes `target`, and an earlier `target` folder
    (the caller has checked that it may be replaced) is moved aside and removed only once the new one is in place.

    Errors as atomic_path's; on failure the temp folder and the folders made for it are removed, and an earlier
    `target` is left as it was.
    """
    target = Path(target)
    made = ensure_folder(target.parent, target)
    clean_stale_temps(target)
    prefix = f".{target.name}.{os.getpid()}."
    try:
        tmp = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=target.parent))
    except OSError as exc:
        remove_empty(made)
        raise write_error(target, exc) from None
    old: Path | None = None
    written = False
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would make the output private to its writer
        yield tmp
        if target.is_file() or target.is_symlink():
            raise NotADirectoryError(errno.ENOTDIR, "Not a directory", str(target))
        if target.exists():
            # Two renames, so a reader never sees half a folder; a crash between them leaves no target, and the old
            # and new folders as temps that the next write removes.
            old = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=target.parent))
            os.replace(target, old)
        os.replace(tmp, target)
        written = True
    except OSError as exc:  # a UserError from the block is no OSError: it passes as it is
        raise write_error(target, exc) from None
    finally:
        for leftover in (tmp, old):
            if leftover is not None and leftover.is_dir():
                shutil.rmtree(leftover, ignore_errors=True)
        if not written:
            remove_empty(made)


def write_text_atomic(target: str | os.PathLike, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text)
