"""Checkpoints of a sweep: one ``.npz`` per finished chunk, next to the result file.

For a result file ``FILE`` (``study.nc``) the chunks live in the directory
``FILE.parts/`` (``study.nc.parts/``)::

    manifest.json        what sweep this is: a hash per part of its definition
    chunk_000000.npz     status, messages and values of the points of chunk 0
    ...

A chunk file is written under a temporary name and renamed into place
(``os.replace`` is atomic on POSIX), so a run killed at any moment leaves only whole
chunk files: the same call resumes, loads them and computes the others.  The manifest
records a SHA-256 per part of the definition (model, grid, outputs, times, solver,
chunking); opening the store for a different sweep is a ``ValueError`` naming the parts
that differ, before any work.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["ChunkStore", "parts_directory", "stored_chunk_size"]

_CHUNK = re.compile(r"^chunk_(\d{6,})\.npz$")
_FORMAT = "casmom-sweep-checkpoint/1"


def parts_directory(path: str | os.PathLike) -> Path:
    """The checkpoint directory of result file ``path``: ``path`` + ``'.parts'``."""
    p = Path(path)
    return p.with_name(p.name + ".parts")


class ChunkStore:
    """Open (or create) the checkpoint directory of result file ``path`` for the sweep
    whose definition hashes are ``fingerprint`` (name -> hex digest)."""

    def __init__(self, path: str | os.PathLike, fingerprint: dict[str, str], *, nchunks: int, chunk_size: int):
        self.path = Path(path)
        self.directory = parts_directory(self.path)
        self.fingerprint = dict(fingerprint)
        self.nchunks = int(nchunks)
        manifest = self.directory / "manifest.json"
        if manifest.exists():
            try:
                stored = json.loads(manifest.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ValueError(
                    f"the checkpoint manifest {manifest} is unreadable ({exc}); delete the directory "
                    f"{self.directory} to start this sweep afresh"
                ) from exc
            old = stored.get("fingerprint", {})
            differ = sorted(k for k in set(old) | set(self.fingerprint) if old.get(k) != self.fingerprint.get(k))
            if stored.get("format") != _FORMAT or differ:
                raise ValueError(
                    f"{self.path}: its checkpoint {self.directory} belongs to a different sweep (differs in: "
                    f"{', '.join(differ) or 'format'}); use another output file, or delete {self.directory} "
                    f"to discard the finished chunks of the other sweep"
                )
        else:
            self.directory.mkdir(parents=True, exist_ok=True)
            _atomic_write_text(
                manifest,
                json.dumps(
                    {
                        "format": _FORMAT,
                        "fingerprint": self.fingerprint,
                        "nchunks": self.nchunks,
                        "chunk_size": int(chunk_size),
                    },
                    indent=2,
                ),
            )

    def finished(self) -> set[int]:
        """Indices of the chunks on disk (whole files only: partial ones never get a final name)."""
        out = set()
        for entry in os.scandir(self.directory):
            m = _CHUNK.match(entry.name)
            if m and int(m.group(1)) < self.nchunks:
                out.add(int(m.group(1)))
        return out

    def chunk_path(self, k: int) -> Path:
        return self.directory / f"chunk_{k:06d}.npz"

    def save(self, k: int, arrays: dict[str, np.ndarray], messages: dict[int, str]) -> Path:
        """Write chunk ``k`` atomically: ``arrays`` plus the messages as JSON."""
        target = self.chunk_path(k)
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f".chunk_{k:06d}.", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays, _messages=np.array(json.dumps({str(i): m for i, m in messages.items()})))
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return target

    def load(self, k: int) -> tuple[dict[str, np.ndarray], dict[int, str]]:
        """Arrays and messages of chunk ``k``."""
        path = self.chunk_path(k)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files if name != "_messages"}
                messages = {int(i): m for i, m in json.loads(str(data["_messages"])).items()}
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(
                f"checkpoint chunk {path} is unreadable ({exc}); delete that file and run the same "
                f"command again to recompute only that chunk"
            ) from exc
        return arrays, messages


def stored_chunk_size(path: str | os.PathLike) -> int | None:
    """The chunk size recorded by an existing checkpoint of result file ``path``, so that
    resuming with the default chunking reuses it (whatever the backend's size now)."""
    manifest = parts_directory(path) / "manifest.json"
    try:
        value = json.loads(manifest.read_text()).get("chunk_size")
    except (OSError, json.JSONDecodeError):
        return None
    return int(value) if isinstance(value, int) and value > 0 else None


def _atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)
