"""Parameter sweeps: values against single propagate calls and exact solutions, failure
isolation, checkpoints and resumption (also after a real kill), the Dask backend against
the local one, labelled outputs, plots, bad input, the command line."""

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from exact import linear_moments

from casmom import Cvodes, propagate
from casmom.closures import LinearizedClosure
from casmom.models import MODELS, ornstein_uhlenbeck, rigid_body
from casmom.moments import make_system
from casmom.realizability import first_not_psd
from casmom.sweep import Backend, LocalBackend, SweepResult, plot_heatmap, plot_line, sweep
from casmom.sweep.driver import parts_directory

CASE = MODELS["rigid-body"]


@pytest.fixture(scope="module")
def rb():
    return make_system(rigid_body(), "gaussian")


def _rb_kw(**over):
    kw = dict(t=100.0, mean0=CASE.mean0, cov0=CASE.cov0)
    kw.update(over)
    return kw


# -- values ---------------------------------------------------------------------------------
# a closure this test expects to be inadequate: its warning is expected
@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_sweep_equals_single_propagate_calls(rb):
    # Provenance: each point recomputed by an independent single casmom.propagate call
    # with the same solver and time grid.
    t = np.linspace(0.0, 100.0, 6)
    grid = {"J[1]": [11.0, 12.5, 13.0], "Q[0]": [0.004, 0.006]}
    zipped = {"mean0[2]": [0.01, 0.03], "cov0[0,1]": [0.0, 5e-6]}
    res = sweep(
        rb,
        grid=grid,
        zip=zipped,
        t=t,
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        outputs=["mean", "cov@60", "K.mean@t", "K.var", "H2.mean", "H2.var@t"],
        chunk_size=5,
    )
    assert res.dims == ("J[1]", "Q[0]", "zip") and res.shape == (3, 2, 2)
    assert res.success.all()
    for i, j1 in enumerate(grid["J[1]"]):
        for k, q0 in enumerate(grid["Q[0]"]):
            for z in range(2):
                mean0 = CASE.mean0.copy()
                mean0[2] = zipped["mean0[2]"][z]
                cov0 = CASE.cov0.copy()
                cov0[0, 1] = cov0[1, 0] = zipped["cov0[0,1]"][z]
                sol = propagate(rb, t, mean0=mean0, cov0=cov0, params={"J": [10.0, j1, 14.0], "Q": [q0, 0.002, 0.003]})
                ix = (i, k, z)
                np.testing.assert_allclose(res["mean"][ix], sol.mean[-1], rtol=1e-12, atol=0)
                np.testing.assert_allclose(res["cov"][ix], sol.cov[3], rtol=1e-12, atol=1e-22)
                np.testing.assert_allclose(res["K_mean"][ix], sol.invariants["K"].mean, rtol=1e-12)
                np.testing.assert_allclose(res["K_var"][ix], sol.invariants["K"].var[-1], rtol=1e-12)
                np.testing.assert_allclose(res["H2_mean"][ix], sol.invariants["H2"].mean[-1], rtol=1e-12)
                np.testing.assert_allclose(res["H2_var"][ix], sol.invariants["H2"].var, rtol=1e-12)
    assert res.variables["cov"]["t"] == 60.0 and res.variables["K_mean"]["t"] is None


def test_linear_sde_sweep_is_exact():
    # Provenance: closed-form moments of the linear SDE (expm and Van Loan's Gramian, tests/exact.py).
    # A[0,1] checks the column-major layout of a matrix parameter (an upper, off-diagonal entry).
    system = make_system(ornstein_uhlenbeck(), "gaussian")
    a00, a01, b11 = [-2.0, -0.5], [0.0, 0.7], [0.5, 1.5]
    t = np.linspace(0.0, 2.0, 5)
    m0 = np.array([1.0, -0.5])
    S0 = np.array([[0.2, 0.05], [0.05, 0.1]])
    res = sweep(
        system,
        grid={"A[0,0]": a00, "A[0,1]": a01},
        zip={"B[1,1]": b11},
        t=t,
        mean0=m0,
        cov0=S0,
        outputs=["mean@t", "cov@t"],
        solver=Cvodes(rtol=1e-11, atol=1e-14),
    )
    for i, a in enumerate(a00):
        for j, c in enumerate(a01):
            for k, b in enumerate(b11):
                A = np.array([[a, c], [0.0, -1.0]])
                B = np.diag([1.0, b])
                mean, cov = linear_moments(A, B, np.eye(2), m0, S0, t)
                np.testing.assert_allclose(res["mean"][i, j, k], mean, rtol=1e-8, atol=1e-12)
                np.testing.assert_allclose(res["cov"][i, j, k], cov, rtol=1e-8, atol=1e-12)


def test_whole_vector_axis_and_fixed_params(rb):
    # Provenance: single propagate calls at the two inertia vectors with Q fixed by params=.
    Js = np.array([[10.0, 12.0, 14.0], [9.0, 11.0, 15.0]])
    res = sweep(rb, grid={"J": Js}, params={"Q": [0.001, 0.002, 0.004]}, outputs=["K.var"], **_rb_kw())
    for i, J in enumerate(Js):
        sol = propagate(rb, [0.0, 100.0], mean0=CASE.mean0, cov0=CASE.cov0, params={"J": J, "Q": [0.001, 0.002, 0.004]})
        np.testing.assert_allclose(res["K_var"][i], sol.invariants["K"].var[-1], rtol=1e-12)
    np.testing.assert_array_equal(res.coords["J"], Js)


