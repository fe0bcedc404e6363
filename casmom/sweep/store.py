"""Checkpoints of a sweep: one ``.npz`` per finished chunk, next to the result file.

For a result file ``FILE`` (``study.nc``) the chunks live in the directory
``FILE.parts/`` (``study.nc.parts/``)::

    manifest.json        what sweep this is: a hash per part of its definition
    chunk_000000.npz     status, messages and values of the points of chunk 0
    ...

Every file is written with [`atomic_write`][casmom.files.atomic_write] / ``atomic_path`` (a
unique temporary name in the directory, renamed into place), so a run killed at any
moment leaves only whole files: the same call resumes, loads them and computes the
others.  The manifest records a SHA-256 per part of the definition (model, grid,
outputs, times, solver, chunking); opening the store for a different sweep is a
``ValueError`` naming the parts that differ, before any work.

A chunk cannot lie: each file carries, beside its arrays, the digest of the sweep's
whole fingerprint, its chunk index, its point range and the shape of every array, and
all of it is checked on load, together with the range of the status codes.  A chunk
that fails to load or to check (truncated, empty, from another sweep, renamed or
swapped with another chunk, codes out of range) is recomputed, with a warning naming
the file.  So leftover chunks of another sweep beside a missing manifest are never
loaded into a new one.

One sweep at a time writes a store: `ChunkStore` holds an exclusive
``flock`` on the checkpoint directory while it is open; a second sweep on the same
store stops at once with `StoreInUseError` ("store in use").  (Where the file
system has no ``flock``, an exclusive-create lock file ``.lock`` does the same and is
removed on close.)
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np

from ..files import atomic_path, atomic_write
from ..status import SWEEP_CODES

try:  # POSIX; elsewhere the lock file below is used
    import fcntl
except ImportError:  # pragma: no cover - not on Linux
    fcntl = None

__all__ = ["ChunkStore", "StoreInUseError", "parts_directory", "stored_chunk_size", "sweep_id"]

_CHUNK = re.compile(r"^chunk_(\d{6,})\.npz$")
_FORMAT = "casmom-sweep-checkpoint/2"
_META = "_chunk"  # the record each chunk file carries about itself
_MESSAGES = "_messages"


class StoreInUseError(ValueError):
    """Another sweep holds the checkpoint directory of the same result file."""


def parts_directory(path: str | os.PathLike) -> Path:
    """The checkpoint directory of result file ``path``: ``path`` + ``'.parts'``."""
    p = Path(path)
    return p.with_name(p.name + ".parts")


def sweep_id(fingerprint: dict[str, str]) -> str:
    """One SHA-256 over every part of the fingerprint: what each chunk file records."""
    return hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()


class ChunkStore:
    """Open (or create) the checkpoint directory of result file ``path`` for the sweep
    whose definition hashes are ``fingerprint`` (name -> hex digest); holds the store's
    lock until `close` (also a context manager)."""

    def __init__(self, path: str | os.PathLike, fingerprint: dict[str, str], *, nchunks: int, chunk_size: int):
        self.path = Path(path)
        self.directory = parts_directory(self.path)
        self.fingerprint = dict(fingerprint)
        self.sweep = sweep_id(self.fingerprint)
        self.nchunks = int(nchunks)
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(
                f"{self.path}: its checkpoint directory {self.directory} exists and is not a directory; "
                f"remove it or use another output file"
            )
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock_fd: int | None = None
        self._lock_file: Path | None = None
        self._lock()
        try:
            self._remove_stale_temporaries()
            self._open_manifest(int(chunk_size))
        except BaseException:
            self.close()
            raise

    # -- the lock --------------------------------------------------------------------------------
    def _lock(self) -> None:
        in_use = StoreInUseError(
            f"store in use: another sweep is writing {self.directory} (the checkpoint of {self.path}) now; "
            f"wait for it to finish (then the same call loads its chunks), or use another output file"
        )
        if fcntl is not None:
            fd = os.open(self.directory, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise in_use from None
            except OSError as exc:  # no flock on this file system: the lock file instead
                os.close(fd)
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                    raise
            else:
                self._lock_fd = fd
                return
        lock = self.directory / ".lock"
        try:
            os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            raise StoreInUseError(f"{in_use} (lock file {lock}: delete it if no sweep is running)") from None
        self._lock_file = lock

    def close(self) -> None:
        """Release the store's lock."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None
        if self._lock_file is not None:
            with contextlib.suppress(FileNotFoundError):
                self._lock_file.unlink()
            self._lock_file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # a store dropped without close() still releases its lock
        with contextlib.suppress(Exception):
            self.close()

    def _remove_stale_temporaries(self) -> None:
        """Temporary files of a writer that was killed mid-write (``.chunk_*.tmp.npz``,
        ``.manifest.json.*``): under the lock no other writer is running, so they are stale."""
        for entry in os.scandir(self.directory):
            name = entry.name
            if (name.startswith(".chunk_") and name.endswith(".tmp.npz")) or name.startswith(".manifest.json."):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)

    # -- the manifest ----------------------------------------------------------------------------
    def _open_manifest(self, chunk_size: int) -> None:
        manifest = self.directory / "manifest.json"
        if manifest.exists():
            try:
                stored = json.loads(manifest.read_text())
                if not isinstance(stored, dict):
                    raise ValueError(f"expected a JSON object, got {type(stored).__name__}")
            except (OSError, ValueError) as exc:
                raise ValueError(
                    f"the checkpoint manifest {manifest} is unreadable ({exc}); delete the directory "
                    f"{self.directory} to start this sweep afresh"
                ) from exc
            old = stored.get("fingerprint", {})
            old = old if isinstance(old, dict) else {}
            differ = sorted(k for k in set(old) | set(self.fingerprint) if old.get(k) != self.fingerprint.get(k))
            if stored.get("format") != _FORMAT or differ:
                raise ValueError(
                    f"{self.path}: its checkpoint {self.directory} belongs to a different sweep (differs in: "
                    f"{', '.join(differ) or 'format'}); use another output file, or delete {self.directory} "
                    f"to discard the finished chunks of the other sweep"
                )
            return
        # Created under the lock, atomically: a reader sees no manifest or a whole one.
        atomic_write(
            manifest,
            json.dumps(
                {
                    "format": _FORMAT,
                    "sweep": self.sweep,
                    "fingerprint": self.fingerprint,
                    "nchunks": self.nchunks,
                    "chunk_size": int(chunk_size),
                },
                indent=2,
            ),
        )

    # -- chunks ----------------------------------------------------------------------------------
    def finished(self) -> set[int]:
        """Indices of the chunk files on disk (whole files only: partial ones never get a
        final name); whether they hold what they should is checked by `load`."""
        out = set()
        for entry in os.scandir(self.directory):
            m = _CHUNK.match(entry.name)
            if m and int(m.group(1)) < self.nchunks:
                out.add(int(m.group(1)))
        return out

    def chunk_path(self, k: int) -> Path:
        return self.directory / f"chunk_{k:06d}.npz"

    def save(self, k: int, start: int, stop: int, arrays: dict[str, np.ndarray], messages: dict[int, str]) -> Path:
        """Write chunk ``k`` (points ``start <= i < stop``) atomically: ``arrays``, the
        messages as JSON, and the record `load` checks."""
        record = {
            "format": _FORMAT,
            "sweep": self.sweep,
            "index": int(k),
            "start": int(start),
            "stop": int(stop),
            "shapes": {name: list(np.shape(a)) for name, a in arrays.items()},
        }
        target = self.chunk_path(k)
        payload = {
            **arrays,
            _MESSAGES: np.array(json.dumps({str(i): m for i, m in messages.items()})),
            _META: np.array(json.dumps(record)),
        }
        with atomic_path(target) as tmp:  # its name ends in .npz: numpy adds no suffix
            np.savez(tmp, **payload)
        return target

    def load(
        self, k: int, start: int, stop: int, shapes: dict[str, tuple[int, ...]]
    ) -> tuple[dict[str, np.ndarray], dict[int, str]] | None:
        """Arrays and messages of chunk ``k`` if the file holds chunk ``k`` of this sweep
        (points ``start .. stop``, arrays of exactly ``shapes``, status codes of
        [`SWEEP_CODES`][casmom.status.SWEEP_CODES]); otherwise ``None``, with a ``RuntimeWarning``
        naming the file and why (the caller recomputes the chunk)."""
        path = self.chunk_path(k)
        try:
            arrays, messages = self._read_checked(path, k, start, stop, shapes)
        except _BadChunk as exc:
            warnings.warn(
                f"checkpoint chunk {path} is not usable ({exc}); recomputing chunk {k} (points {start} to {stop - 1})",
                RuntimeWarning,
                stacklevel=3,
            )
            return None
        return arrays, messages

    def _read_checked(self, path: Path, k: int, start: int, stop: int, shapes: dict[str, tuple[int, ...]]):
        try:
            with np.load(path, allow_pickle=False) as data:
                files = set(data.files)
                if _META not in files or _MESSAGES not in files:
                    raise _BadChunk("it carries no chunk record: not written by this version of casmom")
                record = json.loads(str(data[_META]))
                raw = json.loads(str(data[_MESSAGES]))
                held = files - {_META, _MESSAGES}
                if held != set(shapes):
                    raise _BadChunk(f"it holds the arrays {sorted(held)}, expected {sorted(shapes)}")
                arrays = {name: data[name] for name in shapes}
        except _BadChunk:
            raise
        except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile) as exc:
            raise _BadChunk(f"unreadable: {type(exc).__name__}: {exc}") from exc
        if not isinstance(record, dict):
            raise _BadChunk("its chunk record is not a JSON object")
        if record.get("format") != _FORMAT or record.get("sweep") != self.sweep:
            raise _BadChunk("it belongs to another sweep (its fingerprint differs)")
        if (record.get("index"), record.get("start"), record.get("stop")) != (k, start, stop):
            raise _BadChunk(
                f"it holds chunk {record.get('index')} (points {record.get('start')} to {record.get('stop')}), "
                f"expected chunk {k} (points {start} to {stop})"
            )
        for name, shape in shapes.items():
            got = arrays[name].shape
            if tuple(got) != tuple(shape) or list(record.get("shapes", {}).get(name, [])) != list(shape):
                raise _BadChunk(f"array {name!r} has shape {got}, expected {tuple(shape)}")
            if name != "status" and arrays[name].dtype != np.float64:
                raise _BadChunk(f"array {name!r} has dtype {arrays[name].dtype}, expected float64")
        status = arrays.get("status")
        if status is not None:
            if status.dtype.kind not in "iu":
                raise _BadChunk(f"status codes of dtype {status.dtype}, expected integers")
            if status.size and (status.min() < 0 or status.max() >= len(SWEEP_CODES)):
                raise _BadChunk(
                    f"status codes {sorted(set(status.tolist()))} out of range 0..{len(SWEEP_CODES) - 1}"
                )
        if not isinstance(raw, dict):
            raise _BadChunk("its messages are not a JSON object")
        try:
            messages = {int(i): str(m) for i, m in raw.items()}
        except ValueError as exc:
            raise _BadChunk(f"message keys are not point indices: {exc}") from exc
        if any(not 0 <= i < stop - start for i in messages):
            raise _BadChunk(f"messages for points outside 0..{stop - start - 1}")
        return arrays, messages


class _BadChunk(Exception):
    """Why a chunk file is not used (internal: `ChunkStore.load` turns it into a warning)."""


def stored_chunk_size(path: str | os.PathLike) -> int | None:
    """The chunk size recorded by an existing checkpoint of result file ``path``, so that
    resuming with the default chunking reuses it (whatever the backend's size now)."""
    manifest = parts_directory(path) / "manifest.json"
    try:
        value = json.loads(manifest.read_text()).get("chunk_size")
    except (OSError, ValueError, AttributeError):
        return None
    return int(value) if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None
