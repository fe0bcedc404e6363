"""C export of a moment system: CasADi-generated C99, a fixed-step propagator, a demo.

`export_c` writes, into one directory::

    <prefix>.c, <prefix>.h   CasADi CodeGenerator output, five functions:
        <prefix>_rhs       (t, m, p)        -> dm/dt
        <prefix>_rhs_jac   (t, m, p)        -> d(dm/dt)/dm   (dense, column-major)
        <prefix>_initial   (mean0, cov0, p) -> m0            (X0 ~ N(mean0, cov0))
        <prefix>_outputs   (m)              -> (mean, cov, E[U], Var U, E[U^2] ...)
        <prefix>_step      (t0, h, m, p)    -> m(t0 + h)     (N classical RK4 steps of h/N)
    <prefix>_layout.h        sizes of m and p and the index of every entry, as macros
    main.c, Makefile         propagate one case and print the moments at the final time
    README.md                memory layout of m and p (every entry named, with units)

The propagator is CasADi's ``rk`` integrator with ``simplify=True`` (an MX Function that
CasADi can code-generate; CVODES cannot be), over ``tau in [0, 1]`` on the rescaled ODE
``dm/dtau = h rhs(t0 + h tau, m, p)`` so that ``t0`` and ``h`` are run-time arguments.
Its global error is ``O((h/N)^4)``.
"""

from __future__ import annotations

import math
import os
import re
import shlex
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ..closures import Closure, resolve_closure
from ..files import atomic_write, check_writable
from ..models import MODELS, get_case
from ..moments import MomentSystem, make_system
from .compiler import CompileError as CompileError
from .compiler import CompilerNotFoundError as CompilerNotFoundError
from .compiler import _renamed
from .templates import render_layout_h, render_main_c, render_makefile, render_readme

__all__ = [
    "ExportResult",
    "export_c",
    "export_model",
    "exported_functions",
    "c_identifier",
    "build_hint",
    "CompileError",
    "CompilerNotFoundError",
]

#: C99 keywords and a few reserved names: no generated identifier may be one of them.
C_RESERVED = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while _Bool _Complex _Imaginary main".split()
)

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")

#: The exported functions, in the order they are written, with their C suffixes.
FUNCTIONS = ("rhs", "rhs_jac", "initial", "outputs", "step")


def c_identifier(name: str) -> str:
    """``name`` made a safe C identifier: every run of characters outside
    ``[A-Za-z0-9_]`` becomes ``_``, leading/trailing ``_`` are dropped (a leading ``_``
    is reserved in C), a leading digit or a name starting with ``casadi`` (CasADi's own
    symbols) gets ``m_`` in front, and a C keyword gets ``_`` behind."""
    if not isinstance(name, str):
        raise TypeError(f"c_identifier needs a str, got {type(name).__name__}")
    s = re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_")
    s = re.sub(r"__+", "_", s)
    if not s:
        return "model"
    if s[0].isdigit() or s.lower().startswith("casadi"):
        s = "m_" + s
    if s in C_RESERVED:
        s += "_"
    return s


def _check_one_ode(closure: Closure, who: str) -> None:
    """Refuse a closure that is not solved as one moment ODE: the C code is one ODE, so a
    Gaussian mixture (components propagated together, tested and split between output times)
    would be exported as the Gaussian closure of a single component under a mixture title."""
    if not closure.one_solve:  # the capability, declared by the closure (Closure.one_solve)
        rule = getattr(closure, "rule", None)
        suggestion = f"gaussian:{rule}" if isinstance(rule, str) else "gaussian"
        component = f"--closure {suggestion}" if who.startswith("casmom ") else f"closure='{suggestion}'"
        raise ValueError(
            f"{who} exports closures solved as one moment ODE; the {closure.spec!r} closure is propagated by its "
            f"own {closure.propagator!r} propagator (a mixture splits its components between output times), so "
            f"the C code would be the Gaussian closure of one component under its name; export {component} (the "
            f"component closure) or another closure, or propagate with casmom.propagate(..., closure="
            f"{closure.spec!r})"
        )