# -- failures -------------------------------------------------------------------------------
def test_failing_points_are_recorded_and_good_points_kept(rb):
    # Provenance of the good values: the same points in a sweep without the bad ones.
    # Bad points: J[1] <= 0 (declared positive -> never integrated), and a torque noise
    # so large that CVODES exceeds max_num_steps (integrator failure, caught by CasADi).
    solver = Cvodes(max_num_steps=2000)
    j1 = [11.0, -1.0, 0.0, 13.0]
    q0 = [0.005, 300.0, 0.004]
    res = sweep(
        rb, grid={"J[1]": j1, "Q[0]": q0}, outputs=["K.mean", "K.var", "mean"], solver=solver, chunk_size=4, **_rb_kw()
    )
    good = sweep(
        rb,
        grid={"J[1]": [11.0, 13.0], "Q[0]": [0.005, 0.004]},
        outputs=["K.mean", "K.var", "mean"],
        solver=solver,
        **_rb_kw(),
    )
    st = res.status
    assert (st[[1, 2], :] == "invalid_input").all()
    assert "parameter 'J' must be > 0" in res.message[1, 0] and "-1." in res.message[1, 0]
    assert st[0, 1] == "integrator_failed" and st[3, 1] == "integrator_failed"
    assert "max_num_steps=2000" in res.message[0, 1] and "Cvodes(max_num_steps=...)" in res.message[0, 1]
    assert np.isnan(res["K_var"][0, 1]) and np.isnan(res["mean"][1, 0]).all()
    for a, ga in ((0, 0), (3, 1)):
        for b, gb in ((0, 0), (2, 1)):
            assert st[a, b] == "success"
            for var in ("K_mean", "K_var", "mean"):
                np.testing.assert_array_equal(res[var][a, b], good[var][ga, gb])
    assert {f[1] for f in res.failures()} == {"invalid_input", "integrator_failed"}
    assert res.point((1, 0)) == {"J[1]": -1.0, "Q[0]": 0.005}  # what to propagate alone to reproduce it


def test_noise_and_initial_covariance_checked_per_point(rb):
    # A negative torque-noise intensity (declared non-negative) and an indefinite cov0
    # (|cov0[0,1]| > sqrt(cov0[0,0] cov0[1,1]) = 2e-5) are invalid points, not errors.
    res = sweep(rb, grid={"Q[2]": [0.003, -0.001]}, zip={"cov0[0,1]": [0.0, 3e-5]}, outputs=["K.var"], **_rb_kw())
    assert res.status.tolist() == [["success", "invalid_input"], ["invalid_input", "invalid_input"]]
    assert "'Q' must be >= 0" in res.message[1, 0]
    assert "initial covariance cov0 is not positive semi-definite" in res.message[0, 1]


# -- checkpoints and resumption ---------------------------------------------------------------
class _StopAfter(Backend):
    """Test double: runs chunks locally and raises after ``k`` of them, as a kill would."""

    name = "stop-after"

    def __init__(self, k):
        self.k = k

    @property
    def threads_per_task(self):
        return 1

    def map(self, fn, specs, shared=None):
        for i, spec in enumerate(specs):
            if i == self.k:
                raise KeyboardInterrupt("simulated interruption")
            yield i, fn(shared, spec)


def test_interrupted_sweep_resumes_without_recomputing(rb, tmp_path):
    # Provenance: the uninterrupted sweep (no store) of the same grid.
    kw = dict(
        grid={"J[1]": np.linspace(11, 13, 5), "Q[0]": [0.004, 0.005, 0.006]},
        outputs=["K.var", "cov"],
        chunk_size=2,
        **_rb_kw(),
    )
    ref = sweep(rb, **kw)
    out = tmp_path / "study.npz"
    with pytest.raises(KeyboardInterrupt):
        sweep(rb, backend=_StopAfter(3), store=out, **kw)
    parts = parts_directory(out)
    files = sorted(parts.glob("chunk_*.npz"))
    assert len(files) == 3 and not out.exists()
    stamps = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in files}
    res = sweep(rb, store=out, **kw)
    assert res.meta["chunks_loaded"] == 3 and res.meta["chunks_computed"] == res.meta["chunks"] - 3 == 5
    for f in files:  # finished chunks were read, not rewritten
        assert (f.stat().st_ino, f.stat().st_mtime_ns) == stamps[f.name]
    for var in ("K_var", "cov"):
        np.testing.assert_array_equal(res[var], ref[var])
    back = SweepResult.from_npz(out)
    np.testing.assert_array_equal(back["K_var"], ref["K_var"])
    assert back.dims == ref.dims and (back.status == "success").all()
    again = sweep(rb, store=out, **kw)  # everything on disk: nothing recomputed
    assert again.meta["chunks_computed"] == 0


_KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from casmom.models import MODELS, rigid_body
    from casmom.moments import make_system
    from casmom.sweep import LocalBackend, sweep

    class Slow(LocalBackend):
        # After the first chunk has been handed over (and stored), block until killed: the
        # parent's SIGKILL then lands mid-way whatever the machine's speed.
        def map(self, fn, specs, shared=None):
            for i, r in super().map(fn, specs, shared):
                yield i, r
                time.sleep(3600)

    case = MODELS["rigid-body"]
    sweep(make_system(rigid_body(), "gaussian"), grid={"J[1]": np.linspace(11, 13, 6), "Q[0]": [0.004, 0.006]},
          outputs=["K.mean", "K.var"], t=100.0, mean0=case.mean0, cov0=case.cov0, chunk_size=2,
          backend=Slow(threads=1), store=sys.argv[1])
    """
)


def test_killed_process_resumes_and_equals_uninterrupted(rb, tmp_path):
    # A real SIGKILL after the first chunk file appears; the resumed sweep must equal an
    # uninterrupted one (provenance) and load, not recompute, what the killed run finished.
    out = tmp_path / "killed.nc"
    script = tmp_path / "run_sweep.py"
    script.write_text(_KILL_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parts = parts_directory(out)
    deadline = time.monotonic() + 300  # only reached if the child never writes a chunk
    try:
        while time.monotonic() < deadline and not list(parts.glob("chunk_*.npz")):
            if proc.poll() is not None:
                pytest.fail(f"the sweep process ended early: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    finished = sorted(parts.glob("chunk_*.npz"))
    assert len(finished) == 1 and not out.exists()
    kw = dict(
        grid={"J[1]": np.linspace(11, 13, 6), "Q[0]": [0.004, 0.006]},
        outputs=["K.mean", "K.var"],
        chunk_size=2,
        **_rb_kw(),
    )
    res = sweep(rb, store=out, **kw)
    assert res.meta["chunks_loaded"] == len(finished) and res.meta["chunks_computed"] == 6 - len(finished)
    ref = sweep(rb, **kw)
    for var in ("K_mean", "K_var"):
        np.testing.assert_array_equal(res[var], ref[var])
    xr = pytest.importorskip("xarray")
    with xr.open_dataset(out) as ds:
        np.testing.assert_array_equal(ds["K_var"].values, ref["K_var"])


def test_different_grid_with_same_file_is_refused(rb, tmp_path):
    out = tmp_path / "s.npz"
    sweep(rb, grid={"J[1]": [11.0, 12.0]}, outputs=["K.var"], store=out, **_rb_kw())
    with pytest.raises(ValueError, match=r"belongs to a different sweep \(differs in: grid\).*another output file"):
        sweep(rb, grid={"J[1]": [11.0, 12.5]}, outputs=["K.var"], store=out, **_rb_kw())
    with pytest.raises(ValueError, match=r"differs in: outputs"):
        sweep(rb, grid={"J[1]": [11.0, 12.0]}, outputs=["K.mean"], store=out, **_rb_kw())


# -- the Dask backend -----------------------------------------------------------------------
def test_dask_backend_equals_local(rb):
    distributed = pytest.importorskip("distributed")
    # Provenance: the local backend on the same grid (same integrator, same floating point).
    kw = dict(
        grid={"J[1]": np.linspace(11, 13, 4), "Q[0]": [0.004, 0.005, 0.006]},
        zip={"mean0[0]": [0.01, 0.02]},
        outputs=["K.mean", "K.var", "mean"],
        chunk_size=3,
        sensitivities=["Q[0]"],
        **_rb_kw(),
    )
    local = sweep(rb, **kw)
    # Workers in this process, talking TCP: the plan is still pickled, shipped and rebuilt on
    # each worker (hence one build per worker), but no worker process is spawned. Spawning was
    # what failed under load: a Nanny whose process start outlasts death_timeout closes itself
    # while still 'starting', and distributed's Nanny.kill asserts on that status (the tornado
    # AssertionError "Status.starting" seen once); the cluster never came up.
    # The scheduler= path opens its own Client: it does so in another process, as a user would
    # (two sync Clients sharing one process and the in-process cluster's event loop raised
    # tornado's "_StreamBuffer.advance" AssertionError once under load: a test artefact, not
    # a casmom failure).
    script = f"""
import sys, numpy as np
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from casmom import make_system
from casmom.models import rigid_body
from casmom.sweep import sweep
from casmom.models import get_case
case = get_case("rigid-body")
res = sweep(make_system(rigid_body(), "gaussian"), backend="dask", scheduler=sys.argv[1],
            grid={{"J[1]": np.linspace(11, 13, 4), "Q[0]": [0.004, 0.005, 0.006]}},
            zip={{"mean0[0]": [0.01, 0.02]}}, outputs=["K.mean", "K.var", "mean"],
            chunk_size=3, sensitivities=["Q[0]"], t=100.0, mean0=case.mean0, cov0=case.cov0)
np.savez(sys.argv[2], K_mean=res["K_mean"], K_var=res["K_var"], mean=res["mean"], sK=res.sensitivities["K_var"],
         workers=res.meta["backend"]["workers"], chunks=res.meta["chunks"], builds=res.meta["function_builds"])
