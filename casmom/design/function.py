r"""The moment solution as a differentiable CasADi Function, for optimizers.

[`moment_function`][casmom.design.function.moment_function] wraps the one CVODES solve of a
moment system,

$$
(\mu_0, \Sigma_0, p) \;\mapsto\; m(t_k),\quad k = 0, \dots, n_t - 1, \qquad
\dot m = \mathrm{rhs}(t, m, p),\quad m(t_0) = \mathrm{initial}(\mu_0, \Sigma_0, p),
$$

followed by the output map (means, covariances, invariant moments), in a `casadi.Function`
that composes with SX and MX expressions and that CasADi differentiates through CVODES:
forward derivatives by CVODES' forward sensitivity equations, reverse ones by its adjoint
equations, whose parameter gradients are backward quadratures. Those quadratures are
error-controlled here (`quad_err_con`, `casmom.sweep.sensitivity.integrator_options`):
without it CasADi 3.8 returns wrong reverse derivatives (casadi/casadi#4383), and the
function cannot know which mode its caller will ask (`ca.jacobian` of a scalar objective
with respect to several design variables, what `nlpsol` asks, is reverse mode).

The parameter vector `p` is the SDE's: each declared parameter (`SDE.param_names`, in
declared order) vectorized column-major, stacked -- what `SDE.flat_params` builds from
numbers and [`param_vector`][casmom.design.function.param_vector] from numbers and CasADi
expressions (design variables) by name.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import casadi as ca

from ..checks import check_time_grid
from ..codegen.compiler import compiled_rhs
from ..moments import MomentSystem
from ..sde import SDE
from ..solver import Cvodes, compiled_when_it_pays, integrator, system_and_solver
from ..sweep.sensitivity import integrator_options

__all__ = ["moment_function", "param_vector", "output_names"]


def output_names(system: MomentSystem) -> tuple[str, ...]:
    """Every output a moment function of `system` can have, in order: `mean`, `cov`; per
    invariant `U`: `U_mean`, `U_var`, `U_second_moment`; per derived quadrature of the SDE
    (`casmom.bounds`, e.g. the two-body `h_bound_r2`): its integral $\\int_{t_0}^t
    \\mathbb{E}_c[\\varphi]\\,ds$."""
    return tuple(system.outputs.name_out()) + tuple(system.quadrature_names)


def _default_outputs(system: MomentSystem) -> list[str]:
    return ["mean", "cov"] + [f"{u}_{k}" for u in system.invariant_names for k in ("mean", "var")]


def _check_outputs(system: MomentSystem, outputs) -> list[str]:
    if outputs is None:
        return _default_outputs(system)
    if isinstance(outputs, str):
        outputs = [outputs]
    try:
        names = list(outputs)
    except TypeError:
        raise TypeError(f"outputs must be a list of output names, got {outputs!r}") from None
    valid = output_names(system)
    for name in names:
        if not isinstance(name, str) or name not in valid:
            hint = f" (write {name.replace('.', '_')!r})" if isinstance(name, str) and "." in name else ""
            raise ValueError(f"unknown moment_function output {name!r}{hint}; {system.sde.name!r} has {list(valid)}")
    if not names:
        raise ValueError(f"outputs is empty: name at least one of {list(valid)}, or leave outputs=None for the default")
    if len(set(names)) != len(names):
        raise ValueError(f"outputs names an output twice: {names}")
    return names


def moment_function(
    system: MomentSystem | SDE,
    t,
    *,
    outputs: Sequence[str] | None = None,
    solver: Cvodes | None = None,
    closure: str | None = None,
) -> ca.Function:
    r"""The moment solution over the grid `t` as a differentiable `casadi.Function`.

    Parameters
    ----------
    system : MomentSystem or SDE
        The closed moment system; an SDE is built into one with `closure` (default
        `'gaussian'`). Its closure must solve in one CVODES integration (`Closure.one_solve`):
        the Gaussian mixture splits its components between solves, discrete decisions
        without derivatives, and is refused with what to use instead.
    t : array_like
        Increasing output times; `t[0]` is the initial time (its column is the initial
        moments).
    outputs : sequence of str, optional
        The outputs, in this order, from [`output_names`][casmom.design.function.output_names]:
        default `mean`, `cov` and every invariant's `U_mean`, `U_var`.
    solver : Cvodes, optional
        CVODES settings (default `Cvodes()`). The right-hand side runs compiled with
        `compiled=True`, or when it pays (`casmom.solver.compiled_when_it_pays`); compiled,
        CVODES' sensitivity equations evaluate the compiled Jacobian, and derivatives of second
        and higher order the symbolic ones in CasADi's virtual machine.
    closure : str, optional
        Only with an SDE: the closure to build with.

    Returns
    -------
    casadi.Function
        Inputs `mean0` $(n)$, `cov0` $(n \times n)$, `p` (the SDE's flat parameter vector,
        module docstring); outputs, one column per output time: `mean` $(n \times n_t)$,
        `cov` $(n^2 \times n_t)$, column $k$ $\operatorname{vec}\Sigma(t_k)$ (column-major; the
        matrix is symmetric), and $1 \times n_t$ rows `U_mean` $= \mathbb{E}[U]$, `U_var` $=
        \operatorname{Var} U$, `U_second_moment` $= \mathbb{E}[U^2]$, and a quadrature's
        integral. Callable with numbers (returns `DM`), SX or MX (returns expressions);
        CasADi checks the input shapes (`cov0` must be the full matrix: CasADi would repeat a
        scalar into every entry -- `SDE.initial_state` expands propagate's forms).

    Notes
    -----
    The numbers are those of `casmom.propagate` with the same solver (the same integrator
    of the same right-hand side), without its checks and error estimate: a point where CVODES
    fails raises CasADi's error, which an optimizer such as IPOPT treats as an evaluation
    error and steps back from.

    Examples
    --------
    >>> import numpy as np, casadi as ca, casmom
    >>> from casmom.models import rigid_body
    >>> F = casmom.moment_function(rigid_body(), [0.0, 100.0], outputs=["K_var"])
    >>> J = ca.MX.sym("J", 3)
    >>> var_K = F(np.full(3, 0.02), 2e-5 * np.eye(3), ca.vertcat(J, 0.005, 0.002, 0.003))[-1]
    >>> grad = ca.Function("grad", [J], [ca.gradient(var_K, J)])
    >>> grad([10.0, 12.0, 14.0]).shape
    (3, 1)
    """
    system, solver = system_and_solver(system, closure, solver, "moment_function", one_solve=True)
    t = check_time_grid(t)
    names = _check_outputs(system, outputs)
    solver = compiled_when_it_pays(system.rhs, solver, system.cache.compiled)
    # The integrator's own compiled path (casmom.solver.integrator) has first derivatives of the
    # right-hand side only; CVODES' sensitivity equations differentiate it once more. So the
    # compiled case hands the integrator an evaluator with exact derivatives of every order.
    rhs = _differentiable_compiled(system) if solver.compiled else system.rhs
    F = integrator("moment_function", rhs, replace(solver, compiled=False), t, cache=system.cache.compiled,
                   differentiable=True, options=integrator_options("adjoint"))
    n, nt, n_p = system.n, len(t), system.sde.param_vector.shape[0]
    mean0, cov0, p = ca.MX.sym("mean0", n), ca.MX.sym("cov0", n, n), ca.MX.sym("p", n_p)
    M = F(x0=system.initial(mean0, cov0, p), p=p)["xf"]  # (size, nt): the grid includes t0
    mapped = system.outputs.map(nt)(M)
    by_name = dict(zip(system.outputs.name_out(), mapped, strict=True))
    by_name["cov"] = ca.reshape(by_name["cov"], n * n, nt)  # n x (n nt) blocks -> one vec per column
    base = system.size - len(system.quadrature_names)
    for k, q in enumerate(system.quadrature_names):
        by_name[q] = M[base + k, :]
    return ca.Function("moments", [mean0, cov0, p], [by_name[k] for k in names], ["mean0", "cov0", "p"], names)


def _differentiable_compiled(system: MomentSystem) -> ca.Function:
    """The compiled right-hand side with exact derivatives of every order, built once per
    system: value and Jacobian from the compiled library (`casmom.codegen.compiler.compiled_rhs`,
    the same library `propagate` and the sweep load), the Jacobian's Jacobian from the SX
    expressions in CasADi's virtual machine, attached as custom Jacobians (a `ca.external` has
    no derivative beyond the Jacobian the library exports). `jac_penalty = 0` makes CasADi
    obtain every directional derivative from those Jacobians, never from the wrapper's graph."""
    cache = system.cache.compiled
    key = ("differentiable", None)
    if key not in cache:
        ext = compiled_rhs(system.rhs, cache)
        name = "casmom_rhs_differentiable"
        sx = system.rhs
        args = sx.sx_in()
        jac_sx = ca.Function(name, args, sx.call(args), sx.name_in(), sx.name_out()).jacobian()
        jj = jac_sx.jacobian()
        args = jj.sx_in()
        jac_jac = ca.Function("jac_jac_" + name, args, jj.call(args), jj.name_in(), jj.name_out())
        jac = _with_jacobian(ext.jacobian(), jac_jac, "jac_" + name)
        cache[key] = _with_jacobian(ext, jac, name)
    return cache[key]


