"""Text of the hand-written files of a C export: ``<prefix>_layout.h``, ``main.c``,
``Makefile`` and ``README.md`` (the CasADi-generated sources come from
`casadi.CodeGenerator` in [`codegen`][casmom.codegen])."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import casadi as ca

from ..versions import __version__

if TYPE_CHECKING:
    from ..moments.system import MomentSystem

__all__ = ["render_layout_h", "render_main_c", "render_makefile", "render_readme"]


def _comment(text: str) -> str:
    """Text safe inside a C block comment on one line, whatever the compiler's options:
    characters outside printable ASCII (newlines too) become ``?``; no comment delimiter
    (``*/``, ``/*``) and no trigraph (``??/`` is a backslash under ``-trigraphs`` or
    ``-std=c99``: before a line end it splices the next line in) survives -- every ``??``
    is split to ``? ?``, and a backslash is followed by a space."""
    s = "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))
    s = s.replace("\\", "\\ ").replace("*/", "* /").replace("/*", "/ *")
    while "??" in s:
        s = s.replace("??", "? ?")
    return s


def _c_string(text: str) -> str:
    """A C string literal for ``text`` that means ``text`` under every C standard and
    option: ``"`` and ``\\`` escaped, every ``?`` written ``\\?`` (so no trigraph such as
    ``??/`` -- a backslash that would end the literal early -- can form), characters
    outside printable ASCII as ``?``."""
    out = []
    for ch in str(text):
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "?":
            out.append("\\?")
        elif 32 <= ord(ch) < 127:
            out.append(ch)
        else:
            out.append("\\?")
    return '"' + "".join(out) + '"'


def _num(x: float) -> str:
    """A double literal that parses back to exactly ``x`` (Python's shortest repr)."""
    return repr(float(x))


def _power(u: str, k: int) -> str:
    if not u or k == 1:
        return u
    return f"{u}^{k}" if re.fullmatch(r"[A-Za-z]+", u) else f"({u})^{k}"


def _square(u: str) -> str:
    return _power(u, 2)


def _monomial_unit(mono: str, state_unit: dict[str, str]) -> str | None:
    """Unit of a monomial label such as ``w1^2*w2`` in the states, or None if not one."""
    powers: dict[str, int] = {}
    for factor in mono.split("*"):
        m = re.fullmatch(r"(.+?)(?:\^(\d+))?", factor)
        if m is None or m[1] not in state_unit:
            return None
        powers[m[1]] = powers.get(m[1], 0) + int(m[2] or 1)
    units = {state_unit[s] for s in powers}
    if len(units) == 1:
        return _power(units.pop(), sum(powers.values()))
    parts = [_power(state_unit[s], k) if k > 1 else _product(state_unit[s], "") for s, k in powers.items()]
    return " ".join(part for part in parts if part)


def _product(a: str, b: str) -> str:
    if a == b:
        return _square(a)
    return " ".join(f"({u})" if " " in u or "/" in u else u for u in (a, b) if u)


def _entries_of_m(system: MomentSystem) -> list[tuple[str, str, str]]:
    """``(name, meaning, unit)`` for every entry of ``m``, from the names of the packed layout."""
    units = system.sde.units
    state_unit = {s: units.get(s, units.get("state", "")) for s in system.state_names}
    rows = []
    for name in system.names:
        if m := re.fullmatch(r"mean\[(.+)\]", name):
            rows.append((name, f"E[{m[1]}]", state_unit.get(m[1], "")))
        elif m := re.fullmatch(r"cov\[([^,]+),([^,]+)\]", name):
            a, b = m[1], m[2]
            meaning = f"Var {a}" if a == b else f"Cov({a}, {b})"
            rows.append((name, meaning, _product(state_unit.get(a, ""), state_unit.get(b, ""))))
        elif m := re.fullmatch(r"(\w+)\.mean", name):
            rows.append((name, f"E[{m[1]}]", units.get(m[1], "")))
        elif m := re.fullmatch(r"(\w+)\.var", name):
            rows.append((name, f"Var {m[1]}", _square(units.get(m[1], ""))))
        elif (m := re.fullmatch(r"\w+\[(.+)\]", name)) and (u := _monomial_unit(m[1], state_unit)) is not None:
            rows.append((name, name, u))  # e.g. central[w1^2*w2], a higher moment of a cumulant closure
        else:
            rows.append((name, name, "?"))
    return rows


def _entries_of_p(system: MomentSystem) -> list[tuple[str, str, str, str]]:
    """``(param name, entry label, unit, description)`` for every entry of ``p``, stacked
    like [`flat_params`][casmom.SDE.flat_params] (declared order, each column-major)."""
    rows = []
    for prm in system.sde.params:
        r, c = prm.symbol.shape
        for k in range(prm.size):
            i, j = k % r, k // r
            if prm.shape == ():
                label = prm.name
            else:
                label = f"{prm.name}[{i}]" if len(prm.shape) == 1 else f"{prm.name}[{i},{j}]"
            rows.append((prm.name, label, prm.unit, prm.description))
    return rows


def _macro_names(labels: list[str]) -> list[str]:
    """Distinct upper-case C macro suffixes for ``labels``."""
    out: list[str] = []
    for k, label in enumerate(labels):
        s = re.sub(r"[^A-Za-z0-9]+", "_", label).strip("_").upper() or f"E{k}"
        if s in out:
            s = f"{s}_{k}"
        out.append(s)
    return out


def render_layout_h(system: MomentSystem, prefix: str, steps: int) -> str:
    P = prefix.upper()
    m_rows = _entries_of_m(system)
    lines = [
        f"/* Sizes and memory layout of the exported {_comment(system.sde.name)} moment system",
        f"   ({_comment(system.closure.name)} closure).  m: packed moment state; p: parameters,",
        "   stacked in declared order, each column-major.  See README.md. */",
        f"#ifndef {P}_LAYOUT_H",
        f"#define {P}_LAYOUT_H",
        "",
        f"#define {P}_NX {system.n}  /* state dimension n */",
        f"#define {P}_NM {system.size}  /* entries of m */",
        f"#define {P}_NP {system.rhs.size1_in(2)}  /* entries of p */",
        f"#define {P}_STEPS_PER_OUTPUT {steps}  /* RK4 steps per call of {prefix}_step */",
        "",
        "/* index of every entry of m */",
    ]
    for k, (macro, (_, meaning, unit)) in enumerate(zip(_macro_names([r[0] for r in m_rows]), m_rows, strict=True)):
        lines.append(f"#define {P}_M_{macro} {k}  /* {_comment(meaning)}{f' [{_comment(unit)}]' if unit else ''} */")
    lines += ["", "/* offset in p of every parameter (its entries follow, column-major) */"]
    offset = 0
    for macro, prm in zip(_macro_names([p.name for p in system.sde.params]), system.sde.params, strict=True):
        unit = f", {_comment(prm.unit)}" if prm.unit else ""
        lines.append(f"#define {P}_P_{macro} {offset}  /* {_comment(prm.name)}: {prm.size} entries{unit} */")
        offset += prm.size
    lines += ["", f"#endif /* {P}_LAYOUT_H */", ""]
    return "\n".join(lines)


