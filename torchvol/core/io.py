"""Atomic file writes: a reader (or a process killed mid-write) never sees half a file."""
import os
import stat
import tempfile
from contextlib import contextmanager
from typing import IO, Iterator, Union

PathLike = Union[str, "os.PathLike[str]"]

__all__ = ["atomic_open"]


@contextmanager
def atomic_open(path: PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on success it replaces ``path``.

    The temporary lives in the same folder (so ``os.replace`` is atomic on POSIX and
    Windows) and is flushed and fsynced before the rename; on an exception it is
    removed and ``path`` keeps its old content. A process killed with SIGKILL can leave
    a ``.<name>.*.tmp`` file behind, never a truncated ``path``. The file gets the
    permissions of the one it replaces, else those ``open(path, "w")`` would give
    (``mkstemp`` alone makes it readable by its owner only).

    Example:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "note.txt")
        >>> with atomic_open(path, "w") as file:
        ...     _ = file.write("done")
        >>> open(path).read()
        'done'
    """
    path = os.fspath(path)
    folder, name = os.path.split(os.path.abspath(path))
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=f".{name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, _mode_for(path))
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def _mode_for(path: str) -> int:
    """Permission bits for a file written to ``path``: those of the file it replaces, else
    ``0o666`` less the umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return 0o666 & ~_umask()


def _umask() -> int:
    """The process umask, read where the system tells it (Linux), else set and restored at once."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    umask = os.umask(0o022)  # not thread-safe: only where /proc is missing
    os.umask(umask)
    return umask
