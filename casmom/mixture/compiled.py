r"""What the mixture compiles on its own, where a C compiler is found: its probes' chunk
functions ([`casmom.mixture.nonlinearity`][casmom.mixture.nonlinearity]) and its components'
moment right-hand side, each below a size whose one-off compilation (cached on disk) stays at a
second or two; everything else runs as `Cvodes(compiled=...)` says. The same operations in C,
hence the same numbers (`benchmarks/mixture_speed.py` compares them)."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca

from ..codegen.compiler import CompileError, CompilerNotFoundError, UnsafeCacheError, compiled_rhs, find_compiler

__all__ = [
    "worth_compiling", "compile_quietly", "components_solver", "PROBES_COMPILED_MAX_INSTRUCTIONS",
    "COMPONENTS_COMPILED_MAX_INSTRUCTIONS",
]

#: The probes' functions -- the drift of `FlowProbe.CHUNK` points (compiled with its Jacobian)
#: and the Jacobians of `LinearProbe.CHUNK` points -- are compiled without
#: `Cvodes(compiled=True)`, where a C compiler is found, up to this many instructions
#: ([`worth_compiling`][casmom.mixture.compiled.worth_compiling]). Measured compile times
#: (benchmarks/mixture_speed.py's machine): a Jacobian chunk 0.4 s at 1029 instructions, 0.8 s
#: at 4293, 2.0 s at 5641, 4.2 s at 26153, 48 s at 256913; a drift chunk (with its Jacobian)
#: 0.3 s at 354, 1.0 s at 1416, 2.3 s at 6568, 13 s at 25888. At 16 points a chunk, Duffing's
#: are 178 (drift) and about 260 (Jacobians) instructions, the two-body problem's 449 and about
#: 1070; in equinoctial elements its drift chunk has 29143 and its Jacobian chunk 372456 (at 64
#: points, a 34 MB C file): those stay in the virtual machine.
PROBES_COMPILED_MAX_INSTRUCTIONS = 10_000


def worth_compiling(fn: ca.Function, solver, limit: int) -> bool:
    r"""Whether the mixture runs `fn` (a probe's function or its components' right-hand side)
    compiled: always with `Cvodes(compiled=True)` (the user asked), and without it where a C
    compiler is found and `fn` has at most `limit` instructions, as the Monte Carlo compiles
    its kernel. A mixture calls these functions tens of thousands of times (Duffing: 1212
    tests of about 40 drift evaluations each), and compiled they cost about half
    (`benchmarks/mixture_speed.py`); the limit keeps the one-off compilation, cached on disk,
    to a second or two (`PROBES_COMPILED_MAX_INSTRUCTIONS`, `COMPONENTS_COMPILED_MAX_INSTRUCTIONS`).
    The numbers are the same either way: the same operations in C."""
    if solver.compiled:
        return True
    if fn.n_instructions() > limit:
        return False
    try:
        find_compiler()
    except CompilerNotFoundError:
        return False
    return True


def compile_quietly(rhs: ca.Function, cache: dict) -> bool:
    """Compile `rhs` into `cache` (`casmom.codegen.compiler.compiled_rhs`, cached on disk) and
    say whether it worked: where it cannot be compiled, the caller stays in the virtual
    machine without a word (the user asked for nothing; `worth_compiling`)."""
    try:
        compiled_rhs(rhs, cache)
    except (CompileError, CompilerNotFoundError, UnsafeCacheError, OSError):
        return False
    return True


#: The components' right-hand side is compiled without `Cvodes(compiled=True)` up to this
#: many instructions, where a C compiler is found (`components_solver`). Compiling it with its
#: Jacobian took 0.15 s at 73 instructions (Duffing's), 0.3 s at 230 (the rigid body's), 1.5 s
#: at 970, 2.1 s at 1721, 12.5 s at 3341 and 257 s at 36251 (the two-body problem's); a
#: mixture evaluates it about 5·10⁴ times (Duffing: 1411 intervals of 36 evaluations), which
#: compiled cost about half (`benchmarks/mixture_speed.py`).
COMPONENTS_COMPILED_MAX_INSTRUCTIONS = 2000



def components_solver(system, solver):
    r"""The settings the components are integrated with: `solver`, or `solver` with
    `compiled=True` where a C compiler is found and the components' right-hand side has at
    most `COMPONENTS_COMPILED_MAX_INSTRUCTIONS` instructions
    ([`worth_compiling`][casmom.mixture.compiled.worth_compiling]: compiled in a second or
    two once per model, cached on disk, and called some $10^4$ times a solve). The same
    numbers: the same operations in C. Where the compilation fails, the virtual machine,
    silently: the user asked for nothing."""
    if solver.compiled or not worth_compiling(system.rhs, solver, COMPONENTS_COMPILED_MAX_INSTRUCTIONS):
        return solver
    return replace(solver, compiled=True) if compile_quietly(system.rhs, system.cache.compiled) else solver
