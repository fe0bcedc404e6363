"""C export (casmom.codegen) and the compiled right-hand side (Cvodes(compiled=True)).

Provenance of the expected numbers:
- exported C functions: the in-process CasADi Functions they were generated from (a
  second implementation: CasADi's virtual machine), and for the propagator an
  independent numpy RK4 written here;
- the C propagator against CVODES at tight tolerances, with the RK4 order shown by
  step halving (error ratio 2^4);
- main.c: E[K](t) = E[K](0) + t/2 tr(J^-1 Q) (closed form, exact for the rigid body
  whatever the closure), and the Ornstein-Uhlenbeck mean and covariance in closed form.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import re
import shlex
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import casmom
from casmom.codegen import c_identifier, export_c, export_model, exported_functions
from casmom.codegen.compiler import CompilerNotFoundError, compile_c, find_compiler
from casmom.codegen.export import C_RESERVED
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body

STRICT = ["-std=c99", "-O2", "-Wall", "-Werror"]
# -Wextra flags only CasADi's unused `mem`/`iw`/`w` parameters, suppressed explicitly.
EXTRA = [*STRICT, "-Wextra", "-Wno-unused-parameter", "-pedantic"]
CASE = MODELS["rigid-body"]


# -- ctypes access to CasADi-generated functions -----------------------------------------
class CFunction:
    """Call the generated C function ``name`` of ``lib`` with numpy inputs (dense,
    column-major), allocating the work arrays its ``_work`` function asks for."""

    def __init__(self, lib: ctypes.CDLL, name: str):
        self.lib, self.name, self.f = lib, name, getattr(lib, name)
        self.n_in = self._int(f"{name}_n_in")
        self.n_out = self._int(f"{name}_n_out")
        self.shape_in = [self._shape(f"{name}_sparsity_in", i) for i in range(self.n_in)]
        self.shape_out = [self._shape(f"{name}_sparsity_out", i) for i in range(self.n_out)]
        sz = [ctypes.c_longlong() for _ in range(4)]
        assert getattr(lib, f"{name}_work")(*[ctypes.byref(v) for v in sz]) == 0
        self.sz_arg, self.sz_res, self.sz_iw, self.sz_w = (v.value for v in sz)

    def _int(self, sym):
        fn = getattr(self.lib, sym)
        fn.restype = ctypes.c_longlong
        return int(fn())

    def _shape(self, sym, i):
        """(rows, cols) from CasADi's sparsity encoding, which starts with nrow, ncol."""
        fn = getattr(self.lib, sym)
        fn.restype = ctypes.POINTER(ctypes.c_longlong)
        fn.argtypes = [ctypes.c_longlong]
        sp = fn(i)
        return int(sp[0]), int(sp[1])

    def __call__(self, *inputs) -> list[np.ndarray]:
        assert len(inputs) == self.n_in
        dbl_p = ctypes.POINTER(ctypes.c_double)
        arg = (dbl_p * max(self.sz_arg, 1))()
        res = (dbl_p * max(self.sz_res, 1))()
        keep = []
        for i, x in enumerate(inputs):
            a = np.asfortranarray(np.asarray(x, dtype=float).reshape(self.shape_in[i], order="F")).ravel(order="F")
            buf = (ctypes.c_double * max(a.size, 1))(*a)
            keep.append(buf)
            arg[i] = ctypes.cast(buf, dbl_p)
        outs = []
        for i, (r, c) in enumerate(self.shape_out):
            buf = (ctypes.c_double * max(r * c, 1))()
            outs.append(buf)
            res[i] = ctypes.cast(buf, dbl_p)
        iw = (ctypes.c_longlong * max(self.sz_iw, 1))()
        w = (ctypes.c_double * max(self.sz_w, 1))()
        checkout = getattr(self.lib, f"{self.name}_checkout")
        release = getattr(self.lib, f"{self.name}_release")
        mem = checkout()
        flag = self.f(arg, res, iw, w, ctypes.c_int(mem))
        release(ctypes.c_int(mem))
        assert flag == 0, f"{self.name} returned {flag}"
        return [np.array(b[: r * c]).reshape((r, c), order="F") for b, (r, c) in zip(outs, self.shape_out, strict=True)]


