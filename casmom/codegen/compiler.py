"""Compile CasADi-generated C with the system compiler, cached on disk, and load it back.

Used by ``Cvodes(compiled=True)``: the moment right-hand side ``(t, m, p) -> dm/dt`` and
its full Jacobian are code-generated into one C file, compiled into a shared library
under the cache directory, and loaded with `casadi.external`.  The library is
named by the SHA-256 of the generated source, the full compiler command line and the
compiler's version, so the same system reuses it in later processes (and sweep workers)
without compiling again.  The cache is private (0700, the user's own, refused when
others can write it) and every library's hash is checked before it is loaded.

Why the Jacobian: CasADi's CVODES interface differentiates its right-hand side when it
builds the integrator (even for Adams with functional iteration), and an ``external``
Function has derivatives only if the library exports ``jac_<name>`` with CasADi's
Jacobian signature ``(inputs..., nominal outputs...) -> (d out_i / d in_j ...)``;
``Function.jacobian()`` produces exactly that function.

Why not CasADi's ``jit`` option: its ``shell`` compiler runs a command string through
the shell and compiles in a temporary directory on every construction; here the
compiler is called with an argument list and the result is cached by content.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import platform
import shlex
import shutil
import stat
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import casadi as ca

from ..files import atomic_write

__all__ = [
    "CompileError",
    "CompilerNotFoundError",
    "UnsafeCacheError",
    "cache_directory",
    "compiler_identity",
    "library_key",
    "load_library",
    "compile_c",
    "compiled_function",
    "compiled_rhs",
    "find_compiler",
    "shared_library",
]

#: Flags for the in-process library: portable (no -march=native, since a cache
#: directory may be shared between machines) and without -ffast-math, which would change
#: the floating-point results against CasADi's virtual machine.
SHARED_FLAGS = ("-std=c99", "-O2", "-fPIC", "-shared")

_CANDIDATES = ("cc", "gcc", "clang")


class CompilerNotFoundError(RuntimeError):
    """No C compiler could be found (``$CC``, else ``cc``/``gcc``/``clang`` on ``PATH``)."""


class CompileError(RuntimeError):
    """The C compiler ran and failed; the message holds its command and diagnostics."""


def find_compiler() -> list[str]:
    """The C compiler as an argument list: ``$CC`` split like a shell word list (so
    ``CC="ccache gcc"`` works, without any shell running it), else the first of
    ``cc``, ``gcc``, ``clang`` found on ``PATH``.

    Raises `CompilerNotFoundError` naming what was tried and the fix.
    """
    cc = os.environ.get("CC", "").strip()
    if cc:
        argv = shlex.split(cc)
        exe = shutil.which(argv[0])
        if exe is None:
            raise CompilerNotFoundError(
                f"the C compiler {argv[0]!r} named by the environment variable CC={cc!r} was not found; "
                f"set CC to an installed compiler (e.g. CC=gcc or CC=/usr/bin/cc), or unset CC to "
                f"use cc/gcc/clang from PATH"
            )
        return [exe, *argv[1:]]
    for name in _CANDIDATES:
        exe = shutil.which(name)
        if exe is not None:
            return [exe]
    raise CompilerNotFoundError(
        f"no C compiler found: CC is not set and none of {list(_CANDIDATES)} is on PATH; install one "
        f"(e.g. 'apt-get install gcc') or set CC to the compiler's path"
    )


def compile_c(
    sources: Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    flags: Sequence[str] = SHARED_FLAGS,
    libs: Sequence[str] = ("-lm",),
    compiler: Sequence[str] | None = None,
) -> Path:
    """Run ``compiler flags -o output sources libs`` as an argument list (never a shell
    string) and return ``output``; raise `CompileError` with the diagnostics."""
    argv = [*(compiler or find_compiler()), *flags, "-o", os.fspath(output), *map(os.fspath, sources), *libs]
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        diag = (proc.stderr or proc.stdout).strip().splitlines()
        shown = "\n".join(diag[:40]) + ("\n..." if len(diag) > 40 else "")
        raise CompileError(
            f"C compilation failed (exit status {proc.returncode}) running {argv}:\n{shown}\n"
            f"check the compiler (CC) and its flags"
        )
    return Path(output)


class UnsafeCacheError(RuntimeError):
    """A compile-cache directory that another user could write (or that is not ours):
    a library found there could run anyone's code, so it is never used."""