def _with_jacobian(f: ca.Function, jacobian: ca.Function, name: str) -> ca.Function:
    """`f` under `name`, whose derivatives CasADi takes from `jacobian` (named `jac_<name>`)."""
    args = [ca.MX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    return ca.Function(name, args, f.call(args), f.name_in(), f.name_out(),
                       {"custom_jacobian": jacobian, "jac_penalty": 0, "never_inline": True})


def param_vector(sde: SDE | MomentSystem, values: Mapping[str, object] | None = None):
    r"""The flat parameter vector `p` of a moment function from values by name: numbers
    (validated as `propagate` validates them) or CasADi expressions of the parameter's shape
    (design variables); the SDE's defaults fill the rest.

    Parameters
    ----------
    sde : SDE or MomentSystem
    values : mapping of str to array_like or casadi.SX / casadi.MX
        Values by parameter name.

    Returns
    -------
    numpy.ndarray or casadi.SX or casadi.MX
        `SDE.flat_params` of the values when all are numbers; else the same stacking
        (each parameter vectorized column-major, in declared order) as an expression.

    Raises
    ------
    ValueError
        An unknown or missing parameter, a number or an expression of the wrong shape.
    TypeError
        SX and MX expressions mixed.

    Examples
    --------
    >>> import casadi as ca
    >>> from casmom.models import rigid_body
    >>> param_vector(rigid_body(), {"J": ca.MX.sym("J", 3)}).shape
    (6, 1)
    """
    if isinstance(sde, MomentSystem):
        sde = sde.sde
    if not isinstance(sde, SDE):
        raise TypeError(f"param_vector needs an SDE or a MomentSystem, got {type(sde).__name__}")
    values = dict(values or {})
    symbolic = {k: v for k, v in values.items() if isinstance(v, (ca.SX, ca.MX))}
    if not symbolic:
        return sde.flat_params(sde.resolve_params(values))
    unknown = sorted(set(values) - set(sde.param_names))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for {sde.name!r}; declared: {sorted(sde.param_names)}")
    kinds = {type(v) for v in symbolic.values()}
    if len(kinds) > 1:
        raise TypeError(f"param_vector: the expressions mix SX and MX ({sorted(symbolic)}); use one kind")
    kind = kinds.pop()
    # the numbers validated (and the defaults filled) as propagate does, the expressions shape-checked
    numeric = {prm.name: prm.validate(values[prm.name]) if prm.name in values else prm.default
               for prm in sde.params if prm.name not in symbolic}
    missing = [f"{k} (shape {sde.param(k).shape})" for k, v in numeric.items() if v is None]
    if missing:
        raise ValueError(f"missing value for parameter(s) {missing} of {sde.name!r}")
    parts = []
    for prm in sde.params:
        if prm.name not in symbolic:
            parts.append(kind(prm.flat(numeric[prm.name])))
            continue
        v, want = symbolic[prm.name], prm.symbol.shape
        if v.shape != want and not (v.numel() == prm.size and 1 in v.shape and 1 in want):
            raise ValueError(f"parameter {prm.name!r}: expected an expression of shape {want}, got {v.shape}")
        parts.append(ca.vec(v))
    return ca.vertcat(*parts)
