"""Compile CasADi-generated C with the system compiler, cached on disk, and load it back.

Used by ``Cvodes(compiled=True)``: the moment right-hand side ``(t, m, p) -> dm/dt`` and
its full Jacobian are code-generated into one C file, compiled into a shared library
under the cache directory, and loaded with :func:`casadi.external`.  The library is
named by the SHA-256 of the generated source and of the compiler flags, so the same
system reuses it in later processes (and sweep workers) without calling the compiler.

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

import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import casadi as ca

__all__ = [
    "CompileError",
    "CompilerNotFoundError",
    "cache_directory",
    "compile_c",
    "compiled_dae",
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

    Raises :class:`CompilerNotFoundError` naming what was tried and the fix.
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
    string) and return ``output``; raise :class:`CompileError` with the diagnostics."""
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


def cache_directory(cache_dir: str | os.PathLike | None = None) -> Path:
    """Where compiled libraries live: ``cache_dir``, else ``$CASMOM_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/casmom``, else ``~/.cache/casmom``; created if missing."""
    if cache_dir is None:
        env = os.environ.get("CASMOM_CACHE_DIR")
        if env:
            cache_dir = env
        else:
            base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
            cache_dir = os.path.join(base, "casmom")
    path = Path(cache_dir) / "compiled"
    path.mkdir(parents=True, exist_ok=True)
    return path


def shared_library(
    source: str,
    *,
    stem: str,
    cache_dir: str | os.PathLike | None = None,
    flags: Sequence[str] = SHARED_FLAGS,
) -> Path:
    """Compile C ``source`` into a shared library in the cache, unless one built from the
    same source with the same flags is already there; return its path.

    The key is ``sha256(source, flags, machine)``: the compiler is not part of it, so a
    cached library is found without a compiler.  The library is written under a
    temporary name and renamed into place, so concurrent processes never load a
    half-written file.
    """
    key = hashlib.sha256("\0".join([source, " ".join(flags), platform.machine()]).encode()).hexdigest()
    directory = cache_directory(cache_dir)
    lib = directory / f"{stem}_{key[:32]}.so"
    if lib.exists():
        return lib
    compiler = find_compiler()
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
        src = Path(tmp) / f"{stem}.c"
        src.write_text(source)
        out = compile_c([src], Path(tmp) / lib.name, compiler=compiler, flags=flags)
        os.replace(out, lib)
    (directory / f"{lib.stem}.c").write_text(source)  # kept for inspection only
    return lib


def compiled_rhs(rhs_function: ca.Function, cache: dict, *, cache_dir: str | os.PathLike | None = None) -> ca.Function:
    """A moment right-hand side ``(t, m, p) -> dm/dt`` as a compiled :func:`casadi.external`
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
        lib = shared_library(cg.dump(), stem=name, cache_dir=cache_dir)
        cache[key] = ca.external(name, str(lib))
    return cache[key]


def compiled_dae(rhs_function: ca.Function, cache: dict, *, stepper: bool = False) -> dict:
    """CVODES DAE dict whose ``ode`` calls the compiled right-hand side.

    ``stepper=False``: ``dm/dt = rhs(t, m, p)``.  ``stepper=True``: the one-interval form
    used to localize failures, ``dm/dtau = h rhs(t0 + h tau, m, p)`` for ``tau in [0, 1]``
    with parameters ``(p, t0, h)``.
    """
    f = compiled_rhs(rhs_function, cache)
    m = ca.MX.sym("m", rhs_function.size1_in(1))
    p = ca.MX.sym("p", rhs_function.size1_in(2))
    if not stepper:
        t = ca.MX.sym("t")
        return {"t": t, "x": m, "p": p, "ode": f(t, m, p)}
    tau = ca.MX.sym("tau")
    t0 = ca.MX.sym("t0")
    h = ca.MX.sym("h")
    return {"t": tau, "x": m, "p": ca.vertcat(p, t0, h), "ode": h * f(t0 + h * tau, m, p)}


def _renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under another name (the C symbol); an SX function stays flat SX."""
    args = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return ca.Function(name, args, f.call(args), f.name_in(), f.name_out())
