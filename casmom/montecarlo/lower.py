"""Lower a CasADi SX expression graph to vectorized numpy code over a path axis.

The Monte Carlo sampler evaluates the drift ``f(t, x)`` and the diffusion ``g(t, x)``
for thousands of paths at once.  Calling a ``casadi.Function`` per step would cost tens
of microseconds per call plus ~130 ns per element to convert numpy arrays to ``DM`` and
back, far more than the arithmetic itself.  Instead we read the function's instruction
list once (``Function.n_instructions`` / ``instruction_id`` / ``instruction_input`` /
``instruction_output`` / ``instruction_constant``, through the one walker
[`sxgraph`][casmom.algebra.sxgraph]), emit straight-line Python in which every SX operation becomes
one numpy ufunc call on arrays whose trailing axes are the path axes, and ``exec`` it.

Element ``k`` of input ``i`` is ``a{i}[k]``; each may be an array (one value per path)
or a float (the same for all paths, e.g. time or a noise factor), and numpy broadcasting
does the rest.  Outputs are written as ``out{i}[k] = ...`` into caller-owned arrays, so
a constant entry (an additive diffusion) broadcasts into the output block.

Because every operation is element-wise, the value computed for one path never depends
on how many other paths share the array: this is what makes the sampler's results
independent of the chunk size.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..algebra.sxgraph import instructions, op_name, sx_function

__all__ = ["LoweredFunction", "lower", "UnsupportedOperation"]


class UnsupportedOperation(ValueError):
    """The expression uses a CasADi operation that has no numpy lowering."""


def _binary(fmt: str):
    return lambda a, b: fmt.format(a=a, b=b)


def _unary(fmt: str):
    return lambda a, b=None: fmt.format(a=a)


# One entry per SX operation: a formatter from operand names to a numpy expression.
# Comparisons and logic return floats 0.0/1.0, as CasADi does.
_OPS = {
    ca.OP_ASSIGN: _unary("{a}"),
    ca.OP_ADD: _binary("({a} + {b})"),
    ca.OP_SUB: _binary("({a} - {b})"),
    ca.OP_MUL: _binary("({a} * {b})"),
    ca.OP_DIV: _binary("({a} / {b})"),
    ca.OP_NEG: _unary("(-{a})"),
    ca.OP_EXP: _unary("np.exp({a})"),
    ca.OP_LOG: _unary("np.log({a})"),
    ca.OP_POW: _binary("np.power({a}, {b})"),
    ca.OP_CONSTPOW: _binary("({a} ** {b})"),
    ca.OP_SQRT: _unary("np.sqrt({a})"),
    ca.OP_SQ: _unary("({a} * {a})"),
    ca.OP_TWICE: _unary("({a} + {a})"),
    ca.OP_SIN: _unary("np.sin({a})"),
    ca.OP_COS: _unary("np.cos({a})"),
    ca.OP_TAN: _unary("np.tan({a})"),
    ca.OP_ASIN: _unary("np.arcsin({a})"),
    ca.OP_ACOS: _unary("np.arccos({a})"),
    ca.OP_ATAN: _unary("np.arctan({a})"),
    ca.OP_LT: _binary("np.less({a}, {b}) * 1.0"),
    ca.OP_LE: _binary("np.less_equal({a}, {b}) * 1.0"),
    ca.OP_EQ: _binary("np.equal({a}, {b}) * 1.0"),
    ca.OP_NE: _binary("np.not_equal({a}, {b}) * 1.0"),
    ca.OP_NOT: _unary("np.equal({a}, 0.0) * 1.0"),
    ca.OP_AND: _binary("np.logical_and({a} != 0.0, {b} != 0.0) * 1.0"),
    ca.OP_OR: _binary("np.logical_or({a} != 0.0, {b} != 0.0) * 1.0"),
    ca.OP_FLOOR: _unary("np.floor({a})"),
    ca.OP_CEIL: _unary("np.ceil({a})"),
    ca.OP_FMOD: _binary("np.fmod({a}, {b})"),
    ca.OP_REMAINDER: _binary("({a} - {b} * np.rint({a} / {b}))"),
    ca.OP_FABS: _unary("np.abs({a})"),
    ca.OP_SIGN: _unary("np.sign({a})"),
    ca.OP_COPYSIGN: _binary("np.copysign({a}, {b})"),
    ca.OP_IF_ELSE_ZERO: _binary("np.where({a} != 0.0, {b}, 0.0)"),
    ca.OP_ERF: _unary("_erf({a})"),
    ca.OP_ERFINV: _unary("_erfinv({a})"),
    ca.OP_FMIN: _binary("np.fmin({a}, {b})"),
    ca.OP_FMAX: _binary("np.fmax({a}, {b})"),
    ca.OP_INV: _unary("(1.0 / {a})"),
    ca.OP_SINH: _unary("np.sinh({a})"),
    ca.OP_COSH: _unary("np.cosh({a})"),
    ca.OP_TANH: _unary("np.tanh({a})"),
    ca.OP_ASINH: _unary("np.arcsinh({a})"),
    ca.OP_ACOSH: _unary("np.arccosh({a})"),
    ca.OP_ATANH: _unary("np.arctanh({a})"),
    ca.OP_ATAN2: _binary("np.arctan2({a}, {b})"),
    ca.OP_LOG1P: _unary("np.log1p({a})"),
    ca.OP_EXPM1: _unary("np.expm1({a})"),
    ca.OP_HYPOT: _binary("np.hypot({a}, {b})"),
    ca.OP_LOGSUMEXP: _binary("np.logaddexp({a}, {b})"),
}

def _special(name: str):
    """scipy.special functions, imported only when an expression needs them."""
    from scipy import special

    return getattr(special, name)


@dataclass(frozen=True)
class LoweredFunction:
    """A compiled element-wise numpy evaluator of an SX function.

    Call as ``fn(out_0, ..., out_{q-1}, a_0, ..., a_{p-1})``: each ``a_i`` is indexable
    by the (column-major) nonzero index of input ``i``; each ``out_i[k] = ...`` is
    assigned.  ``source`` is the generated Python text (for inspection and tests).
    """

    name: str
    source: str
    n_in: int
    n_out: int
    _fn: object

    def __call__(self, *args):
        return self._fn(*args)

    def __reduce__(self):
        # Picklable as its source (a Dask worker runs it too): the generated function itself
        # is not, but executing the same text again gives the same function.
        names = self._fn.__globals__
        constants = {k: v for k, v in names.items() if k[:1] == "c" and k[1:].isdigit()}
        specials = tuple(sorted(k for k in names if k in _SPECIALS))
        return _load, (self.name, self.source, self.n_in, self.n_out, constants, specials)


#: Names in the generated code of the scipy.special functions it may call.
_SPECIALS = {"_erf": "erf", "_erfinv": "erfinv"}


def _load(name: str, source: str, n_in: int, n_out: int, constants: dict, specials=()) -> LoweredFunction:
    """The function ``name`` defined by the generated ``source``, with its non-finite
    ``constants`` and the scipy.special functions ``specials`` in its namespace."""
    namespace: dict = {"np": np, **constants}
    for key in specials:
        namespace[key] = _special(_SPECIALS[key])
    exec(compile(source, f"<casmom lowered {name}>", "exec"), namespace)  # noqa: S102 - our own generated code
    return LoweredFunction(name, source, n_in, n_out, namespace[name])


def lower(name: str, inputs: Sequence[ca.SX], outputs: Sequence[ca.SX]) -> LoweredFunction:
    """Generate a numpy evaluator of ``outputs(inputs)`` (all SX, any shapes).

    Outputs are densified and vectorized column-major, so output ``i`` has
    ``outputs[i].numel()`` entries; structural zeros are written as ``0.0``.
    Raises `UnsupportedOperation` naming the CasADi operation if one has no
    numpy counterpart.
    """
    if not name.isidentifier():
        raise ValueError(f"lower: name must be a Python identifier, got {name!r}")
    fun = sx_function(name, inputs, outputs, cse=True)
    outs = range(fun.n_out())
    args = [f"out{i}" for i in range(len(outs))] + [f"a{i}" for i in range(len(inputs))]
    lines = [f"def {name}({', '.join(args)}):"]
    constants: dict = {}
    specials: set = set()
    for ins in instructions(fun):
        if ins.kind == "input":
            lines.append(f"    w{ins.slot} = a{ins.where[0]}[{ins.where[1]}]")
        elif ins.kind == "output":
            lines.append(f"    out{ins.where[0]}[{ins.where[1]}] = w{ins.args[0]}")
        elif ins.kind == "const":
            if np.isfinite(ins.value):
                lines.append(f"    w{ins.slot} = {ins.value!r}")
            else:
                cname = f"c{ins.k}"
                constants[cname] = ins.value
                lines.append(f"    w{ins.slot} = {cname}")
        elif ins.op in _OPS:
            operands = [f"w{i}" for i in ins.args]
            lines.append(f"    w{ins.slot} = {_OPS[ins.op](*operands)}")
            if ins.op == ca.OP_ERF:
                specials.add("_erf")
            elif ins.op == ca.OP_ERFINV:
                specials.add("_erfinv")
        else:
            raise UnsupportedOperation(
                f"lower({name!r}): the CasADi operation {op_name(ins.op)} has no numpy "
                f"lowering; rewrite the expression with elementary operations, or use "
                f"backend='c' (CasADi code generation)"
            )
    if len(lines) == 1:
        lines.append("    pass")
    source = "\n".join(lines) + "\n"
    return _load(name, source, len(inputs), len(outs), constants, tuple(sorted(specials)))