"""
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=":0"
    ) as cluster:
        with distributed.Client(cluster, timeout=30) as client:
            remote = sweep(rb, backend=client, **kw)
        out = Path(tempfile.mkdtemp()) / "by_address.npz"
        proc = subprocess.run([sys.executable, "-c", script, cluster.scheduler_address, str(out)],
                              capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert remote.meta["backend"]["name"] == "dask" and remote.meta["backend"]["workers"] == 2
    assert remote.meta["chunks"] == 8 and 1 <= remote.meta["function_builds"] <= 2  # once per worker
    for var in ("K_mean", "K_var", "mean"):
        np.testing.assert_array_equal(remote[var], local[var])
    np.testing.assert_array_equal(remote.sensitivities["K_var"], local.sensitivities["K_var"])
    by_address = np.load(out)
    assert int(by_address["workers"]) == 2 and int(by_address["chunks"]) == 8 and 1 <= int(by_address["builds"]) <= 2
    for var in ("K_mean", "K_var", "mean"):
        np.testing.assert_array_equal(by_address[var], local[var])
    np.testing.assert_array_equal(by_address["sK"], local.sensitivities["K_var"])


def test_unreachable_scheduler_is_explained():
    pytest.importorskip("distributed")
    import socket

    from casmom.sweep import DaskBackend

    with socket.socket() as sock:  # a loopback port that was free a moment ago: nothing listens there
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(ValueError, match=rf"could not reach the Dask scheduler at '{address}'.*check the address"):
        DaskBackend(address=address, timeout=1)
    with pytest.raises(ValueError, match="needs exactly one of client="):
        DaskBackend()


def test_local_process_pool_equals_threads(rb):
    # Provenance: the default (threaded) local backend on the same grid.
    kw = dict(
        grid={"J[1]": np.linspace(11, 13, 5), "Q[0]": [0.004, 0.006]},
        outputs=["K.var", "mean"],
        chunk_size=3,
        **_rb_kw(),
    )
    ref = sweep(rb, **kw)
    with LocalBackend(workers=2, processes=True) as backend:
        res = sweep(rb, backend=backend, **kw)
        again = sweep(rb, backend=backend, **kw)  # the pool is reused
    assert res.meta["backend"]["processes"] is True and res.meta["chunks"] == 4
    for out in (res, again):
        for var in ("K_var", "mean"):
            np.testing.assert_array_equal(out[var], ref[var])


def test_local_backend_maps_any_chunk_function():
    # The backend is generic (Monte Carlo chunks use it too): results arrive by index.
    def chunk(shared, spec):
        rng = np.random.default_rng(spec)
        return shared * rng.standard_normal(1000).mean()

    serial = dict(LocalBackend().map(chunk, range(6), 2.0))
    threaded = dict(LocalBackend(workers=3).map(chunk, range(6), 2.0))
    assert sorted(threaded) == list(range(6))
    for i in range(6):  # provenance: numpy's seeded generator evaluated directly
        assert threaded[i] == serial[i] == 2.0 * np.random.default_rng(i).standard_normal(1000).mean()


# -- labelled results, files, plots, progress -------------------------------------------------
def test_xarray_netcdf_and_plots(rb, tmp_path):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("netCDF4")
    res = sweep(
        rb,
        grid={"J[1]": [11.0, 12.0, 13.0], "Q[0]": [0.004, 0.005]},
        outputs=["K.mean@t", "K.var", "mean"],
        t=np.linspace(0, 100, 3),
        mean0=CASE.mean0,
        cov0=CASE.cov0,
        store=tmp_path / "r.nc",
    )
    ds = res.to_xarray()
    assert ds["K_var"].dims == ("J[1]", "Q[0]") and ds["K_mean"].dims == ("J[1]", "Q[0]", "t")
    assert ds["mean"].dims == ("J[1]", "Q[0]", "state") and list(ds["state"].values) == ["w1", "w2", "w3"]
    assert ds["K_var"].attrs["units"] == "(J)^2" and ds["K_var"].attrs["t"] == 100.0
    assert ds["J[1]"].attrs["units"] == "kg m^2" and ds["Q[0]"].attrs["units"] == "N^2 m^2 s"
    with xr.open_dataset(tmp_path / "r.nc") as disk:
        np.testing.assert_array_equal(disk["K_var"].values, res["K_var"])
        np.testing.assert_array_equal(disk["J[1]"].values, [11.0, 12.0, 13.0])
        assert (disk["status"].values == "success").all()
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2)
    arts = plot_heatmap(res, "K_var", x="Q[0]", y="J[1]", ax=a1)
    assert len(arts) == 2  # the mesh and its colorbar
    np.testing.assert_array_equal(np.asarray(arts[0].get_array()).reshape(3, 2), res["K_var"])
    lines = plot_line(res, "K_var", x="J[1]", select={"Q[0]": 1}, ax=a2)
    np.testing.assert_array_equal(lines[0].get_ydata(), res["K_var"][:, 1])
    with pytest.raises(ValueError, match=r"fix the other swept dimensions \['Q\[0\]'\] by index"):
        plot_line(res, "K_var", x="J[1]", ax=a2)
    with pytest.raises(ValueError, match="is a time series"):
        plot_line(res, "K_mean", x="J[1]", select={"Q[0]": 0}, ax=a2)
    plt.close(fig)


def test_progress_reports_eta(rb):
    calls = []
    sweep(
        rb,
        grid={"J[1]": np.linspace(11, 13, 6)},
        outputs=["K.var"],
        chunk_size=2,
        progress=lambda done, total, elapsed, eta: calls.append((done, total, eta)),
        **_rb_kw(),
    )
    assert [c[0] for c in calls] == [2, 4, 6] and all(c[1] == 6 for c in calls)
    assert calls[-1][2] == 0.0 and np.isfinite(calls[0][2])


def test_progress_bar_on_stderr(rb, capsys):
    sweep(rb, grid={"J[1]": np.linspace(11, 13, 4)}, outputs=["K.var"], chunk_size=2, progress=True, **_rb_kw())
    err = capsys.readouterr().err
    assert "sweep" in err and "4/4" in err  # tqdm's bar, or the plain lines without tqdm


# -- bad input ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, match",
    [
        ({"grid": {"K0": [1.0]}}, r"unknown swept name 'K0'; 'rigid-body' has declared parameters \['J', 'Q'\]"),
        ({"grid": {"J[1]": []}}, r"grid axis 'J\[1\]' is empty"),
        ({"grid": {"J[3]": [1.0]}}, r"J\[3\]: index 3 out of range for shape \(3,\)"),
        ({"grid": {"J[0,1]": [1.0]}}, r"has shape \(3,\), so it takes 1 index"),
        ({"grid": {"J": [1.0, 2.0]}}, r"each value must have shape \(3,\)"),
        ({"grid": {"J[1]": [1.0, np.nan]}}, r"NaN or inf"),
        (
            {"zip": {"J[1]": [1.0, 2.0], "Q[0]": [0.1]}},
            r"zipped lists must have the same length, got \{'J\[1\]': 2, 'Q\[0\]': 1\}",
        ),
        ({"grid": {"J[1]": [11.0]}, "zip": {"J[1]": [1.0]}}, r"appear in both grid= and zip="),
        ({"grid": {"J": [[10, 11, 12]], "J[1]": [11.0]}}, r"'J' and 'J\[1\]' set the same value"),
        ({}, r"nothing to sweep"),
        (
            {"grid": {"J[1]": [11.0]}, "outputs": ["K.variance"]},
            r"unknown output 'K.variance'; 'rigid-body' has \['mean', 'cov', 'K.mean'",
        ),
        ({"grid": {"J[1]": [11.0]}, "outputs": ["K.var@50"]}, r"time 50 is not on the time grid"),
        ({"grid": {"J[1]": [11.0]}, "outputs": ["K.var", "K.var@t"]}, r"are the same variable 'K_var'"),
        ({"grid": {"J[1]": [11.0]}, "chunk_size": 0}, r"chunk_size must be a positive int"),
        ({"grid": {"J[1]": [11.0]}, "backend": "cluster"}, r"backend must be 'local', 'dask'"),
        ({"grid": {"J[1]": [11.0]}, "backend": "dask"}, r"backend='dask' needs scheduler="),
        ({"grid": {"J[1]": [11.0]}, "store": "out.csv"}, r"must end in .nc or .npz"),
        ({"grid": {"J[1]": [11.0]}, "sensitivities": ["J"]}, r"name one scalar, e.g. J\[0\]"),
        (
            {"grid": {"J[1]": [11.0]}, "sensitivities": ["J[1]"], "sensitivity_mode": "backward"},
            r"sensitivity_mode must be one of",
        ),
    ],
)
def test_bad_input_is_explained_before_any_work(rb, kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        sweep(rb, **_rb_kw(), **kw)


def test_grid_too_large_for_memory_is_refused_before_work(rb):
    # 10^5 x 10^5 = 10^10 points: the estimate alone (tens of GiB for the results) exceeds any limit.
    big = np.linspace(10.0, 12.0, 100_000)
    with pytest.raises(ValueError, match=r"sweep of 10000000000 points needs about .* GiB .* fewer points"):
        sweep(rb, grid={"J[1]": big, "J[2]": big}, outputs=["K.var"], **_rb_kw())
    with pytest.raises(ValueError, match=r"but memory_limit is 0.0 MiB.*raise memory_limit="):
        sweep(rb, grid={"J[1]": [11.0, 12.0]}, outputs=["K.var"], memory_limit=1000, **_rb_kw())


# -- the command line -------------------------------------------------------------------------
def _cli(argv):
    from casmom.cli.sweep import add_sweep_parser

    parser = argparse.ArgumentParser(prog="casmom")
    add_sweep_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_sweep_writes_and_resumes(tmp_path, capsys, rb):
    out = tmp_path / "cli.npz"
    argv = [
        "sweep",
        "rigid-body",
        "--grid",
        "J[1]=11:13:3",
        "--zip",
        "Q[0]=0.004,0.006",
        "--outputs",
        "K.mean",
        "K.var",
        "--chunk-size",
        "2",
        "--quiet",
        "--out",
        str(out),
    ]
    assert _cli(argv) == 0
    first = capsys.readouterr().out
    assert "6 points" in first and "3 chunk(s) computed, 0 loaded" in first
    res = SweepResult.from_npz(out)
    # Provenance: the library call with the same grid (itself checked against propagate above).
    ref = sweep(
        rb, grid={"J[1]": np.linspace(11, 13, 3)}, zip={"Q[0]": [0.004, 0.006]}, outputs=["K.mean", "K.var"], **_rb_kw()
    )
    np.testing.assert_array_equal(res["K_var"], ref["K_var"])
    assert _cli(argv) == 0
    assert "0 chunk(s) computed, 3 loaded" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"--grid 'J\[1\]=11:13': a range is start:stop:num"):
        _cli(["sweep", "rigid-body", "--grid", "J[1]=11:13", "--out", str(out)])
    with pytest.raises(ValueError, match="differs in: grid"):
        _cli(
            [
                "sweep",
                "rigid-body",
                "--grid",
                "J[1]=11:13:4",
                "--zip",
                "Q[0]=0.004,0.006",
                "--outputs",
                "K.mean",
                "K.var",
                "--chunk-size",
                "2",
                "--quiet",
                "--out",
                str(out),
            ]
        )


def test_outside_file_paths_are_not_touched(tmp_path, rb):
    # The checkpoint lives next to the result file and nowhere else.
    out = tmp_path / "only.npz"
    sweep(rb, grid={"J[1]": [11.0]}, outputs=["K.var"], store=out, **_rb_kw())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["only.npz", "only.npz.parts"]
    assert sorted(p.name for p in Path(parts_directory(out)).iterdir()) == ["chunk_000000.npz", "manifest.json"]


# -- outputs at a few times of a long grid; the checks still cover every time ------------------
# a closure this test expects to be inadequate: its warning is expected
@pytest.mark.filterwarnings("ignore:the estimated error of the:casmom.ClosureErrorWarning")
def test_final_outputs_on_a_fine_grid_equal_propagate(rb):
    # Provenance: single casmom.propagate calls on the same 101-point grid (the sweep integrates
    # over the same grid, so the numbers are the same; only the outputs asked for are copied out).
    t = np.linspace(0.0, 100.0, 101)
    res = sweep(rb, grid={"J[1]": [11.0, 13.0]}, t=t, mean0=CASE.mean0, cov0=CASE.cov0,
                outputs=["K.mean", "K.var", "cov@50", "mean@t"])
    for i, j1 in enumerate([11.0, 13.0]):
        sol = propagate(rb, t, mean0=CASE.mean0, cov0=CASE.cov0, params={"J": [10.0, j1, 14.0]})
        np.testing.assert_allclose(res["K_mean"][i], sol.invariants["K"].mean[-1], rtol=1e-12)
        np.testing.assert_allclose(res["K_var"][i], sol.invariants["K"].var[-1], rtol=1e-12)
        np.testing.assert_allclose(res["cov"][i], sol.cov[50], rtol=1e-12, atol=1e-22)
        np.testing.assert_allclose(res["mean"][i], sol.mean, rtol=1e-12, atol=1e-15)


class _NegatedNoise(LinearizedClosure):
    """A deliberately wrong closure (the covariance rate negated): its covariance loses PSD
    between grid times that no requested output looks at."""

    def expectation(self, phi, sym, *, what):
        ce = super().expectation(phi, sym, what=what)
        if what == "d/dt cov":
            return type(ce)(-ce.value, ce.exactness, ce.degree, ce.rule)
        return ce


def test_covariance_losing_psd_between_requested_times_is_reported():
    # Negated rate with A = -I, B = Q = I: S11' = 2 S11 - 1, so S11(t) = 0.5 + (S0 - 0.5) e^{2t}
    # (closed form). It crosses 0 at t = ln(0.5 / (0.5 - S0)) / 2: 0.053 for S0 = 0.05 (first grid
    # time past it 0.1), 0.458 for S0 = 0.3 (then 0.5); S0 = 0.6 never does. Only t = 2 is asked for.
    system = make_system(ornstein_uhlenbeck(2), _NegatedNoise(name="negated"))
    s0 = [0.05, 0.3, 0.6]
    res = sweep(system, grid={"cov0[0,0]": s0}, t=np.linspace(0, 2, 21), mean0=[0.0, 0.0],
                cov0=np.diag([0.6, 0.6]), outputs=["cov"])
    assert res.status.tolist() == ["covariance_not_psd", "covariance_not_psd", "success"]
    assert "at t = 0.1 " in res.message[0] and "at t = 0.5 " in res.message[1]
    # values are kept, as propagate keeps them
    np.testing.assert_allclose(res["cov"][:, 0, 0], 0.5 + (np.array(s0) - 0.5) * np.exp(4.0), rtol=1e-7)


def test_chunk_psd_check_equals_first_not_psd_per_trajectory():
    # Second implementation: casmom.realizability.first_not_psd (the check propagate makes), called
    # on each trajectory alone. The chunk-wide check must flag exactly the same trajectories,
    # at the same first time, with the same eigenvalue; an all-PSD chunk passes in one test.
    from casmom.realizability import psd_failures as _psd_failures

    rng = np.random.default_rng(3)
    atol, rtol = 1e-8, 1e-6
    G, nt = 60, 7
    C = np.empty((G, nt, 3, 3))
    for g in range(G):
        for k in range(nt):
            V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            lam = rng.uniform(0.1, 2.0, 3)
            if rng.random() < 0.05:  # now and then an eigenvalue around the tolerance (~1e-3 here)
                lam[0] = rng.choice([1, -1]) * 10 ** rng.uniform(-6, -1)
            C[g, k] = V @ np.diag(lam) @ V.T
    expected = {g: first_not_psd(C[g], atol, rtol) for g in range(G)}
    expected = {g: v for g, v in expected.items() if v is not None}
    assert 3 <= len(expected) < G  # both kinds present
    assert _psd_failures(C, atol, rtol) == expected
    good = [g for g in range(G) if g not in expected]
    assert _psd_failures(C[good], atol, rtol) == {}


def test_in_call_psd_filter_agrees_with_the_fast_test_of_first_not_psd():
    # Second implementation: the fast test of casmom.realizability.first_not_psd (numpy's
    # all_positive_definite of S + tol/2 I) on each trajectory alone. The symbolic filter the
    # mapped sweep call evaluates must give the same verdict, and pass no trajectory that
    # first_not_psd rejects.
    import casadi as ca

    from casmom.realizability import all_positive_definite, psd_tolerance
    from casmom.sweep.kernel import _psd_pass

    rng = np.random.default_rng(5)
    atol, rtol = 1e-8, 1e-6
    G, nt = 80, 5
    m = ca.SX.sym("m", 9)
    outputs = ca.Function("outputs", [m], [ca.reshape(m, 3, 3), m[0]], ["m"], ["cov", "other"])
    check = _psd_pass(outputs, 9, nt, atol, rtol)
    agree = flagged = 0
    for _ in range(G):
        C = np.empty((nt, 3, 3))
        for k in range(nt):
            V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            lam = rng.uniform(0.1, 2.0, 3)
            if rng.random() < 0.1:  # an eigenvalue around the tolerance (~1e-3 here)
                lam[0] = rng.choice([1, -1]) * 10 ** rng.uniform(-6, -1)
            C[k] = V @ np.diag(lam) @ V.T
        tol = psd_tolerance(np.abs(np.einsum("tii->t", C)), atol, rtol)
        fast = all_positive_definite(C + (0.5 * tol)[:, None, None] * np.eye(3))
        got = float(check(C.transpose(1, 2, 0).reshape(9, nt, order="F")))
        assert got in (0.0, 1.0)
        agree += (got == 1.0) == fast
        flagged += got == 0.0
        if first_not_psd(C, atol, rtol) is not None:
            assert got == 0.0
    assert agree == G and 5 <= flagged < G  # both kinds present
    nan = np.full((9, nt), np.nan)
    assert float(check(nan)) == 0.0


def test_default_solver_compiles_the_rhs_and_equals_the_virtual_machine(rb, monkeypatch):
    # Second implementation: the same sweep with the right-hand side in CasADi's virtual
    # machine (solver=Cvodes()); the compiled C performs the same operations.
    from casmom.codegen.compiler import find_compiler

    try:
        find_compiler()
    except RuntimeError:
        pytest.skip("no C compiler on this machine")
    import importlib

    driver = importlib.import_module("casmom.sweep.driver")  # casmom.sweep is also the function's name
    monkeypatch.setattr(driver, "SWEEP_COMPILE_MIN_INSTRUCTIONS", 0)  # the rigid body's rhs is below it
    kw = _rb_kw(grid={"J[1]": [11.0, 13.0], "Q[0]": [0.004, 0.006]}, outputs=["K.mean", "K.var", "cov"])
    auto = sweep(rb, **kw)
    vm = sweep(rb, solver=Cvodes(), **kw)
    assert auto.meta["rhs_evaluation"]["compiled"] is True and auto.meta["solver"]["compiled"] is True
    assert "compiled C" in auto.meta["rhs_evaluation"]["reason"]
    assert vm.meta["rhs_evaluation"] == {"compiled": False, "chosen": "solver= as given"}
    for var in ("K_mean", "K_var", "cov"):
        np.testing.assert_allclose(auto[var], vm[var], rtol=1e-12, atol=1e-22)


def test_default_solver_falls_back_to_the_virtual_machine_without_a_compiler(rb, monkeypatch):
    # Provenance: single propagate calls (virtual machine) at the same points.
    import importlib

    from casmom.codegen.compiler import CompilerNotFoundError

    driver = importlib.import_module("casmom.sweep.driver")  # casmom.sweep is also the function's name

    def missing():
        raise CompilerNotFoundError("no C compiler found (test)")

    monkeypatch.setattr(driver, "find_compiler", missing)
    monkeypatch.setattr(driver, "SWEEP_COMPILE_MIN_INSTRUCTIONS", 0)  # the rigid body's rhs is below it
    res = sweep(rb, **_rb_kw(grid={"J[1]": [11.0, 13.0]}, outputs=["K.var"]))
    assert res.success.all()
    info = res.meta["rhs_evaluation"]
    assert info["compiled"] is False and res.meta["solver"]["compiled"] is False
    assert "virtual machine" in info["reason"] and "no C compiler found" in info["reason"]
    for i, j1 in enumerate([11.0, 13.0]):
        sol = propagate(rb, [0.0, 100.0], mean0=CASE.mean0, cov0=CASE.cov0, params={"J": [10.0, j1, 14.0]},
                        error_estimate=False)
        np.testing.assert_allclose(res["K_var"][i], sol.invariants["K"].var[-1], rtol=1e-12)


def test_a_worker_that_cannot_compile_the_default_rhs_uses_the_vm(rb, monkeypatch):
    # A Dask worker on a machine without a compiler: the driver chose the compiled default,
    # the worker cannot build it. Second implementation: the same sweep in the VM.
    import importlib

    from casmom.codegen.compiler import CompilerNotFoundError, find_compiler

    try:
        find_compiler()
    except RuntimeError:
        pytest.skip("no C compiler on this machine: the driver would not choose the compiled default")
    def no_compiler(*args, **kwargs):
        raise CompilerNotFoundError("no C compiler found (test: worker)")

    monkeypatch.setattr(importlib.import_module("casmom.solver"), "compiled_rhs", no_compiler)
    monkeypatch.setattr(importlib.import_module("casmom.sweep.driver"), "SWEEP_COMPILE_MIN_INSTRUCTIONS", 0)
    kw = _rb_kw(grid={"J[1]": [11.0, 13.0]}, outputs=["K.var", "cov"])
    with pytest.warns(RuntimeWarning, match="virtual machine here .*no C compiler found"):
        res = sweep(rb, **kw)
    vm = sweep(rb, solver=Cvodes(), **kw)
    assert res.success.all()
    np.testing.assert_allclose(res["K_var"], vm["K_var"], rtol=1e-12)
    with pytest.raises(CompilerNotFoundError):  # asked for explicitly: not silently replaced
        sweep(rb, solver=Cvodes(compiled=True), **kw)


def test_sensitivities_with_a_compiled_rhs_are_refused_and_the_default_uses_the_vm(rb):
    # Forward/adjoint sensitivities differentiate the right-hand side twice; the compiled
    # library only has first derivatives.
    kw = _rb_kw(grid={"J[1]": [11.0, 13.0]}, outputs=["K.var"], sensitivities=["J[1]"])
    with pytest.raises(ValueError, match=r"sensitivities= with Cvodes\(compiled=True\).*solver=Cvodes\(\)"):
        sweep(rb, solver=Cvodes(compiled=True), **kw)
    res = sweep(rb, **kw)
    assert res.meta["rhs_evaluation"]["compiled"] is False and "sensitivities" in res.meta["rhs_evaluation"]["reason"]


# -- checkpoints that cannot lie ---------------------------------------------------------------
def _store_kw(**over):
    kw = dict(grid={"J[1]": np.linspace(11, 13, 4), "Q[0]": [0.004, 0.006]}, outputs=["K.var", "mean"],
              chunk_size=2, **_rb_kw())
    kw.update(over)
    return kw


def test_corrupted_and_swapped_chunks_are_recomputed_with_a_warning(rb, tmp_path):
    # Provenance: the same sweep without a store.
    ref = sweep(rb, **_store_kw())
    out = tmp_path / "c.npz"
    sweep(rb, store=out, **_store_kw())
    parts = parts_directory(out)
    c = [parts / f"chunk_{i:06d}.npz" for i in range(4)]
    c[0].write_bytes(c[0].read_bytes()[: c[0].stat().st_size // 2])  # truncated
    c[1].write_bytes(b"")  # empty
    tmp = parts / "x"
    c[2].rename(tmp)  # chunks 2 and 3 swapped: each file now claims the other's points
    c[3].rename(c[2])
    tmp.rename(c[3])
    with pytest.warns(RuntimeWarning) as record:
        res = sweep(rb, store=out, **_store_kw())
    texts = [str(w.message) for w in record if "checkpoint chunk" in str(w.message)]
    assert len(texts) == 4
    for f in c:
        assert sum(str(f) in t for t in texts) == 1
    assert any("expected chunk 2 (points 4 to 6)" in t and "holds chunk 3" in t for t in texts)
    assert any("unreadable" in t for t in texts)
    assert res.meta["chunks_loaded"] == 0 and res.meta["chunks_computed"] == 4
    for var in ("K_var", "mean"):
        np.testing.assert_array_equal(res[var], ref[var])
    # a chunk whose status codes are out of range (a forged file, the record otherwise right)
    with np.load(c[1]) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["status"] = np.array([0, 9], np.int8)
    np.savez(c[1], **arrays)
    with pytest.warns(RuntimeWarning, match=r"chunk_000001.npz is not usable \(status codes \[0, 9\] out of range"):
        again = sweep(rb, store=out, **_store_kw())
    assert again.meta["chunks_loaded"] == 3 and again.meta["chunks_computed"] == 1
    np.testing.assert_array_equal(again["K_var"], ref["K_var"])
    assert (again.status == "success").all()


def test_leftover_chunks_of_another_sweep_are_not_loaded(rb, tmp_path):
    # The manifest is gone and the chunks on disk belong to a sweep over another grid (same
    # number of chunks and points): none of them may enter the new result.
    out = tmp_path / "l.npz"
    sweep(rb, store=out, **_store_kw())
    (parts_directory(out) / "manifest.json").unlink()
    other = _store_kw(grid={"J[1]": np.linspace(9, 10, 4), "Q[0]": [0.004, 0.006]})
    ref = sweep(rb, **other)  # provenance: the new sweep without a store
    with pytest.warns(RuntimeWarning, match="belongs to another sweep"):
        res = sweep(rb, store=out, **other)
    assert res.meta["chunks_loaded"] == 0
    np.testing.assert_array_equal(res["K_var"], ref["K_var"])


def test_store_in_use_by_another_sweep_stops_this_one(rb, tmp_path):
    from casmom.sweep.store import ChunkStore, StoreInUseError

    out = tmp_path / "u.npz"
    holder = ChunkStore(out, {"model": "x"}, nchunks=1, chunk_size=1)  # another sweep, still running
    try:
        with pytest.raises(StoreInUseError, match=r"store in use: another sweep is writing .*u.npz.parts"):
            sweep(rb, store=out, **_store_kw())
    finally:
        holder.close()
    # released: now the sweep runs (and names the stale manifest the holder left)
    with pytest.raises(ValueError, match="belongs to a different sweep"):
        sweep(rb, store=out, **_store_kw())


def test_temporaries_of_a_killed_writer_are_removed_not_loaded(rb, tmp_path):
    # A kill between the temporary file and its rename leaves a hidden temporary: never a
    # chunk (no final name), and removed by the next run, which holds the store's lock.
    out = tmp_path / "k.npz"
    sweep(rb, store=out, **_store_kw())
    parts = parts_directory(out)
    stale = [parts / ".chunk_000001.npz.abc123.tmp.npz", parts / ".manifest.json.xyz.tmp"]
    for f in stale:
        f.write_bytes(b"torn")
    res = sweep(rb, store=out, **_store_kw())
    assert res.meta["chunks_loaded"] == 4 and not any(f.exists() for f in stale)


def test_store_paths_checked_before_any_work(rb, tmp_path):
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(ValueError, match=r"d.npz' is a directory"):
        sweep(rb, store=tmp_path / "d.npz", **_store_kw())
    (tmp_path / "f.npz.parts").write_text("not a directory")
    with pytest.raises(ValueError, match=r"checkpoint directory .*f.npz.parts is not a writable directory"):
        sweep(rb, store=tmp_path / "f.npz", **_store_kw())
    assert not (tmp_path / "d.npz.parts").exists()


def test_a_small_rhs_runs_in_the_virtual_machine_by_default(rb):
    # The Gaussian rigid body's 230 instructions: below SWEEP_COMPILE_MIN_INSTRUCTIONS the
    # compiled call costs more than it saves (measured, see the constant), so the default is
    # the VM, said in the metadata; the numbers equal an explicit Cvodes() sweep exactly.
    import importlib

    driver = importlib.import_module("casmom.sweep.driver")
    assert rb.rhs.n_instructions() < driver.SWEEP_COMPILE_MIN_INSTRUCTIONS
    kw = _rb_kw(grid={"J[1]": [11.0, 13.0]}, outputs=["K.var"])
    res = sweep(rb, **kw)
    info = res.meta["rhs_evaluation"]
    assert info["compiled"] is False and info["chosen"] == "default"
    assert f"{rb.rhs.n_instructions()} instructions" in info["reason"]
    np.testing.assert_array_equal(res["K_var"], sweep(rb, solver=Cvodes(), **kw)["K_var"])


def test_sweep_error_estimate_is_the_refinement_against_single_solves(rb):
    """sweep(error_estimate=True): per point |refined - closure| of every output. Second
    implementation: propagate each point with the closure and with its refinement (cumulant:4)
    and take the difference; 'sampled' is refused before any work, and the default is off."""
    kw = _rb_kw(grid={"J[1]": [11.0, 13.0]}, outputs=["K.var", "cov"], solver=Cvodes())
    res = sweep(rb, error_estimate=True, **kw)
    assert res.meta["error_estimate"]["refinement"] == "cumulant:4" and set(res.error) == set(res.values)
    ref = make_system(rb.sde, "cumulant:4")
    for i, j1 in enumerate([11.0, 13.0]):
        p = {"J": [10.0, j1, 14.0]}
        a = propagate(rb, [0.0, 100.0], mean0=kw["mean0"], cov0=kw["cov0"], params=p, error_estimate=False)
        b = propagate(ref, [0.0, 100.0], mean0=kw["mean0"], cov0=kw["cov0"], params=p, error_estimate=False)
        np.testing.assert_allclose(res.error["K_var"][i], abs(b.invariants["K"].var[-1] - a.invariants["K"].var[-1]),
                                   rtol=1e-6, atol=1e-14)
    assert sweep(rb, **kw).error == {}
    with pytest.raises(ValueError, match="Monte Carlo per point"):
        sweep(rb, error_estimate="sampled", **kw)