def render_main_c(system: MomentSystem, prefix: str, funs: dict[str, ca.Function], case) -> str:
    P = prefix.upper()
    used = [funs[r].name() for r in ("initial", "step", "outputs")]

    def maxsize(kind: str) -> str:
        expr = "1"
        for f in used:
            expr = f"MAX2({f}_SZ_{kind}, {expr})"
        return expr

    outs = funs["outputs"]
    offsets, total = [], 0
    for i in range(outs.n_out()):
        offsets.append(total)
        total += outs.nnz_out(i)
    prints = []
    tri = [(i, j) for j in range(system.n) for i in range(j + 1)]
    for i, oname in enumerate(outs.name_out()):
        r, c = outs.size_out(i)
        off = offsets[i]
        if oname == "mean" and (r, c) == (system.n, 1):
            items = [(f"mean[{s}]", off + k) for k, s in enumerate(system.state_names)]
        elif oname == "cov" and (r, c) == (system.n, system.n):
            sn = system.state_names
            items = [(f"cov[{sn[a]},{sn[b]}]", off + a + b * r) for a, b in tri]
        elif r * c == 1:
            items = [(oname, off)]
        else:
            items = [(f"{oname}[{k}]", off + k) for k in range(r * c)]
        prints += [f'  printf("%s = %.17g\\n", {_c_string(lbl)}, out[{k}]);' for lbl, k in items]
    np_ = system.rhs.size1_in(2)
    cov_cm = case.cov0.ravel(order="F")
    pvals = ", ".join(_num(v) for v in case.pvec) if np_ else "0.0"
    ini, step, outf = used
    return f"""/* Propagates the {_comment(system.sde.name)} moment equations ({_comment(system.closure.name)} closure)
   with the exported fixed-step RK4 propagator and prints the moments at the final time.
   Case: {_comment(case.source)}.  Generated by casmom; edit freely. */
#include <stdio.h>
#include "{prefix}.h"
#include "{prefix}_layout.h"

#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#define SZ_ARG {maxsize("ARG")}
#define SZ_RES {maxsize("RES")}
#define SZ_IW {maxsize("IW")}
#define SZ_W {maxsize("W")}
#define N_OUT {case.n_out}L  /* output intervals of length DT_OUT from T0 to T_FINAL */

static const casadi_real T0 = {_num(case.t0)};
static const casadi_real DT_OUT = {_num(case.dt_out)};
static const casadi_real T_FINAL = {_num(case.t_final)};
static const casadi_real mean0[{P}_NX] = {{{", ".join(_num(v) for v in case.mean0)}}};
static const casadi_real cov0[{P}_NX * {P}_NX] = {{{", ".join(_num(v) for v in cov_cm)}}};  /* column-major */
static const casadi_real p[MAX2({P}_NP, 1)] = {{{pvals}}};  /* layout: see {prefix}_layout.h */

int main(void) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  static casadi_real w[SZ_W];
  casadi_real m[{P}_NM], m_next[{P}_NM], out[{max(total, 1)}];
  casadi_real tk, h = DT_OUT;
  long k;
  int i, mem, flag;

  /* m0 = initial(mean0, cov0, p): X(T0) ~ N(mean0, cov0) */
  arg[0] = mean0; arg[1] = cov0; arg[2] = p; res[0] = m;
  mem = {ini}_checkout();
  flag = {ini}(arg, res, iw, w, mem);
  {ini}_release(mem);
  if (flag) {{ fprintf(stderr, "{ini} failed\\n"); return 1; }}

  /* m(t_(k+1)) = step(t_k, DT_OUT, m(t_k), p), t_k = T0 + k DT_OUT (no accumulated rounding) */
  mem = {step}_checkout();
  for (k = 0; k < N_OUT; ++k) {{
    tk = T0 + (casadi_real)k * DT_OUT;
    arg[0] = &tk; arg[1] = &h; arg[2] = m; arg[3] = p; res[0] = m_next;
    if ({step}(arg, res, iw, w, mem)) {{
      fprintf(stderr, "{step} failed at t = %.17g\\n", tk);
      {step}_release(mem);
      return 1;
    }}
    for (i = 0; i < {P}_NM; ++i) m[i] = m_next[i];
  }}
  {step}_release(mem);

  /* (mean, cov, per invariant: E[U], Var U, E[U^2]) = outputs(m) */
  arg[0] = m;
{chr(10).join(f"  res[{i}] = out + {o};" for i, o in enumerate(offsets))}
  mem = {outf}_checkout();
  flag = {outf}(arg, res, iw, w, mem);
  {outf}_release(mem);
  if (flag) {{ fprintf(stderr, "{outf} failed\\n"); return 1; }}

  printf("t = %.17g\\n", T_FINAL);
{chr(10).join(prints)}
  return 0;
}}
"""


