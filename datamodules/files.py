"""Output folders, temporaries and locks shared by the converter and the writers.

Every output is written under a temporary name in its own folder, ``.<name>.tmp-<pid>``
(the writer's process id), and renamed with :func:`os.replace` when complete, so a file
that exists under its final name is complete. A temporary whose writer died (killed,
crashed) is stale: :func:`remove_stale_temporaries` deletes those whose process no longer
exists and leaves a live writer's alone. :func:`exclusive_lock` keeps two conversions out
of one folder. :func:`make_output_dir` creates a folder or says in one line why it cannot
(a regular file, a symbolic link loop, a dangling link).

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> folder = make_output_dir(Path(tempfile.mkdtemp()) / "out")
    >>> temporary_path(folder / "a.parquet").name == f".a.parquet.tmp-{os.getpid()}"
    True
    >>> with exclusive_lock(folder, ".convert.lock", "conversion"):
    ...     pass
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMPORARY_MARK = ".tmp-"
_PID = re.compile(r"\.tmp-(\d+)$")


class FolderBusyError(OSError):
    """Another process holds a folder's lock (a second conversion into the same folder)."""


def temporary_path(path) -> Path:
    """The temporary name a file is written under before it is renamed to ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMPORARY_MARK}{os.getpid()}")


def write_atomically(path, write) -> None:
    """``write(temporary)`` writes the file, which is then renamed to ``path``; on any failure
    the temporary is removed and an earlier ``path`` stays as it was."""
    path = Path(path)
    temporary = temporary_path(path)
    try:
        write(temporary)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def temporary_pid(path) -> int | None:
    """The writer's process id in a temporary's name, or None if it is no temporary of ours."""
    match = _PID.search(Path(path).name)
    return int(match.group(1)) if match and Path(path).name.startswith(".") else None


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine (another user's counts too)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folder, pattern: str, every: bool = False) -> list[Path]:
    """Delete the temporaries matching ``pattern`` in ``folder`` whose writer is dead
    (``every``: all of them, for a caller that holds the folder's lock, so that no other
    writer can be running). Returns what was deleted."""
    removed = []
    for path in sorted(Path(folder).glob(pattern)):
        pid = temporary_pid(path)
        if pid is None or not (every or not pid_alive(pid)):
            continue
        try:
            path.unlink()
        except FileNotFoundError:  # its writer renamed or removed it meanwhile
            continue
        removed.append(path)
    return removed


def broken_link(path) -> str | None:
    """Why the first symbolic link on ``path`` (itself or a parent) does not resolve, or None."""
    path = Path(path)
    for candidate in reversed((path, *path.parents)):
        if not os.path.islink(candidate):
            continue
        try:
            os.stat(candidate)
        except OSError as err:
            if err.errno == errno.ELOOP:
                return f"{candidate}: a symbolic link loop ({os.strerror(errno.ELOOP)})"
            if err.errno == errno.ENOENT:
                return f"{candidate}: a symbolic link to {os.readlink(candidate)!r}, which does not exist"
    return None


def make_output_dir(path, what: str = "output folder") -> Path:
    """Create the folder ``path`` (and its parents) unless it exists; raise
    ``NotADirectoryError`` in one line naming the path when it cannot be a folder: a
    regular file, a symbolic link loop or a dangling link on the way."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError, OSError) as err:
        check_links(path, what)
        if isinstance(err, (FileExistsError, NotADirectoryError)):
            blocker = next((p for p in reversed((path, *path.parents)) if p.exists() and not p.is_dir()), path)
            raise NotADirectoryError(f"{path}: the {what} cannot be created: {blocker} exists and is not a folder; "
                                     "expected a folder or a path that does not exist yet") from None
        raise
    return path


def check_links(path, what: str = "output folder") -> None:
    """Raise ``NotADirectoryError`` in one line naming ``path`` if a symbolic link on it (a
    parent or itself) does not resolve: a loop or a dangling link."""
    broken = broken_link(path)
    if broken is not None:
        raise NotADirectoryError(f"{path}: the {what} cannot be created: {broken}; expected a folder or a path "
                                 "that does not exist yet")


@contextmanager
def exclusive_lock(folder, name: str, what: str) -> Iterator[bool]:
    """Hold an OS file lock on ``folder/name`` (``fcntl.flock``; released when the process
    exits, however it ends) for the body; yields True. Another holder is an error
    (:class:`FolderBusyError`) naming the folder and that process. Where the filesystem
    has no locks, warns and yields False (the caller must then assume others may run)."""
    path = Path(folder) / name
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise FolderBusyError(f"{folder}: another {what} holds it (lock {path}, pid {holder}); wait for it to "
                                  f"finish, or use another folder") from None
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                raise
            warnings.warn(f"{path}: the filesystem has no file locks ({err.strerror}); nothing keeps another {what} "
                          f"out of {folder}", UserWarning, stacklevel=3)
            yield False
            return
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield True
    finally:
        os.close(fd)  # releases the lock; the file stays (unlinking it would let two holders in)