def _check_prefix(prefix: str) -> str:
    if not isinstance(prefix, str):
        raise TypeError(f"export_c(prefix=...) must be a str, got {type(prefix).__name__}")
    bad = not _IDENT.match(prefix) or "__" in prefix or prefix in C_RESERVED or prefix.lower().startswith("casadi")
    if bad:
        raise ValueError(
            f"export_c(prefix={prefix!r}) is not usable as a C identifier prefix (letters, digits and "
            f"single underscores, starting with a letter, not a C keyword, not starting with 'casadi'); "
            f"use e.g. prefix={c_identifier(prefix)!r}"
        )
    return prefix


@dataclass(frozen=True)
class ExportResult:
    """What `export_c` wrote: the directory, the C prefix, every file's path and
    the exported C function names (``<prefix>_rhs`` ...)."""

    directory: Path
    prefix: str
    source: Path
    header: Path
    layout_header: Path
    main: Path
    makefile: Path
    readme: Path
    functions: tuple[str, ...]
    steps_per_output: int

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.source, self.header, self.layout_header, self.main, self.makefile, self.readme)

    @property
    def build_command(self) -> str:
        """The shell command that builds and runs the export (`build_hint`)."""
        return build_hint(self.directory)


def _sym_call(f: ca.Function) -> tuple[list, list]:
    """Fresh symbols for ``f``'s inputs and ``f`` applied to them (flat SX when ``f`` is SX)."""
    args = f.sx_in() if f.is_a("SXFunction") else f.mx_in()
    return args, f.call(args)


def exported_functions(system: MomentSystem, prefix: str, steps_per_output: int = 4) -> dict[str, ca.Function]:
    """The in-process CasADi Functions that `export_c` code-generates, by role
    (``'rhs'``, ``'rhs_jac'``, ``'initial'``, ``'outputs'``, ``'step'``), named
    ``<prefix>_<role>`` as in C.

    - ``rhs(t, m, p) = dm/dt`` and ``initial``: the system's own Functions, renamed.
    - ``rhs_jac(t, m, p) = d(dm/dt)/dm``, dense ``(size, size)``.
    - ``outputs(m)``: the system's output map with every output densified.
    - ``step(t0, h, m, p)``: ``m(t0 + h)`` from ``m(t0) = m`` by ``N = steps_per_output``
      classical RK4 steps of size ``h/N`` (CasADi ``rk`` with ``simplify=True``) on
      ``dm/dtau = h rhs(t0 + h tau, m, p)``, ``tau in [0, 1]``.
    """
    if not isinstance(system, MomentSystem):
        raise TypeError(
            f"export needs a casmom.MomentSystem, got {type(system).__name__}; build one with "
            f"casmom.make_system(sde, closure)"
        )
    _check_prefix(prefix)
    is_int = isinstance(steps_per_output, (int, np.integer)) and not isinstance(steps_per_output, bool)
    if not is_int or steps_per_output < 1:
        raise ValueError(
            f"steps_per_output must be a positive int (RK4 steps per output interval), got {steps_per_output!r}"
        )
    out: dict[str, ca.Function] = {}
    out["rhs"] = _renamed(system.rhs, f"{prefix}_rhs")
    (t, m, p), (dm,) = _sym_call(system.rhs)
    jac = ca.densify(ca.jacobian(dm, m))
    out["rhs_jac"] = ca.Function(f"{prefix}_rhs_jac", [t, m, p], [jac], ["t", "m", "p"], ["dm_dm"])
    out["initial"] = _renamed(system.initial, f"{prefix}_initial")
    args, outs = _sym_call(system.outputs)
    out["outputs"] = ca.Function(
        f"{prefix}_outputs", args, [ca.densify(o) for o in outs], system.outputs.name_in(), system.outputs.name_out()
    )
    out["step"] = _step_function(system, f"{prefix}_step", int(steps_per_output))
    return out


def _step_function(system: MomentSystem, name: str, steps: int) -> ca.Function:
    sym = ca.SX if system.rhs.is_a("SXFunction") else ca.MX
    tau, t0, h = sym.sym("tau"), sym.sym("t0"), sym.sym("h")
    m = sym.sym("m", system.size)
    p = sym.sym("p", system.rhs.size1_in(2))
    ode = h * system.rhs(t0 + h * tau, m, p)
    dae = {"t": tau, "x": m, "p": ca.vertcat(p, t0, h), "ode": ode}
    rk = ca.integrator(f"{name}_rk", "rk", dae, 0.0, 1.0, {"simplify": True, "number_of_finite_elements": steps})
    T0, H = ca.MX.sym("t0"), ca.MX.sym("h")
    M, P = ca.MX.sym("m", system.size), ca.MX.sym("p", p.shape[0])
    m1 = rk(x0=M, p=ca.vertcat(P, T0, H))["xf"]
    return ca.Function(name, [T0, H, M, P], [m1], ["t0", "h", "m", "p"], ["m1"])