def render_makefile(prefix: str) -> str:
    return f"""# Builds the exported moment system.  make: ./main and lib{prefix}.so;  make run: runs ./main.
# Override e.g. make CC=clang, make WARNINGS="-Wall -Werror".
CC ?= cc
CFLAGS ?= -std=c99 -O2
WARNINGS ?= -Wall -Wextra -Wno-unused-parameter
LDLIBS ?= -lm

all: main lib{prefix}.so

main: main.c {prefix}.c {prefix}.h {prefix}_layout.h
\t$(CC) $(CFLAGS) $(WARNINGS) -o $@ main.c {prefix}.c $(LDLIBS)

lib{prefix}.so: {prefix}.c {prefix}.h
\t$(CC) $(CFLAGS) $(WARNINGS) -fPIC -shared -o $@ {prefix}.c $(LDLIBS)

run: main
\t./main

clean:
\trm -f main lib{prefix}.so

.PHONY: all run clean
"""


def _md(text) -> str:
    """Text safe inside a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def _signature(f: ca.Function) -> str:
    ins = ", ".join(f"{f.name_in(i)} ({_shape(f.size_in(i))})" for i in range(f.n_in()))
    outs = ", ".join(f"{f.name_out(i)} ({_shape(f.size_out(i))})" for i in range(f.n_out()))
    return f"{ins} -> {outs}"


def _vec(v) -> str:
    return "[" + ", ".join(_num(x) for x in v) + "]"


def _shape(rc) -> str:
    r, c = rc
    return f"{r}" if c == 1 else f"{r}x{c}"


def render_readme(system: MomentSystem, prefix: str, funs: dict[str, ca.Function], case, steps: int) -> str:
    """README.md of the export: files, functions, calling convention, layout of m and p
    (every entry named, with its unit and closure status), the case of main.c, accuracy."""
    P = prefix.upper()
    sde = system.sde
    t_unit = sde.units.get("t", "")
    math_of = {
        "rhs": "dm/dt = closed moment right-hand side",
        "rhs_jac": "d(dm/dt)/dm, dense NM x NM, column-major",
        "initial": "m0 for X(t0) ~ N(mean0, cov0) (cov0 column-major, symmetrized)",
        "outputs": "mean, symmetric cov (column-major), then per invariant U: E[U], Var U, E[U^2]",
        "step": f"m(t0 + h) from m(t0): {steps} classical RK4 steps of size h/{steps}",
    }
    fun_rows = "\n".join(f"| `{funs[r].name()}` | {_md(_signature(funs[r]))} | {_md(math_of[r])} |" for r in math_of)
    macros = _macro_names([r[0] for r in _entries_of_m(system)])
    m_rows = []
    for k, ((name, meaning, unit), eq) in enumerate(zip(_entries_of_m(system), system.equations, strict=True)):
        m_rows.append(
            f"| {k} | `{P}_M_{macros[k]}` | `{_md(name)}` | {_md(meaning)} | {_md(unit) or '-'} | "
            f"{_md(eq.rhs_closure)} | {'yes' if eq.value_exact else 'no'} |"
        )
    p_rows = [
        f"| {k} | `{_md(label)}` | {_md(unit) or '-'} | {_md(desc) or '-'} | {_num(v)} |"
        for k, ((_, label, unit, desc), v) in enumerate(zip(_entries_of_p(system), case.pvec, strict=True))
    ]
    p_table = "\n".join(p_rows) if p_rows else "| - | (no parameters: pass any pointer) | | | |"
    tu = f" {t_unit}" if t_unit else ""
    np_ = system.rhs.size1_in(2)
    return f"""# `{sde.name}` moment equations as C ({system.closure.name} closure)

Exported by casmom {__version__} with CasADi {ca.__version__}.  The packed moment vector `m` has
{system.size} entries (`{P}_NM`), the parameter vector `p` {np_} (`{P}_NP`);
time `t` is in{tu or " the model time unit"}.

## Files

| file | what |
|---|---|
| `{prefix}.c`, `{prefix}.h` | C99 generated by CasADi's CodeGenerator: the functions below |
| `{prefix}_layout.h` | sizes, and the index of every entry of `m` and offset of every parameter in `p`, as macros |
| `main.c` | propagates the case below with `{prefix}_step` and prints the moments at the final time |
| `Makefile` | `make` builds `main` and `lib{prefix}.so`; `make run` runs `./main`; `make CC=clang` etc. |

Build: `make` (needs a C99 compiler and libm; no CasADi needed at run time).

## Functions

| C function | inputs -> outputs (sizes) | computes |
|---|---|---|
{fun_rows}

Every function has CasADi's calling convention:
`int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)`
with `arg[i]` pointing to input `i`, `res[i]` to output `i` (dense, column-major; a null `res[i]`
skips that output), and work arrays of at least `f_SZ_ARG`, `f_SZ_RES`, `f_SZ_IW`, `f_SZ_W`
entries (macros in `{prefix}.h`; also returned by `f_work()`).  Take `mem = f_checkout()` before
and `f_release(mem)` after; a non-zero return value means failure.  `casadi_real` is `double` and
`casadi_int` is `long long int` unless defined otherwise before including the header.  Inputs and
outputs must not overlap.

`{prefix}_step` integrates the rescaled ODE `dm/dtau = h rhs(t0 + h tau, m, p)`, `tau` in [0, 1], so
`t0` and the interval `h` are run-time arguments; its global error is O((h/{steps})^4): halving `h`
should divide the error by about 16.  For an implicit or adaptive solver of your own use
`{prefix}_rhs` with `{prefix}_rhs_jac`.

## Memory layout of `m`

`mean` (n = {system.n}), then the upper triangle of the covariance column by column (i <= j), then,
per invariant in declared order, its mean and variance.  The closure column says how each
right-hand side was closed (`exact`: needs no closure; `exact_if_gaussian`: exact if X(t) is
Gaussian; `approximate`); the last column whether the propagated value is exact (its own
closure exact and every moment it depends on too).  `{prefix}_rhs` returns each
entry's rate in its unit per{tu or " time unit"}.

| index | macro | entry | meaning | unit | closure | value exact |
|---|---|---|---|---|---|---|
{chr(10).join(m_rows)}

## Memory layout of `p`

Parameters in declared order, each flattened column-major (`casmom.SDE.flat_params`).  The last
column is the value used in `main.c`.

| index | entry | unit | description | main.c |
|---|---|---|---|---|
{p_table}

## The case in `main.c`

From {case.source}: X({_num(case.t0)}) ~ N(mean0, cov0), mean0 = {_vec(case.mean0)},
cov0 = [{", ".join(_vec(row) for row in case.cov0)}], propagated over {case.n_out} output intervals of
dt_out = {_num(case.dt_out)}{tu} to t_final = {_num(case.t_final)}{tu}, each with {steps} RK4 steps.  It prints
`name = value` lines: `t`, `mean[...]`, `cov[...]` (upper triangle), and for every invariant `U`:
`U_mean`, `U_var`, `U_second_moment`.  In Python the same numbers come from
`casmom.propagate(system, t, mean0=..., cov0=..., params=...)`, to within the RK4 error.
"""
