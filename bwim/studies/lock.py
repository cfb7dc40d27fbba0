"""The lock of a study's output folder: one ``bwim study`` at a time writes into an ``--out``.

:func:`locked` holds ``DIR/study.lock``, a file holding the owner's process id, for the length of
a run.  On POSIX the file is also ``flock``-ed: the kernel drops that lock when the owner dies,
however it dies (SIGKILL, a power cut of a container), so a lock file nobody holds is stale by
construction and is taken over, saying so.  Without ``fcntl`` (Windows) the file is created
exclusively and a lock whose process id is not running is taken over.

A second run into the folder gets :class:`StudyLocked` naming the lock file and the owner's pid.
"""
from __future__ import annotations

from contextlib import contextmanager
import os
from pathlib import Path
import sys

try:
    import fcntl
except ImportError:          # Windows
    fcntl = None

LOCK_FILE = "study.lock"


class StudyLocked(ValueError):
    """Another run holds the output folder's lock."""


def _owner(text: str) -> int | None:
    try:
        pid = int(text.split()[0])
    except (IndexError, ValueError):
        return None
    return pid if pid > 0 else None


def pid_running(pid: int) -> bool:
    """Whether process ``pid`` exists (a zombie counts as ended)."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.Error:
            return False
    if os.name != "posix":
        return True                     # cannot tell: treat it as running (never take over)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True                     # someone else's process
    return True


def _refusal(path: Path, pid) -> StudyLocked:
    who = f"process {pid}" if pid else "another process"
    return StudyLocked(f"{path}: the output folder is locked by {who}, a `bwim {path.stem}` still running into "
                       f"{path.parent}; wait for it to end or use another --out (remove the lock file only "
                       f"if no such process runs)")


def _say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@contextmanager
def locked(out, say=_say, name: str = LOCK_FILE):
    """Hold the lock of output folder ``out`` (which must exist) for the ``with`` block
    (``name``: the lock file's, e.g. ``weigh.lock`` for ``bwim weigh``).

    Raises :class:`StudyLocked` if another live process holds it; a stale lock (its owner gone) is
    taken over and ``say`` is called with a line that says so.  The lock file is removed on exit.
    """
    path = Path(out) / name
    fd = _acquire_flock(path, say) if fcntl is not None else _acquire_exclusive(path, say)
    try:
        yield path
    finally:
        try:
            os.unlink(path)              # while still holding it: a waiter then sees another file
        except OSError:
            pass
        os.close(fd)


def _read(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 64).decode("ascii", "replace")


def _write_pid(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, f"{os.getpid()}\n".encode())


def _acquire_flock(path: Path, say) -> int:
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = _owner(_read(fd))
            os.close(fd)
            raise _refusal(path, pid) from None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if not same:                     # its owner removed it between our open and flock: again
            os.close(fd)
            continue
        previous = _owner(_read(fd))
        if previous is not None:
            state = "no longer holds it" if pid_running(previous) else "is no longer running"
            say(f"study: taking over the stale lock {path} of process {previous}, which {state}")
        _write_pid(fd)
        return fd


def _acquire_exclusive(path: Path, say) -> int:
    for _ in range(100):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                pid = _owner(path.read_text(errors="replace"))
            except FileNotFoundError:
                continue
            if pid is None or pid_running(pid):
                raise _refusal(path, pid) from None
            say(f"study: taking over the stale lock {path} of process {pid}, which is no longer running")
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            continue
        _write_pid(fd)
        return fd
    raise _refusal(path, None)
