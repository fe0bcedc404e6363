"""One walker of CasADi's SX instruction list, for every reader of an expression graph.

An SX ``casadi.Function`` is a straight-line program: instruction ``k`` reads work slots
and writes one (``Function.n_instructions`` / ``instruction_id`` / ``instruction_input`` /
``instruction_output`` / ``instruction_constant``).  `instructions` yields them as
`Instruction` records; `evaluate` runs the program over any value type, which
is all the polynomial degree ([`polynomial`][casmom.algebra.polynomial]), the polynomial expansion
([`expand`][casmom.algebra.hierarchy.expand]) and the code generators of the Monte Carlo
kernels need::

    kind     fields used
    input    slot <- element ``nz`` of input ``i``   (``where = (i, nz)``)
    const    slot <- ``value``
    op       slot <- op(args...)                     (``op`` a ``casadi.OP_*`` code)
    output   element ``nz`` of output ``i`` <- ``args[0]``  (``where = (i, nz)``)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import casadi as ca

__all__ = ["Instruction", "OP_NAMES", "evaluate", "instructions", "op_name", "sx_function"]

OP_NAMES: dict[int, str] = {getattr(ca, k): k for k in dir(ca) if k.startswith("OP_")}


def op_name(op: int) -> str:
    """``'OP_SIN'`` for ``casadi.OP_SIN`` (the code itself if unknown)."""
    return OP_NAMES.get(op, str(op))


@dataclass(frozen=True)
class Instruction:
    """One instruction ``k`` of an SX function (see the module docstring)."""

    k: int
    kind: Literal["input", "const", "op", "output"]
    op: int
    slot: int
    args: tuple[int, ...] = ()
    where: tuple[int, int] = (-1, -1)
    value: float = 0.0


def sx_function(name: str, inputs: Sequence[ca.SX], outputs: Sequence[ca.SX], *, cse: bool = False) -> ca.Function:
    """An SX ``Function`` of dense, column-vectorized ``outputs`` (so output ``i`` has
    ``outputs[i].numel()`` entries, structural zeros included); ``cse`` eliminates common
    subexpressions first."""
    outs = [ca.densify(ca.vec(ca.SX(o))) for o in outputs]
    return ca.Function(name, list(inputs), outs, {"cse": True} if cse else {})


def instructions(fun: ca.Function) -> Iterator[Instruction]:
    """The instructions of the SX function ``fun``, in order."""
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        ins = fun.instruction_input(k)
        outs = fun.instruction_output(k)
        if op == ca.OP_INPUT:
            yield Instruction(k, "input", op, outs[0], where=(ins[0], ins[1]))
        elif op == ca.OP_OUTPUT:
            yield Instruction(k, "output", op, -1, (ins[0],), where=(outs[0], outs[1]))
        elif op == ca.OP_CONST:
            yield Instruction(k, "const", op, outs[0], value=float(fun.instruction_constant(k)))
        else:
            yield Instruction(k, "op", op, outs[0], tuple(ins))


def evaluate(
    fun: ca.Function,
    *,
    on_input: Callable[[Instruction], object],
    on_const: Callable[[Instruction], object],
    on_op: Callable[[Instruction, list], object],
    missing: object = None,
) -> list[list]:
    """Run ``fun``'s program over any values: ``on_input``/``on_const`` give a slot's value,
    ``on_op(instruction, operand values)`` an operation's.  Returns, per output, the value of
    each of its nonzeros (``missing`` where one was never written)."""
    work: dict[int, object] = {}
    result = [[missing] * fun.nnz_out(i) for i in range(fun.n_out())]
    for ins in instructions(fun):
        if ins.kind == "input":
            work[ins.slot] = on_input(ins)
        elif ins.kind == "const":
            work[ins.slot] = on_const(ins)
        elif ins.kind == "op":
            work[ins.slot] = on_op(ins, [work[a] for a in ins.args])
        else:
            i, nz = ins.where
            result[i][nz] = work[ins.args[0]]
    return result
