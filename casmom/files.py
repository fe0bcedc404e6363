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
import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from .status import Status

__all__ = [
    "check_writable", "atomic_path", "atomic_write", "ResultFields", "read_npz", "npz_arrays", "write_npz", "jsonable",
]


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


# -- reading results back: every field checked, the file named --------------------------------
class ResultFields:
    """The fields of a result read back (from JSON, npz or a dict), each checked where it is
    read: a missing key, a value that is not an array of numbers, or an array of another shape
    is a ValueError naming the source (the file), the field and the shape expected."""

    def __init__(self, source: str):
        self.source = source

    def mapping(self, d, field: str) -> Mapping:
        if not isinstance(d, Mapping):
            where = f"field {field!r}" if field else "the top level"
            raise ValueError(f"{self.source}: {where} must be an object of named fields (as to_dict() writes), "
                             f"got {type(d).__name__}")
        return d

    def take(self, d: Mapping, key: str, field: str):
        if key not in d:
            raise ValueError(f"{self.source}: missing field {field!r}; the result files of to_json / to_npz "
                             f"have it (was the file written by another program, or edited?)")
        return d[key]

    def array(self, d: Mapping, key: str, field: str, dims: tuple[tuple[str, int | None], ...]) -> np.ndarray:
        """`d[key]` as a float array whose shape matches `dims` (label, size or None: any size)."""
        v = self.take(d, key, field)
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{self.source}: field {field!r} is not an array of numbers (ragged rows or "
                             f"non-numeric entries)") from None
        if a.ndim != len(dims) or any(size not in (None, got) for (_, size), got in zip(dims, a.shape, strict=True)):
            labels = ", ".join(label for label, _ in dims)
            sizes = ", ".join("any" if size is None else str(size) for _, size in dims)
            legend = "; ".join(_DIMS[label] for label in dict(dims) if label in _DIMS)
            raise ValueError(f"{self.source}: field {field!r} has shape {a.shape}, expected ({labels}) = ({sizes})"
                             f"{' (' + legend + ')' if legend else ''}")
        return a

    def number(self, d: Mapping, key: str, field: str, default: float = np.nan) -> float:
        v = d.get(key, default)
        try:
            return float(np.nan if v is None else v)
        except (TypeError, ValueError):
            raise ValueError(f"{self.source}: field {field!r} must be a number, got {v!r}") from None

    def status(self, d: Mapping) -> Status:
        v = d.get("status", "success")
        try:
            return Status(v)
        except ValueError:
            raise ValueError(f"{self.source}: field 'status' is {v!r}, not one of {[s.value for s in Status]}") \
                from None

    def state_names(self, d: Mapping) -> tuple[str, ...] | None:
        names = d.get("state_names")
        if names is None:
            return None
        if isinstance(names, str) or not all(isinstance(nm, str) for nm in names):
            raise ValueError(f"{self.source}: field 'state_names' must be a list of names, got {names!r}")
        return tuple(names)

    def history(self, d: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
        """`t (nt,)`, `mean (nt, n)`, `cov (nt, n, n)` and the state names, checked together."""
        self.mapping(d, "")
        t = self.array(d, "t", "t", (("nt", None),))
        names = self.state_names(d)
        mean = self.array(d, "mean", "mean", (("nt", t.size), ("n", None if names is None else len(names))))
        n = mean.shape[1]
        cov = self.array(d, "cov", "cov", (("nt", t.size), ("n", n), ("n", n)))
        return t, mean, cov, tuple(f"x{i}" for i in range(n)) if names is None else names

    def invariants(self, d: Mapping, nt: int, fields: tuple[str, ...]) -> dict[str, dict[str, np.ndarray]]:
        """`{U: {field: (nt, ...)}}` of `d['invariants']`: each of `fields` required, any
        further series (an extra) of `nt` rows."""
        out = {}
        for name, v in self.mapping(d.get("invariants", {}), "invariants").items():
            self.mapping(v, f"invariants.{name}")
            series = {q: self.array(v, q, f"invariants.{name}.{q}", (("nt", nt),)) for q in fields}
            for q, val in v.items():
                if q not in series:
                    a = np.asarray(val, dtype=float) if _numeric(val) else None
                    if a is None or a.ndim == 0 or a.shape[0] != nt:
                        raise ValueError(f"{self.source}: field 'invariants.{name}.{q}' must be a series of nt = "
                                         f"{nt} rows (one per time in 't'), got {np.shape(val)}")
                    series[q] = a
            out[name] = series
        return out


#: What the dimensions of a result's arrays count, for the messages of `ResultFields.array`.
_DIMS = {"nt": "nt: the times in 't'", "n": "n: the states", "k": "k: the mixture components in 'weight'"}


def _numeric(v) -> bool:
    try:
        np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return False
    return True


def read_npz(path: str | Path, who: str) -> tuple[dict, str]:
    """The nested dict of `to_dict()` from an `.npz` file written by a result's `to_npz`
    (array `a:b:c` is `d['a']['b']['c']`; the JSON text `meta` holds the rest), and the
    source label for messages.

    Raises
    ------
    FileNotFoundError
        For a file that does not exist (or a directory).
    ValueError
        For a file that is not such an `.npz` (naming it).
    """
    p = Path(path)
    source = f"{who}.from_npz({str(p)!r})"
    if not p.is_file():
        what = "is a directory, not a file" if p.is_dir() else "does not exist"
        raise FileNotFoundError(f"{who}.from_npz: {str(p)!r} {what}; pass the path of a file written by "
                                f"{who}.to_npz")
    try:
        data = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{source}: not an .npz file written by {who}.to_npz ({exc}); a truncated file?") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{source}: a single .npy array, not an .npz file written by {who}.to_npz")
    try:
        with data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{source}: an array of the file cannot be read ({exc}); a truncated file?") from None
    if "meta" not in arrays:
        raise ValueError(f"{source}: missing the array 'meta' (the JSON text to_npz writes); not a casmom result")
    try:
        d = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: the array 'meta' is not valid JSON ({exc.msg})") from None
    for key, a in arrays.items():
        *parents, leaf = key.split(":")
        node = d
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"{source}: array {key!r} clashes with the field {part!r}")
        node[leaf] = a
    return d, source


def npz_arrays(d: Mapping, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays of a `to_dict()`-shaped mapping, named by their path joined with `:`
    (`invariants:K:mean`): distinct for distinct paths, since no name in a path holds a `:`
    (invariant names are identifiers)."""
    out = {}
    for k, v in d.items():
        if ":" in str(k):
            raise ValueError(f"to_npz: the name {k!r} holds ':', which separates the parts of an array's name")
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(npz_arrays(v, key + ":"))
        else:
            out[key] = np.asarray(v)
    return out


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray], meta: Mapping) -> None:
    """``arrays`` and the JSON text of ``meta`` (as the array ``meta``) into the ``.npz`` file
    ``path``, atomically: the one writer of every result's ``to_npz``."""

    path = check_writable(path, what="npz file")

    def write(tmp: Path) -> None:  # into an open file, so numpy adds no ".npz" to the temporary name
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, meta=np.array(json.dumps(meta)))

    atomic_write(path, write)


def jsonable(obj):
    """`obj` with numpy arrays and scalars turned into lists and Python numbers, recursively
    (mappings get string keys): what `json.dumps` accepts.

    Examples
    --------
    >>> import numpy as np
    >>> jsonable({1: np.arange(2), "x": np.float64(0.5)})
    {'1': [0, 1], 'x': 0.5}
    """
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj
