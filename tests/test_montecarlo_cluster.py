"""``monte_carlo(..., client=...)`` and ``casmom mc --scheduler``: chunks as Dask tasks.

Provenance of every expected number: the local run of the same call (same seed, same
backend), compared bitwise -- the per-block random streams and the block-ordered merge make
the cluster's numbers those of the local run, whatever worker computes which chunk or how
often (casmom/montecarlo/cluster.py).

Clusters are ``LocalCluster``s; the worker-killing test uses worker processes (a real kill,
SIGKILL), the others in-process workers over TCP (nothing spawned), as in
tests/test_sweep.py.
"""

from __future__ import annotations

import json
import os
import pickle
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from casmom.checks import MemoryBudgetError
from casmom.cli import main
from casmom.models import get_case
from casmom.montecarlo import cluster, monte_carlo
from casmom.montecarlo.ckernel import compiler
from casmom.montecarlo.engines import make_engine
from casmom.montecarlo.lower import lower

distributed = pytest.importorskip("distributed")

ROOT = Path(__file__).resolve().parents[1]
CASE = get_case("rigid-body")
BACKENDS = ["numpy", pytest.param("c", marks=pytest.mark.skipif(compiler() is None, reason="no C compiler"))]


def _same(a, b) -> None:
    """Every statistic of two Monte Carlo results, bitwise."""
    for x, y in ((a.mean, b.mean), (a.cov, b.cov), (a.mean_se, b.mean_se), (a.cov_se, b.cov_se), (a.count, b.count)):
        np.testing.assert_array_equal(x, y)
    assert a.invariants.keys() == b.invariants.keys()
    for u in a.invariants:
        for field in ("mean", "var", "mean_se", "var_se", "third", "fourth"):
            np.testing.assert_array_equal(getattr(a.invariants[u], field), getattr(b.invariants[u], field))


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=":0") as lc:
        with distributed.Client(lc, timeout=30) as c:
            yield c


@pytest.mark.parametrize("backend", BACKENDS)
def test_cluster_run_equals_local_run_bitwise(client, backend):
    sde = CASE.factory()
    t = np.linspace(0.0, 20.0, 41)
    # 7 chunks of 1024 paths (the last one short) against a window of 4 in flight: chunks finish
    # out of order and wait for their turn to be merged
    kw = dict(mean0=CASE.mean0, cov0=CASE.cov0, samples=6500, seed=11, backend=backend, chunk_size=1024, dt=0.05)
    local = monte_carlo(sde, t, **kw)
    remote = monte_carlo(sde, t, client=client, **kw)
    _same(local, remote)
    assert remote.meta["backend"] == local.meta["backend"] == backend
    assert remote.meta["chunk_size"] == 1024 and remote.samples == 6500
    # the chunking never changes the numbers, on the cluster either
    _same(local, monte_carlo(sde, t, client=client, **{**kw, "chunk_size": 3000}))


def test_two_runs_at_once_on_one_cluster(client):
    sde = CASE.factory()
    t = np.linspace(0.0, 10.0, 11)
    out = {}

    def run(seed):
        out[seed] = monte_carlo(sde, t, mean0=CASE.mean0, cov0=CASE.cov0, samples=4000, seed=seed, chunk_size=1024,
                                client=client)

    threads = [threading.Thread(target=run, args=(s,)) for s in (1, 2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    assert sorted(out) == [1, 2]
    for seed in (1, 2):
        _same(out[seed], monte_carlo(sde, t, mean0=CASE.mean0, cov0=CASE.cov0, samples=4000, seed=seed))
    assert not np.array_equal(out[1].mean, out[2].mean)  # two different runs, not one twice


def test_progress_counts_paths_on_the_cluster(client):
    calls = []
    monte_carlo(CASE.factory(), [0.0, 1.0], mean0=CASE.mean0, cov0=CASE.cov0, samples=3000, seed=0,
                chunk_size=1024, client=client, progress=lambda done, total, *_: calls.append((done, total)))
    # provenance: 3 chunks of 1024, 1024 and 952 paths, in the order they finish
    assert sorted(d for d, _ in calls) == [d for d, _ in calls] and calls[-1] == (3000, 3000) and len(calls) == 3


def test_memory_per_worker_is_checked_before_any_work():
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp",
                                  host="127.0.0.1", dashboard_address=":0", memory_limit="20MB") as lc:
        with distributed.Client(lc, timeout=30) as c:
            with pytest.raises(MemoryBudgetError, match=r"a chunk of 65536 paths needs .* MiB, and worker tcp://"
                                                        r".* runs 2 at once .* memory limit of 19.1 MiB; pass a "
                                                        r"smaller chunk_size \(e\.g\. chunk_size=16384\)"):
                monte_carlo(CASE.factory(), np.linspace(0, 1, 11), mean0=CASE.mean0, cov0=CASE.cov0,
                            samples=100_000, seed=0, chunk_size=65536, client=c)
            assert not c.who_has()  # nothing was scattered or submitted


def test_client_options_that_do_not_fit_are_refused(client):
    kw = dict(mean0=CASE.mean0, cov0=CASE.cov0, samples=100, seed=0)
    sde, t = CASE.factory(), [0.0, 1.0]
    with pytest.raises(ValueError, match=r"workers=2 sets local threads; with client= .* leave workers=1"):
        monte_carlo(sde, t, workers=2, client=client, **kw)
    with pytest.raises(ValueError, match=r"keep_paths=True gathers every path on this machine"):
        monte_carlo(sde, t, keep_paths=True, client=client, **kw)
    with pytest.raises(TypeError, match=r"client must be a distributed.Client or a scheduler address .* got int"):
        monte_carlo(sde, t, client=8786, **kw)


def _free_port() -> int:
    with socket.socket() as sock:  # a loopback port that was free a moment ago: nothing listens there
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_unreachable_scheduler_is_explained(monkeypatch, capsys):
    monkeypatch.setattr(cluster, "SCHEDULER_TIMEOUT", 1.0)
    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(ValueError, match=rf"could not reach the Dask scheduler at '{address}' within 1 s.*check the "
                                         r"address \(e\.g\. tcp://HOST:8786\)"):
        monte_carlo(CASE.factory(), [0.0, 1.0], mean0=CASE.mean0, cov0=CASE.cov0, samples=100, seed=0,
                    client=address)
    assert main(["mc", "rigid-body", "--samples", "100", "--t-final", "1", "--scheduler", address]) == 2
    err = capsys.readouterr().err
    assert f"casmom mc: error: could not reach the Dask scheduler at '{address}'" in err
    # a malformed address is named at once, before any connection attempt
    for bad, why in (("nonsense", "missing port number"), ("tcp://host:port", "invalid literal")):
        with pytest.raises(ValueError, match=rf"'{bad}' is not a Dask scheduler address \({why}.*tcp://HOST:8786"):
            monte_carlo(CASE.factory(), [0.0, 1.0], mean0=CASE.mean0, cov0=CASE.cov0, samples=100, seed=0,
                        client=bad)


def test_cli_mc_on_a_scheduler_prints_and_writes_the_local_numbers(client, tmp_path, capsys):
    args = ["mc", "rigid-body", "--samples", "3000", "--t-final", "5", "--seed", "4", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "local.json")]) == 0
    local_out = capsys.readouterr().out
    address = client.scheduler.address
    # in another process, as a user would run it (two synchronous clients in one process share
    # the in-process cluster's event loop: a test artefact tests/test_sweep.py avoids the same way)
    proc = subprocess.run([sys.executable, "-m", "casmom", *args, "--scheduler", address,
                           "--out", str(tmp_path / "remote.json")], capture_output=True, text=True, timeout=240,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.replace("remote.json", "local.json") == local_out
    a, b = (json.loads((tmp_path / f"{w}.json").read_text()) for w in ("local", "remote"))
    for key in ("mean", "cov", "mean_se", "cov_se"):
        assert a[key] == b[key], key


@pytest.mark.parametrize("backend", BACKENDS)
def test_engines_travel_by_pickle_and_give_the_same_numbers(backend):
    # A worker receives the engine pickled: a compiled kernel as its C source, lowered numpy
    # code as its text. Provenance: the engine it was pickled from, on the same chunk.
    from casmom.montecarlo.sampler import _NOISE_BUFFER  # the sampler's buffer size, one source

    sde = CASE.factory()
    engine = make_engine(sde, "heun", sde.resolve_params(), backend, _NOISE_BUFFER)
    again = pickle.loads(pickle.dumps(engine))
    assert type(again) is type(engine) and again.name == backend
    X = np.random.default_rng(0).standard_normal((3, 64))
    xi = np.random.default_rng(1).standard_normal((engine.draws, 64))
    if backend == "c":
        np.testing.assert_array_equal(engine.kernel.step_eval(X, xi, 0.0, 0.1), again.kernel.step_eval(X, xi, 0.0, 0.1))
    else:
        outs = [np.empty((3, 64)) for _ in range(2)]
        engine.step(outs[0], (0.0,), (0.1,), X, xi)
        again.step(outs[1], (0.0,), (0.1,), X, xi)
        np.testing.assert_array_equal(*outs)


def test_lowered_functions_with_special_functions_and_constants_pickle():
    import casadi as ca

    x = ca.SX.sym("x")
    fn = lower("f", [x], [ca.erf(x), ca.erfinv(x / 2), x + ca.inf])
    assert "_erf(" in fn.source and "_erfinv(" in fn.source and " = c" in fn.source  # what must travel
    again = pickle.loads(pickle.dumps(fn))
    v = np.array([[0.3, -0.7, 1.1]])
    a, b = [np.empty((1, 3)) for _ in range(3)], [np.empty((1, 3)) for _ in range(3)]
    fn(*a, v)
    again(*b, v)
    for p, q in zip(a, b, strict=True):
        np.testing.assert_array_equal(p, q)
    assert np.isinf(b[2]).all()  # the non-finite constant survived the trip


_KILL_SCRIPT = """
import os, signal, numpy as np, distributed
from casmom.models import get_case
from casmom.montecarlo import monte_carlo
case = get_case("rigid-body")
sde = case.factory()
t = np.linspace(0.0, 100.0, 11)
kw = dict(mean0=case.mean0, cov0=case.cov0, samples=12 * 4096, seed=5, chunk_size=4096, dt=0.01)
if __name__ == "__main__":
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                  host="127.0.0.1") as lc, distributed.Client(lc, timeout=60) as client:
        client.wait_for_workers(2, timeout=120)
        pids = client.run(os.getpid)
        killed = []

        def kill_one(done, total, *_):
            # after the first chunk: SIGKILL a worker process that is computing one (no clean-up)
            if killed:
                return
            for address, keys in client.processing().items():
                if keys:
                    killed.append((address, len(keys)))
                    os.kill(pids[address], signal.SIGKILL)
                    return

        remote = monte_carlo(sde, t, client=client, progress=kill_one, **kw)
        after = sorted(client.scheduler_info()["workers"])
    local = monte_carlo(sde, t, workers=2, progress=False, **kw)
    same = all(np.array_equal(getattr(local, f), getattr(remote, f)) for f in ("mean", "cov", "mean_se", "cov_se"))
    same = same and np.array_equal(local.invariants["K"].var, remote.invariants["K"].var)
    print(killed[0][0], killed[0][1], killed[0][0] in after, same)
"""


@pytest.mark.slow
def test_a_worker_killed_mid_run_loses_nothing(tmp_path):
    script = tmp_path / "kill.py"
    script.write_text(_KILL_SCRIPT)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-4000:]
    victim, running, still_there, same = proc.stdout.split()[-4:]
    assert int(running) >= 1  # the worker died with a chunk in hand
    assert still_there == "False"  # it really died (its nanny starts a new worker at another address)
    assert same == "True"  # and every number is the local run's, bitwise