def load(lib_path: Path, res) -> dict[str, CFunction]:
    """The exported functions of ``res`` (an ExportResult) from the compiled ``lib_path``."""
    lib = ctypes.CDLL(str(lib_path))
    # CFunction passes casadi_int as long long: check that the library agrees.
    assert getattr(lib, f"{res.prefix}_casadi_int_size")() == ctypes.sizeof(ctypes.c_longlong)
    assert getattr(lib, f"{res.prefix}_casadi_real_size")() == ctypes.sizeof(ctypes.c_double)
    return {n: CFunction(lib, n) for n in res.functions}


def rel(a, b) -> float:
    """max |a - b| / max |b|: norm-wise relative difference."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def run_make(directory: Path, *targets: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, CC=shlex.join(find_compiler()))
    warnings = "-Wall -Wextra -Wno-unused-parameter -pedantic -Werror"
    return subprocess.run(
        ["make", "-s", f"WARNINGS={warnings}", *targets],
        cwd=directory,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )


def parse_main(stdout: str) -> dict[str, float]:
    return {k: float(v) for k, v in re.findall(r"^(\S+) = (\S+)$", stdout, flags=re.M)}


# -- fixtures ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rb_system():
    return casmom.MomentSystem(rigid_body(), "gaussian")


@pytest.fixture(scope="module")
def rb_export(rb_system, tmp_path_factory):
    """The paper case exported once, compiled once into a shared library (strict flags)."""
    d = tmp_path_factory.mktemp("rb") / "export"
    res = export_c(rb_system, d)
    lib = compile_c([res.source], d / "lib_test.so", flags=[*STRICT, "-fPIC", "-shared"])
    return res, load(lib, res)


def timevarying_sde() -> casmom.SDE:
    """Scalar OU with time-varying noise, dx = -a x dt + dB, Q(t) = q (1 + sin t / 2):
    its moment right-hand side depends on t, which exercises t0 and h in the step."""
    x, t, a, q = ca.SX.sym("x"), ca.SX.sym("t"), ca.SX.sym("a"), ca.SX.sym("q")
    return casmom.SDE(
        state=x,
        drift=-a * x,
        diffusion=ca.SX(1),
        noise_cov=q * (1 + 0.5 * ca.sin(t)),
        time=t,
        params=(casmom.Param("a", a, 0.7, unit="1/s"), casmom.Param("q", q, 0.3, unit="m^2/s")),
        state_names=("pos",),
        name="tv ou!",
        units={"state": "m", "t": "s"},
    )


# -- the export compiles and matches CasADi ----------------------------------------------
def test_export_writes_files_and_compiles_with_strict_warnings(rb_export, tmp_path):
    res, funs = rb_export
    assert {p.name for p in res.directory.iterdir()} >= {p.name for p in res.files}
    assert res.functions == tuple(f"rigid_body_{r}" for r in ("rhs", "rhs_jac", "initial", "outputs", "step"))
    # -Wall -Werror already passed building the fixture's library; add -Wextra -pedantic,
    # and main.c with the layout header under the same flags.
    compile_c([res.source], tmp_path / "x.o", flags=[*EXTRA, "-c"], libs=())
    compile_c([res.main, res.source], tmp_path / "main", flags=EXTRA)


def test_every_exported_function_matches_casadi(rb_system, rb_export):
    _, c = rb_export
    s = rb_system
    jac = s.rhs.jacobian()  # CasADi's own AD of the Function: a second route to d(dm/dt)/dm
    step = exported_functions(s, "rigid_body")["step"]
    rng = np.random.default_rng(20240607)
    for _ in range(5):
        t = rng.uniform(0, 100)
        m = rng.normal(size=s.size)
        p = rng.uniform(0.5, 2.0, size=6)  # inertias must stay away from 0
        mean0 = rng.normal(size=3)
        L = rng.normal(size=(3, 3))
        cov0 = L @ L.T
        assert rel(c["rigid_body_rhs"](t, m, p)[0], s.rhs(t, m, p)) <= 1e-13
        dense_jac = np.array(ca.densify(jac(t, m, p, 0)[1]))
        assert rel(c["rigid_body_rhs_jac"](t, m, p)[0], dense_jac) <= 1e-13
        assert rel(c["rigid_body_initial"](mean0, cov0, p)[0], s.initial(mean0, cov0, p)) <= 1e-13
        for got, want in zip(c["rigid_body_outputs"](m), s.outputs(m), strict=True):
            assert rel(got, np.array(want)) <= 1e-13
        h = rng.uniform(0.01, 1.0)
        assert rel(c["rigid_body_step"](t, h, m, p)[0], step(t, h, m, p)) <= 1e-13


def test_jacobian_agrees_with_finite_differences_of_the_c_rhs(rb_export):
    _, c = rb_export
    rng = np.random.default_rng(3)
    m, p = rng.normal(size=13), rng.uniform(0.5, 2, size=6)
    J = c["rigid_body_rhs_jac"](0.0, m, p)[0]
    eps = 1e-6
    fd = np.column_stack(
        [
            (c["rigid_body_rhs"](0.0, m + eps * e, p)[0] - c["rigid_body_rhs"](0.0, m - eps * e, p)[0]).ravel()
            / (2 * eps)
            for e in np.eye(13)
        ]
    )
    # central differences: error O(eps^2 |f'''|) + O(1e-16 |f| / eps), about 1e-9 here
    assert rel(J, fd) < 1e-7


def _rk4(f, t0, h, m, steps):
    """Classical RK4, written out independently of CasADi's 'rk' integrator."""
    dt = h / steps
    for k in range(steps):
        t = t0 + k * dt
        k1 = f(t, m)
        k2 = f(t + dt / 2, m + dt / 2 * k1)
        k3 = f(t + dt / 2, m + dt / 2 * k2)
        k4 = f(t + dt, m + dt * k3)
        m = m + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return m


def test_c_step_is_classical_rk4_for_a_time_dependent_model(tmp_path):
    s = casmom.MomentSystem(timevarying_sde(), "gaussian")
    res = export_c(s, tmp_path / "tv", mean0=[1.0], cov0=0.1, t_final=2.0, dt_out=0.5, steps_per_output=3)
    assert res.prefix == "tv_ou"  # sanitized from "tv ou!"
    c = load(compile_c([res.source], tmp_path / "tv.so", flags=[*STRICT, "-fPIC", "-shared"]), res)
    p = np.array([0.7, 0.3])

    def f(t, m):
        return np.array(s.rhs(t, m, p)).ravel()

    for t0, h in [(0.0, 0.5), (1.3, 0.25), (-2.0, 1.0)]:
        m = np.array([0.4, 0.2])
        assert rel(c["tv_ou_step"](t0, h, m, p)[0].ravel(), _rk4(f, t0, h, m, 3)) <= 1e-13


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_c_propagator_converges_to_cvodes_at_fourth_order(rb_system, rb_export):
    """Step halving over the paper case to T = 100 s: the C error against CVODES
    (rtol 1e-13, its own error ~1e-12 relative) falls by 2^4 per halving."""
    _, c = rb_export
    s = rb_system
    T = 100.0
    ref = casmom.propagate(s, [0.0, T], mean0=CASE.mean0, cov0=CASE.cov0, solver=casmom.Cvodes(rtol=1e-13, atol=1e-18))
    m_ref = np.concatenate(
        [
            ref.mean[-1],
            [ref.cov[-1][i, j] for j in range(3) for i in range(j + 1)],
            [getattr(ref.invariants[u], k)[-1] for u in ("K", "H2") for k in ("mean", "var")],
        ]
    )
    p = s.sde.flat_params(s.sde.resolve_params())
    m0 = c["rigid_body_initial"](CASE.mean0, CASE.cov0, p)[0].ravel()
    errors = []
    for calls in (4, 8, 16):  # 4 RK4 steps a call: h = 6.25, 3.125, 1.5625 s
        h = T / calls
        m = m0
        for k in range(calls):
            m = c["rigid_body_step"](k * h, h, m, p)[0].ravel()
        errors.append(np.max(np.abs(m - m_ref) / np.abs(m_ref)))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert errors[-1] > 1e-9  # well above the CVODES reference's own error
    assert np.all(np.abs(np.log2(ratios) - 4) < 0.15), (errors, ratios)


# a closure this test expects to be inadequate: its warning is expected


@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_main_builds_with_make_and_matches_propagate(rb_system, rb_export):
    res, _ = rb_export
    run_make(res.directory, "main")
    out = parse_main(subprocess.run(["./main"], cwd=res.directory, capture_output=True, text=True, check=True).stdout)
    s = rb_system
    t = CASE.dt_out * np.arange(round(CASE.t_final / CASE.dt_out) + 1)
    ref = casmom.propagate(s, t, mean0=CASE.mean0, cov0=CASE.cov0, solver=casmom.Cvodes(rtol=1e-12, atol=1e-18))
    assert out["t"] == CASE.t_final
    # Closed form, exact for the rigid body: E[K](t) = 1/2 (mu0^T J mu0 + tr(J cov0)) + t/2 tr(J^-1 Q)
    J, Q = CASE.factory().param("J").default, CASE.factory().param("Q").default
    ek = 0.5 * (CASE.mean0 @ (J * CASE.mean0) + np.sum(J * np.diag(CASE.cov0))) + CASE.t_final / 2 * np.sum(Q / J)
    assert abs(out["K_mean"] - ek) <= 1e-12 * ek
    # RK4 with h = 0.025 s: error ~1e-15 (scaled from the step-halving test), so the
    # difference is CVODES' own (rtol 1e-12, accumulated over 1000 outputs)
    for u in ("K", "H2"):
        assert abs(out[f"{u}_mean"] - ref.invariants[u].mean[-1]) <= 1e-9 * abs(ref.invariants[u].mean[-1])
        assert abs(out[f"{u}_var"] - ref.invariants[u].var[-1]) <= 1e-9 * abs(ref.invariants[u].var[-1])
    for k, name in enumerate(s.state_names):
        assert abs(out[f"mean[{name}]"] - ref.mean[-1, k]) <= 1e-9 * np.abs(ref.mean[-1]).max()


def test_export_model_main_matches_the_exact_ornstein_uhlenbeck_moments(tmp_path):
    res = export_model("ornstein-uhlenbeck", tmp_path / "ou")
    run_make(res.directory, "main")
    out = parse_main(subprocess.run(["./main"], cwd=res.directory, capture_output=True, text=True, check=True).stdout)
    case = MODELS["ornstein-uhlenbeck"]
    T = case.t_final
    # dx = -x dt + dB, Q = I: mean(T) = e^-T mean0, cov(T) = e^-2T cov0 + (1 - e^-2T)/2 I
    mean = np.exp(-T) * case.mean0
    cov = np.exp(-2 * T) * case.cov0 + (1 - np.exp(-2 * T)) / 2 * np.eye(2)
    # RK4 with h = 0.0125: local error ~h^5/120 per step, global ~1e-10 relative
    assert rel([out["mean[x1]"], out["mean[x2]"]], mean) < 1e-8
    assert rel([out["cov[x1,x1]"], out["cov[x2,x2]"]], np.diag(cov)) < 1e-8
    assert out["cov[x1,x2]"] == 0.0


def test_readme_documents_every_entry_of_m_and_p_with_units(rb_system, rb_export):
    res, _ = rb_export
    text = res.readme.read_text()
    for k, name in enumerate(rb_system.names):
        assert re.search(rf"^\| {k} \| `RIGID_BODY_M_\w+` \| `{re.escape(name)}` \|", text, flags=re.M), name
    assert "| 0 | `J[0]` | kg m^2 |" in text and "| 5 | `Q[2]` | N^2 m^2 s |" in text
    assert "| E[w1] | rad/s |" in text and "| Var K | J^2 |" in text
    layout = res.layout_header.read_text()
    assert "#define RIGID_BODY_M_K_VAR 10 " in layout and "#define RIGID_BODY_P_Q 3 " in layout