@dataclass(frozen=True)
class _Case:
    mean0: np.ndarray
    cov0: np.ndarray
    params: dict[str, np.ndarray]
    pvec: np.ndarray
    t0: float
    t_final: float
    dt_out: float
    n_out: int
    source: str


def _resolve_case(system, mean0, cov0, params, t0, t_final, dt_out) -> _Case:
    """Fill what was not given from the model's registered case (casmom.models.MODELS),
    validate everything, and say where the values came from."""

    given = {"mean0": mean0, "cov0": cov0, "t_final": t_final, "dt_out": dt_out}
    registered = MODELS.get(system.sde.name)
    source = "given by the caller"
    if any(v is None for v in given.values()):
        if registered is None:
            missing = [k for k, v in given.items() if v is None]
            raise ValueError(
                f"export_c: model {system.sde.name!r} has no registered case in casmom.models.MODELS, so "
                f"main.c needs {', '.join(f'{k}=' for k in missing)} (missing: {missing})"
            )
        source = f"the registered case casmom.models.MODELS[{system.sde.name!r}]"
        mean0 = registered.mean0 if mean0 is None else mean0
        cov0 = registered.cov0 if cov0 is None else cov0
        t_final = registered.t_final if t_final is None else t_final
        dt_out = registered.dt_out if dt_out is None else dt_out
    values = system.sde.resolve_params(params)
    mean0, cov0 = system.sde.initial_state(mean0, cov0)
    for label, v in (("t0", t0), ("t_final", t_final), ("dt_out", dt_out)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
            raise ValueError(f"export_c({label}=...) must be a finite number, got {v!r}")
    t0, t_final, dt_out = float(t0), float(t_final), float(dt_out)
    if dt_out <= 0 or t_final <= t0:
        raise ValueError(
            f"export_c needs dt_out > 0 and t_final > t0, got t0={t0:g}, t_final={t_final:g}, dt_out={dt_out:g}"
        )
    n_out = round((t_final - t0) / dt_out)
    if n_out < 1 or abs(t0 + n_out * dt_out - t_final) > 1e-9 * max(abs(t_final), dt_out):
        raise ValueError(
            f"export_c: t_final - t0 = {t_final - t0:g} is not a whole number of output intervals "
            f"dt_out = {dt_out:g}; pick dt_out = (t_final - t0) / k for an integer k"
        )
    return _Case(mean0, cov0, values, system.sde.flat_params(values), t0, t_final, dt_out, int(n_out), source)


def _prepare_directory(directory, overwrite: bool) -> Path:
    if not isinstance(overwrite, bool):
        raise TypeError(f"export_c(overwrite=...) must be True or False, got {overwrite!r}")
    path = Path(directory)
    if path.exists() and not path.is_dir():
        raise ValueError(f"export_c: {str(path)!r} exists and is not a directory; pass a directory path")
    if path.is_dir() and not overwrite:
        present = sorted(p.name for p in path.iterdir())
        if present:
            shown = ", ".join(present[:5]) + (", ..." if len(present) > 5 else "")
            raise ValueError(
                f"export_c: directory {str(path)!r} already exists and holds {len(present)} entr"
                f"{'y' if len(present) == 1 else 'ies'} ({shown}); pass overwrite=True to write the export "
                f"into it (files of the same names are replaced, other files are left alone), or choose "
                f"a new or empty directory"
            )
    if path.is_dir():
        check_writable(path / "Makefile", what="export_c: file")  # before any code generation
    else:
        parent = next((a for a in path.absolute().parents if a.exists()), None)
        if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise ValueError(f"export_c: cannot create {str(path)!r}: {str(parent)!r} is not a writable directory")
    return path


def export_c(
    system: MomentSystem,
    directory: str | os.PathLike,
    *,
    overwrite: bool = False,
    prefix: str | None = None,
    mean0=None,
    cov0=None,
    params: Mapping[str, object] | None = None,
    t0: float = 0.0,
    t_final: float | None = None,
    dt_out: float | None = None,
    steps_per_output: int = 4,
) -> ExportResult:
    """Write C99 sources for ``system``'s moment equations into ``directory``.

    Parameters
    ----------
    system : MomentSystem (``casmom.make_system(sde, closure)``)
    directory : created if missing; if it exists and is not empty, ``overwrite=True``
        is required (files of the export's names are replaced, others left alone)
    prefix : C name prefix of every exported symbol; default the model name made a C
        identifier (``'rigid-body'`` -> ``'rigid_body'``)
    mean0, cov0, params, t0, t_final, dt_out : the case that ``main.c`` propagates,
        ``X(t0) ~ N(mean0, cov0)`` over ``(t_final - t0) / dt_out`` output intervals;
        what is not given comes from ``casmom.models.MODELS[system.sde.name]`` (the
        paper's case for ``'rigid-body'``); ``params`` default to the declared defaults
    steps_per_output : RK4 steps per output interval taken by ``<prefix>_step``

    Returns
    -------
    ExportResult : the paths written and the C function names.

    The generated functions are those of `exported_functions`; ``README.md`` in
    the directory documents their arguments and the layout of ``m`` and ``p``.  A system
    that is not one moment ODE (a Gaussian mixture's) is a ``ValueError`` naming the
    closure to export instead.
    """
    if not isinstance(system, MomentSystem):
        raise TypeError(
            f"export_c needs a casmom.MomentSystem, got {type(system).__name__}; build one with "
            f"casmom.make_system(sde, closure)"
        )
    _check_one_ode(system.closure, "export_c")
    prefix = c_identifier(system.sde.name) if prefix is None else _check_prefix(prefix)
    path = _prepare_directory(directory, overwrite)
    case = _resolve_case(system, mean0, cov0, params, t0, t_final, dt_out)
    funs = exported_functions(system, prefix, steps_per_output)

    cg = ca.CodeGenerator(f"{prefix}.c", {"with_header": True})
    for role in FUNCTIONS:
        cg.add(funs[role])
    with tempfile.TemporaryDirectory(prefix="casmom-export-") as tmp:
        cg.generate(tmp + os.sep)
        source_text = (Path(tmp) / f"{prefix}.c").read_text()
        header_text = (Path(tmp) / f"{prefix}.h").read_text()
    texts = {
        f"{prefix}.c": source_text,
        f"{prefix}.h": header_text,
        f"{prefix}_layout.h": render_layout_h(system, prefix, int(steps_per_output)),
        "main.c": render_main_c(system, prefix, funs, case),
        "Makefile": render_makefile(prefix),
        "README.md": render_readme(system, prefix, funs, case, int(steps_per_output)),
    }
    path.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():  # each file whole or not at all (a kill leaves the old one)
        atomic_write(path / name, text)
    return ExportResult(
        directory=path,
        prefix=prefix,
        source=path / f"{prefix}.c",
        header=path / f"{prefix}.h",
        layout_header=path / f"{prefix}_layout.h",
        main=path / "main.c",
        makefile=path / "Makefile",
        readme=path / "README.md",
        functions=tuple(funs[r].name() for r in FUNCTIONS),
        steps_per_output=int(steps_per_output),
    )


def build_hint(directory: str | os.PathLike) -> str:
    """The shell command that builds and runs an export in ``directory``, every path
    shell-quoted (a directory named ``out; rm -rf ~`` stays one word):
    ``make -C DIR && DIR/main``."""
    d = Path(directory)
    return f"make -C {shlex.quote(str(d))} && {shlex.quote(str(d / 'main'))}"


def export_model(
    model: str,
    directory: str | os.PathLike,
    *,
    closure: str | None = None,
    overwrite: bool = False,
    prefix: str | None = None,
    steps_per_output: int = 4,
) -> ExportResult:
    """``casmom export MODEL [--closure C] --out DIR``: build the registered model
    ``casmom.models.MODELS[model]`` under ``closure`` (default: the case's closure) and
    `export_c` it with the registered case in ``main.c``."""

    case = get_case(model)
    closure = resolve_closure(closure or case.closure)
    _check_one_ode(closure, "casmom export")  # before the build: it can take seconds
    system = make_system(case.factory(), closure)
    return export_c(
        system,
        directory,
        overwrite=overwrite,
        prefix=prefix,
        mean0=case.mean0,
        cov0=case.cov0,
        t_final=case.t_final,
        dt_out=case.dt_out,
        steps_per_output=steps_per_output,
    )
