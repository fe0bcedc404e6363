"""Files casmom writes: checked before the work, written atomically.

Every result file (JSON, npz, NetCDF, PNG, exported C, checkpoints) goes through
[`atomic_write`][casmom.files.atomic_write] (or [`atomic_path`][casmom.files.atomic_path]):
the bytes go to a unique temporary name in the target's directory and are renamed into
place, so a kill at any moment leaves the old file or the new one, never a torn one.
[`check_writable`][casmom.files.check_writable] is called by the entry points before any
computation.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["check_writable", "atomic_path", "atomic_write"]


def check_writable(path: str | os.PathLike, *, what: str = "output file", suffixes: tuple[str, ...] = ()) -> Path:
    """An output path checked before any work.

    Parameters
    ----------
    path : str or os.PathLike
        The file to be written.
    what : str
        What the file is, for the message.
    suffixes : tuple of str
        Accepted suffixes in lower case (e.g. `(".json",)`); empty accepts any.

    Returns
    -------
    pathlib.Path
        `path` as a `Path`.

    Raises
    ------
    ValueError
        Naming the problem and the fix: a suffix not in `suffixes`, a directory given for a
        file, a missing or unwritable parent directory (or a file where a directory of the path
        should be), an existing file that is not writable.
    """
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise ValueError(f"{what} {str(p)!r}: use a file name ending in {' or '.join(suffixes)}")
    if p.is_dir():
        raise ValueError(f"{what} {str(p)!r} is a directory; give a file name inside it")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        ancestor = parent
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if ancestor.exists() and not ancestor.is_dir():  # 'existing-file/x.json': not a missing directory
            raise ValueError(f"{what} {str(p)!r}: {str(ancestor)!r} is a file, not a directory; put the output "
                             f"in a directory (or remove that file)")
        raise ValueError(f"{what} {str(p)!r}: directory {str(parent)!r} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {str(p)!r}: directory {str(parent)!r} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{what} {str(p)!r} exists and is not writable")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A context manager: a unique temporary path beside `path`, renamed onto `path` when the
    block ends without an exception, removed otherwise. For writers that want a file name
    (numpy, matplotlib, netCDF).

    Parameters
    ----------
    path : str or os.PathLike
        The target file.

    Yields
    ------
    pathlib.Path
        The temporary path to write. Its bytes are synced to disk before the rename, and the
        file gets the mode a plain `open()` would give it (`0o666` masked by the umask).

    Examples
    --------
    >>> import numpy as np, tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "a.npy"
    >>> with atomic_path(target) as tmp:
    ...     np.save(tmp, np.arange(3))
    >>> np.load(target).tolist()
    [0, 1, 2]
    """
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{target.suffix}", dir=target.parent or ".")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:  # the bytes reach the disk before the rename makes them visible
            os.fsync(fh.fileno())
        # mkstemp creates 0600; a result file gets the mode a plain open() would give it
        os.chmod(tmp_path, 0o666 & ~_UMASK)
        os.replace(tmp_path, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        raise


def _read_umask() -> int:
    mask = os.umask(0)  # the only portable way to read it: set and restore at once (at import,
    os.umask(mask)  # before any thread of ours can create a file in between)
    return mask


#: The process's umask when casmom was imported: the mode a result file gets is 0666 & ~umask.
_UMASK = _read_umask()


def atomic_write(path: str | os.PathLike, data: str | bytes | Callable[[Path], None]) -> Path:
    """Write a file atomically (through [`atomic_path`][casmom.files.atomic_path]).

    Parameters
    ----------
    path : str or os.PathLike
        The target file.
    data : str or bytes or callable
        Text (written as UTF-8), bytes, or a function that writes a given `pathlib.Path`.

    Returns
    -------
    pathlib.Path
        `path`.
    """
    with atomic_path(path) as tmp:
        if callable(data):
            data(tmp)
        elif isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data, encoding="utf-8")
    return Path(path)