# -- the compiled right-hand side inside propagate -----------------------------------------
# a closure this test expects to be inadequate: its warning is expected
@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
@pytest.mark.parametrize("method", ["adams", "bdf"])
def test_compiled_rhs_matches_the_virtual_machine(method, tmp_path, monkeypatch):
    monkeypatch.setenv("CASMOM_CACHE_DIR", str(tmp_path))
    s = casmom.MomentSystem(rigid_body(), "gaussian")
    t = np.linspace(0, 100, 201)
    kw = dict(mean0=CASE.mean0, cov0=CASE.cov0)
    vm = casmom.propagate(s, t, **kw, solver=casmom.Cvodes(method=method, reuse_compiled=False))
    cc = casmom.propagate(s, t, **kw, solver=casmom.Cvodes(method=method, compiled=True))
    assert cc.meta["solver"]["compiled"] is True
    assert rel(cc.cov, vm.cov) <= 1e-12 and rel(cc.mean, vm.mean) <= 1e-12
    for u in ("K", "H2"):
        assert rel(cc.invariants[u].var, vm.invariants[u].var) <= 1e-12


def test_compiled_failure_path_reports_like_the_virtual_machine(tmp_path, monkeypatch):
    """max_num_steps=1 makes CVODES fail: the interval-by-interval stepper (also compiled)
    must localize it exactly as the virtual-machine path does."""
    monkeypatch.setenv("CASMOM_CACHE_DIR", str(tmp_path))
    s = casmom.MomentSystem(rigid_body(), "gaussian")
    errs = []
    for compiled in (False, True):
        with pytest.raises(casmom.IntegrationError) as exc:
            casmom.propagate(
                s, [0, 1, 2], mean0=CASE.mean0, cov0=CASE.cov0, solver=casmom.Cvodes(max_num_steps=1, compiled=compiled)
            )
        errs.append(exc.value)
    assert str(errs[0]) == str(errs[1]) and "between t = 0 and t = 1" in str(errs[1])
    assert np.array_equal(errs[0].solution.t, errs[1].solution.t)
    # The compiled one-interval stepper itself (dm/dtau = h rhs(t0 + h tau, m, p)) against
    # the virtual-machine one, on an interval where it succeeds.
    from casmom.failure import stepper as _stepper

    m0 = casmom.initial_moments(s, CASE.mean0, CASE.cov0)
    # its parameters: (p, the growth guard's weights g -- 0: unguarded --, t0, h)
    pt = np.concatenate([s.sde.flat_params(s.sde.resolve_params()), np.zeros(s.size), [3.0, 7.5]])
    got = [np.array(_stepper(s, casmom.Cvodes(compiled=c))(x0=m0, p=pt)["xf"]) for c in (False, True)]
    assert rel(got[1], got[0]) <= 1e-12 and rel(got[0], m0) > 1e-3  # it did move