def _check_private(path: Path, what: str) -> None:
    """``path`` must be a directory owned by this user and not group- or world-writable."""
    st = path.lstat()
    if not stat.S_ISDIR(st.st_mode):
        raise UnsafeCacheError(
            f"{what} {path} is not a directory (a symlink or a file); remove it or set CASMOM_CACHE_DIR"
        )
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise UnsafeCacheError(
            f"{what} {path} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()}): libraries in it "
            f"could be anyone's code; use a directory of your own (CASMOM_CACHE_DIR=...)"
        )
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise UnsafeCacheError(
            f"{what} {path} is group- or world-writable (mode {stat.S_IMODE(st.st_mode):o}): another user could "
            f"plant a library there; run `chmod 700 {shlex.quote(str(path))}`, or use another CASMOM_CACHE_DIR"
        )


def _private_directory(path: Path, what: str) -> Path:
    """Create ``path`` (mode 0700, its missing parents too) or check the existing one."""
    if not path.exists():
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(path, 0o700)  # whatever the umask
    _check_private(path, what)
    return path


def cache_directory(cache_dir: str | os.PathLike | None = None) -> Path:
    """Where compiled libraries live: ``cache_dir``, else ``$CASMOM_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/casmom``, else ``~/.cache/casmom``; its ``compiled/`` folder.

    Both the base folder and ``compiled/`` are created with mode 0700 and must be owned
    by the user and not group- or world-writable (`UnsafeCacheError` otherwise).
    When the default location cannot be created or written (a read-only home), a private
    directory of this process is used instead (``tempfile.mkdtemp``: an unpredictable
    name, mode 0700), never a fixed shared path."""
    explicit = cache_dir is not None or bool(os.environ.get("CASMOM_CACHE_DIR"))
    if cache_dir is None:
        env = os.environ.get("CASMOM_CACHE_DIR")
        if env:
            cache_dir = env
        else:
            base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
            cache_dir = os.path.join(base, "casmom")
    base = Path(cache_dir)
    try:
        _private_directory(base, "the compile cache directory")
        path = _private_directory(base / "compiled", "the compile cache directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError(f"{path} is not writable")
        return path
    except OSError:
        if explicit:
            raise
        return _fallback_directory()


_FALLBACK: list[Path] = []  # this process's private fallback cache (created at most once)


def _fallback_directory() -> Path:
    if not _FALLBACK or not _FALLBACK[0].is_dir():
        _FALLBACK[:] = [Path(tempfile.mkdtemp(prefix="casmom-cache-"))]  # mode 0700, unpredictable name
    _check_private(_FALLBACK[0], "the fallback compile cache")
    return _FALLBACK[0]


@functools.lru_cache(maxsize=16)
def _compiler_identity(argv: tuple[str, ...], exe_stat: tuple[int, int, int]) -> str:
    """``argv --version`` (its whole output): the compiler's version, part of the cache key."""
    try:
        proc = subprocess.run([*argv, "--version"], capture_output=True, text=True, check=False, timeout=60)
    except (OSError, subprocess.SubprocessError) as exc:
        raise CompilerNotFoundError(f"the C compiler {list(argv)} could not be run ({exc}); check CC") from exc
    return f"{proc.returncode}\n{proc.stdout}\n{proc.stderr}"


def compiler_identity(compiler: Sequence[str]) -> str:
    """What identifies ``compiler`` in the cache key: its resolved path, the file's size
    and modification time, and the text of ``compiler --version``."""
    exe = os.path.realpath(compiler[0])
    st = os.stat(exe)
    return f"{exe}\n" + _compiler_identity(tuple(compiler), (st.st_size, st.st_mtime_ns, st.st_ino))


def library_key(
    source: str, *, flags: Sequence[str] = SHARED_FLAGS, libs: Sequence[str] = ("-lm",),
    compiler: Sequence[str] | None = None,
) -> str:
    """The cache key of a library: SHA-256 of the source, the full compiler command line
    (the compiler with the words of ``$CC``, the flags and the libraries), the compiler's
    identity (`compiler_identity`: its version) and the machine."""
    compiler = list(compiler or find_compiler())
    parts = [source, "\0".join(compiler), "\0".join(flags), "\0".join(libs), compiler_identity(compiler),
             platform.machine(), _RECORD_FORMAT]
    return hashlib.sha256("\1".join(parts).encode()).hexdigest()


_RECORD_FORMAT = "casmom-compiled-library/1"


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _record_path(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def _verified(lib: Path, key: str) -> bool:
    """True iff ``lib`` is the library recorded for ``key``: the record beside it (written
    when it was built) names the key and the SHA-256 of exactly these bytes."""
    try:
        record = json.loads(_record_path(lib).read_text())
        return (
            isinstance(record, dict)
            and record.get("format") == _RECORD_FORMAT
            and record.get("key") == key
            and record.get("sha256") == _file_sha256(lib)
        )
    except (OSError, ValueError):
        return False


def shared_library(
    source: str,
    *,
    stem: str,
    cache_dir: str | os.PathLike | None = None,
    flags: Sequence[str] = SHARED_FLAGS,
    rebuild: bool = False,
) -> Path:
    """Compile C ``source`` into a shared library in the cache, unless the library built
    from the same source by the same compiler command is already there and intact;
    return its path.

    The key is `library_key` (source, full compiler command line incl. ``$CC``,
    compiler version, machine): finding a cached library therefore needs the compiler
    (to ask its version), but never calls it to compile.  When a library is built, the
    SHA-256 of its bytes is recorded beside it (``<lib>.sha256``); before a cached one is
    returned its bytes are hashed again and compared, so a truncated, replaced or planted
    file is rebuilt, never loaded (a warning says so).  ``rebuild=True`` rebuilds in any
    case (for a library that failed to load).  Libraries are written under a temporary
    name and renamed into place, so concurrent processes never load a half-written file;
    a rebuild gives the file a new inode, so processes that have the old one mapped keep it.
    """
    compiler = find_compiler()
    key = library_key(source, flags=flags, compiler=compiler)
    directory = cache_directory(cache_dir)
    lib = directory / f"{stem}_{key[:32]}.so"
    if lib.exists() and not rebuild:
        if _verified(lib, key):
            return lib
        warnings.warn(
            f"the cached library {lib} does not match the hash recorded when it was built (truncated, "
            f"replaced or planted); rebuilding it", RuntimeWarning, stacklevel=2,
        )
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
        src = Path(tmp) / f"{stem}.c"
        src.write_text(source)
        out = compile_c([src], Path(tmp) / lib.name, compiler=compiler, flags=flags)
        digest = _file_sha256(out)
        # The record first: a library without a matching record is never used.
        atomic_write(_record_path(lib), json.dumps({"format": _RECORD_FORMAT, "key": key, "sha256": digest}))
        os.replace(out, lib)
    atomic_write(directory / f"{lib.stem}.c", source)  # kept for inspection only
    return lib


def load_library(
    source: str, load, *, stem: str, cache_dir: str | os.PathLike | None = None, flags: Sequence[str] = SHARED_FLAGS
):
    """``load(path)`` of the cached library of ``source`` (`shared_library`); when
    loading fails (``OSError``/``RuntimeError``), the library is rebuilt once and loaded
    again, so a damaged cache file never stops a run."""
    lib = shared_library(source, stem=stem, cache_dir=cache_dir, flags=flags)
    try:
        return load(lib)
    except (OSError, RuntimeError) as exc:
        warnings.warn(f"loading the cached library {lib} failed ({exc}); rebuilding it", RuntimeWarning, stacklevel=2)
        return load(shared_library(source, stem=stem, cache_dir=cache_dir, flags=flags, rebuild=True))


def compiled_rhs(rhs_function: ca.Function, cache: dict, *, cache_dir: str | os.PathLike | None = None) -> ca.Function:
    """A moment right-hand side ``(t, m, p) -> dm/dt`` as a compiled `casadi.external`
    Function, with its Jacobian (so CasADi can differentiate it).

    Built once and kept in ``cache`` (a system's ``cache.compiled``), keyed by ``cache_dir``.
    """
    key = None if cache_dir is None else os.fspath(cache_dir)
    if key not in cache:
        name = "casmom_rhs"
        rhs = _renamed(rhs_function, name)
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(rhs)
        cg.add(rhs.jacobian())  # named jac_casmom_rhs: what external() looks up
        cache[key] = load_library(cg.dump(), lambda lib: ca.external(name, str(lib)), stem=name, cache_dir=cache_dir)
    return cache[key]


def compiled_function(fn: ca.Function, name: str, *, required: bool = False) -> ca.Function:
    """``fn`` (an SX Function, or an MX map of SX ones: a solve's tests) as compiled C, cached
    on disk by its source like the compiled right-hand side: the same operations at about a
    tenth of their cost in CasADi's virtual machine.  ``fn`` itself where it cannot be compiled
    (it only saves time), unless ``required``."""
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    cg.add(_renamed(fn, name))
    try:
        return load_library(cg.dump(), lambda lib: ca.external(name, str(lib)), stem=name)
    except (CompileError, CompilerNotFoundError, UnsafeCacheError, OSError):
        if required:
            raise
        return fn


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (the C symbol); an SX function stays flat SX."""
    args = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return ca.Function(name, args, f.call(args), f.name_in(), f.name_out())