def test_compiled_library_is_cached_by_source_and_compiler_command(tmp_path, monkeypatch):
    # The key covers the source, the full compiler command line ($CC with its words) and the
    # compiler's version: a cache hit asks the compiler its version but never compiles; another
    # $CC is another library; without the compiler a cached library cannot be trusted (its key
    # is unknown), so it is not used.
    monkeypatch.setenv("CASMOM_CACHE_DIR", str(tmp_path))
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "cc-wrapper"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {shlex.quote(str(log))}\nexec {shlex.join(find_compiler())} "$@"\n')
    wrapper.chmod(0o700)
    monkeypatch.setenv("CC", str(wrapper))
    compiles = lambda: [ln for ln in log.read_text().splitlines() if " -o " in f" {ln} "]  # noqa: E731
    libs = lambda: sorted((tmp_path / "compiled").glob("*.so"))  # noqa: E731
    # error_estimate=False: the estimate's sampled check compiles a Monte Carlo kernel of its own
    kw = dict(mean0=CASE.mean0, cov0=CASE.cov0, solver=casmom.Cvodes(compiled=True), error_estimate=False)
    casmom.propagate(casmom.MomentSystem(rigid_body()), [0, 1], **kw)
    assert len(libs()) == 1 and len(compiles()) == 1
    # Same model, new system object: found in the cache, not compiled again.
    sol = casmom.propagate(casmom.MomentSystem(rigid_body()), [0, 1], **kw)
    assert sol.status == "success" and len(libs()) == 1 and len(compiles()) == 1
    # Another command line (a flag in $CC): another library.
    monkeypatch.setenv("CC", f"{wrapper} -fno-fast-math")
    casmom.propagate(casmom.MomentSystem(rigid_body()), [0, 1], **kw)
    assert len(libs()) == 2 and len(compiles()) == 2
    # No compiler: the cached library's key cannot be computed, so it is not used.
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.raises(CompilerNotFoundError, match="no-such-compiler"):
        casmom.propagate(casmom.MomentSystem(rigid_body()), [0, 1], **kw)
    monkeypatch.delenv("CC")
    casmom.propagate(
        casmom.MomentSystem(ornstein_uhlenbeck()), [0, 1], mean0=[1, 1], cov0=0.1, solver=casmom.Cvodes(compiled=True)
    )
    assert len(libs()) == 3  # OU with the default compiler: one more


_ANSWER = "int casmom_test_answer(void) { return 42; }\n"


def _answer(path):
    lib = ctypes.CDLL(str(path))
    lib.casmom_test_answer.restype = ctypes.c_int
    return lib.casmom_test_answer()


def _replace_bytes(path, data):
    """New content under the same name, as a new inode (never in place: a library mapped by
    this process must not change under it)."""
    tmp = path.with_name(path.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def test_planted_library_is_rebuilt_never_loaded(tmp_path):
    # A library planted under the cached name (here one whose constructor leaves a marker
    # file when loaded) has no matching record: it must be rebuilt, and never run.
    from casmom.codegen.compiler import load_library, shared_library

    cache = tmp_path / "cache"
    lib = shared_library(_ANSWER, stem="answer", cache_dir=cache)  # built, not loaded
    marker = tmp_path / "planted-code-ran"
    evil = tmp_path / "evil.c"
    evil.write_text(
        "#include <stdio.h>\n"
        f'__attribute__((constructor)) static void planted(void) {{ FILE *h = fopen("{marker}", "w"); '
        "if (h) fclose(h); }\nint casmom_test_answer(void) { return 666; }\n"
    )
    _replace_bytes(lib, compile_c([evil], tmp_path / "evil.so").read_bytes())
    with pytest.warns(RuntimeWarning, match=r"does not match the hash recorded when it was built.*rebuilding"):
        got = load_library(_ANSWER, _answer, stem="answer", cache_dir=cache)
    assert got == 42 and not marker.exists()


def test_truncated_library_is_rebuilt_never_loaded(tmp_path):
    # A truncated .so used to be loaded and crash later runs with SIGBUS.
    from casmom.codegen.compiler import load_library, shared_library

    cache = tmp_path / "cache"
    lib = shared_library(_ANSWER, stem="answer", cache_dir=cache)
    _replace_bytes(lib, lib.read_bytes()[: lib.stat().st_size // 3])
    with pytest.warns(RuntimeWarning, match="does not match the hash recorded"):
        assert load_library(_ANSWER, _answer, stem="answer", cache_dir=cache) == 42
    # A library whose record was rewritten to match damaged bytes fails to load: rebuilt, then loaded.
    lib2 = shared_library(_ANSWER.replace("42", "43"), stem="answer", cache_dir=cache)
    _replace_bytes(lib2, b"not an ELF file")
    record = lib2.with_name(lib2.name + ".sha256")
    rec = json.loads(record.read_text())
    rec["sha256"] = hashlib.sha256(b"not an ELF file").hexdigest()
    record.write_text(json.dumps(rec))
    with pytest.warns(RuntimeWarning, match="loading the cached library .* failed"):
        assert load_library(_ANSWER.replace("42", "43"), _answer, stem="answer", cache_dir=cache) == 43


def test_cache_directory_is_private_and_checked(tmp_path, monkeypatch):
    import stat
    import tempfile

    from casmom.codegen.compiler import UnsafeCacheError, cache_directory

    made = cache_directory(tmp_path / "new" / "cache")
    for d in (made, made.parent):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(UnsafeCacheError, match=r"group- or world-writable \(mode 777\).*chmod 700"):
        cache_directory(shared)
    if os.getuid() == 0:  # a directory of another user (only root can make one here)
        other = tmp_path / "other"
        other.mkdir(mode=0o700)
        os.chown(other, 65534, 65534)
        with pytest.raises(UnsafeCacheError, match="owned by uid 65534, not by this user"):
            cache_directory(other)
    # The default location unusable (its parent is a file): a private directory of this
    # process, not a predictable shared name under /tmp.
    monkeypatch.delenv("CASMOM_CACHE_DIR", raising=False)
    (tmp_path / "afile").write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "afile"))
    fb = cache_directory()
    assert fb.parent == Path(tempfile.gettempdir()) and fb.name.startswith("casmom-cache-") and len(fb.name) > 16
    assert stat.S_IMODE(fb.stat().st_mode) == 0o700 and fb.stat().st_uid == os.getuid()


# -- bad input ---------------------------------------------------------------------------
def test_missing_compiler_errors_name_the_fix(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/bin/cc")
    with pytest.raises(CompilerNotFoundError, match=r"'/nonexistent/bin/cc'.*environment variable CC.*set CC to"):
        find_compiler()
    monkeypatch.delenv("CC")
    monkeypatch.setenv("PATH", str(tmp_path))  # an empty directory: no cc, gcc or clang
    no_cc = r"no C compiler found.*\['cc', 'gcc', 'clang'\].*apt-get install gcc"
    with pytest.raises(CompilerNotFoundError, match=no_cc):
        find_compiler()
    monkeypatch.setenv("CC", "ccache-not-here gcc")
    with pytest.raises(CompilerNotFoundError, match="'ccache-not-here'"):
        find_compiler()


def test_compile_error_carries_the_diagnostics(tmp_path):
    src = tmp_path / "bad.c"
    src.write_text("int f(void) { return undeclared_name; }\n")
    with pytest.raises(casmom.codegen.CompileError, match=r"(?s)exit status.*undeclared_name"):
        compile_c([src], tmp_path / "bad.so")


def test_existing_directory_is_not_overwritten_without_permission(rb_system, tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"already exists and holds 1 entry \(notes.txt\); pass overwrite=True"):
        export_c(rb_system, d)
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]
    res = export_c(rb_system, d, overwrite=True)
    assert (d / "notes.txt").read_text() == "mine" and res.source.exists()
    with pytest.raises(ValueError, match="exists and is not a directory"):
        export_c(rb_system, d / "notes.txt", overwrite=True)
    with pytest.raises(TypeError, match="overwrite=...\\) must be True or False"):
        export_c(rb_system, tmp_path / "new", overwrite="yes")


def test_bad_arguments_are_explained(rb_system, tmp_path):
    d = tmp_path / "x"
    with pytest.raises(TypeError, match="needs a casmom.MomentSystem, got SDE; build one with casmom.make_system"):
        export_c(rigid_body(), d)
    with pytest.raises(ValueError, match=r"prefix='my-model'.*use e.g. prefix='my_model'"):
        export_c(rb_system, d, prefix="my-model")
    with pytest.raises(ValueError, match=r"prefix='int'.*not a C keyword"):
        export_c(rb_system, d, prefix="int")
    with pytest.raises(ValueError, match="steps_per_output must be a positive int.*got 0"):
        export_c(rb_system, d, steps_per_output=0)
    with pytest.raises(ValueError, match=r"not a whole number of output intervals dt_out = 0.3"):
        export_c(rb_system, d, dt_out=0.3)
    with pytest.raises(ValueError, match="t_final > t0"):
        export_c(rb_system, d, t_final=-1.0)
    with pytest.raises(ValueError, match="mean0 must have shape"):
        export_c(rb_system, d, mean0=[1.0, 2.0])
    with pytest.raises(ValueError, match="unknown parameter"):
        export_c(rb_system, d, params={"K": 1.0})
    tv = casmom.MomentSystem(timevarying_sde())
    with pytest.raises(ValueError, match=r"no registered case.*main.c needs mean0=, t_final="):
        export_c(tv, d, cov0=0.1, dt_out=0.1)
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        export_model("nope", d)
    assert not d.exists()  # nothing is written when the arguments are wrong
    with pytest.raises(TypeError, match=r"Cvodes\(compiled=...\) must be True or False, got 'yes'"):
        casmom.Cvodes(compiled="yes")


@given(st.text(max_size=30))
def test_c_identifier_always_gives_a_safe_identifier(name):
    s = c_identifier(name)
    assert re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", s) and "__" not in s
    assert s not in C_RESERVED and not s.lower().startswith("casadi")


def test_c_identifier_examples():
    assert c_identifier("rigid-body") == "rigid_body"
    assert c_identifier("2body") == "m_2body"
    assert c_identifier("  ") == "model"
    assert c_identifier("double") == "double_"


def test_units_of_higher_moment_entries():
    from casmom.codegen.templates import _monomial_unit

    assert _monomial_unit("w1^2*w2", {"w1": "rad/s", "w2": "rad/s"}) == "(rad/s)^3"
    assert _monomial_unit("x*y^2", {"x": "m", "y": "kg m"}) == "m (kg m)^2"
    assert _monomial_unit("z", {"x": "m"}) is None  # not a state: unit unknown, README shows '?'


# -- names cannot escape into C or the shell ---------------------------------------------------
def test_hostile_names_cannot_escape_string_literals_or_comments(tmp_path):
    # State names and units that would break out of a C string literal through a trigraph
    # (``??/`` is a backslash under -trigraphs: it used to escape the closing quote and let a
    # name run code from ./main), or out of a comment (``*/``, a trailing ``??/`` splicing the
    # next line). Compiled with -std=c99 -trigraphs -Wall -Werror (trigraph warnings are
    # errors): main must build and print every name exactly, and run nothing else.
    import casadi as ca

    from casmom.sde import SDE

    marker = tmp_path / "PWNED"
    names = ("x??/", f'y"); system("touch {marker}"); ("', "z*/ int evil; /*??/")
    x = ca.SX.sym("x", 3)
    sde = SDE(state=x, drift=-x, diffusion=ca.SX.eye(3), state_names=names, name="hostile",
              units={"state": "m??/ */ ??= ??("})
    res = export_c(casmom.MomentSystem(sde, "gaussian"), tmp_path / "exp", mean0=[1.0, 2.0, 3.0], cov0=0.1,
                   t_final=1.0, dt_out=0.5)
    for f in (res.main, res.layout_header):
        text = f.read_text()
        assert "??" not in text.replace("\\?\\?", "")  # no trigraph anywhere in what casmom wrote
    exe = compile_c([res.main, res.source], tmp_path / "main",
                    flags=["-std=c99", "-trigraphs", "-Wall", "-Wtrigraphs", "-Werror", f"-I{res.directory}"])
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    assert not marker.exists()
    printed = dict(line.split(" = ", 1) for line in out.strip().splitlines())
    # Provenance: dx = -x dt + dB, so dm/dt = -m; 8 classical RK4 steps of h = 1/8 multiply m by
    # R(h)^8, R(h) = 1 - h + h^2/2 - h^3/6 + h^4/24 (closed form of RK4 on a linear ODE)
    h = 0.125
    R = 1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24
    for k, nm in enumerate(names):
        assert abs(float(printed[f"mean[{nm}]"]) - R**8 * (k + 1)) < 1e-14 * (k + 1)


def test_build_hint_is_shell_quoted(tmp_path):
    from casmom.codegen.export import build_hint

    d = tmp_path / "out dir; touch PWNED"
    hint = build_hint(d)
    assert shlex.split(hint) == ["make", "-C", str(d), "&&", str(d / "main")]
    res = export_model("ornstein-uhlenbeck", d)
    assert res.build_command == hint
