"""casmom.progress: a bar on a terminal, nothing elsewhere or when asked for quiet; the
``progress=`` of the Monte Carlo, the sweep and the studies, and the command line's
``--progress`` / ``--quiet``.

A terminal is a text stream whose ``isatty()`` is True (what tqdm and casmom ask); the
``'auto'`` bar's half-second delay is set to zero where a test needs the bar at once.
"""

from __future__ import annotations

import argparse
import io
import threading

import numpy as np
import pytest

from casmom import progress as progress_module
from casmom.cli import common as cli_common
from casmom.cli import main
from casmom.progress import Progress, progress_mode


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def no_delay(monkeypatch):
    monkeypatch.setattr(progress_module, "AUTO_DELAY", 0.0)


def test_auto_draws_on_a_terminal_only(no_delay):
    tty, pipe = Terminal(), io.StringIO()
    for stream in (tty, pipe):
        with Progress(4, desc="work", unit="pt", file=stream) as bar:
            bar.update(3)
            bar.update()
    assert "work" in tty.getvalue() and "4/4" in tty.getvalue()
    assert pipe.getvalue() == ""


def test_true_draws_anywhere_false_nowhere():
    pipe = io.StringIO()
    with Progress(2, mode=True, desc="work", file=pipe) as bar:
        bar.update(2)
    assert "2/2" in pipe.getvalue()
    quiet = Terminal()
    with Progress(2, mode=False, file=quiet) as bar:
        bar.update(2)
        assert not bar.shown
    assert quiet.getvalue() == ""


def test_auto_waits_before_drawing(monkeypatch):
    # short work prints nothing even on a terminal (tqdm's delay: the bar appears only after it)
    monkeypatch.setattr(progress_module, "AUTO_DELAY", 60.0)
    tty = Terminal()
    with Progress(3, file=tty) as bar:
        bar.update(3)
        assert bar.shown
    assert tty.getvalue() == ""


def test_callback_set_describe_and_eta():
    calls = []
    with Progress(10.0, mode=lambda *a: calls.append(a), initial=2.0) as bar:
        bar.set(6.0)  # absolute: 4 more units
        bar.describe("ignored without a bar")
        bar.update(4.0)
    assert [c[0] for c in calls] == [6.0, 10.0] and all(c[1] == 10.0 for c in calls)
    assert calls[-1][3] == 0.0 and np.isfinite(calls[0][3])  # time left: none at the end
    assert Progress(5, mode=False).eta() == float("inf")  # no progress yet: no estimate


def test_updates_from_many_threads_all_count():
    bar = Progress(8 * 1000, mode=lambda *a: None)

    def work():
        for _ in range(1000):
            bar.update()

    threads = [threading.Thread(target=work) for _ in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert bar.done == 8000


def test_bad_modes_are_named():
    with pytest.raises(ValueError, match=r"progress must be 'auto', True, False or a callable .*got 'on'"):
        progress_mode("on")
    with pytest.raises(TypeError, match=r"progress must be .* got 1 \(int\)"):
        progress_mode(1)


def test_cli_flags_map_to_progress_modes():
    ns = argparse.Namespace
    assert cli_common.progress_wanted(ns(progress=True, quiet=False)) is True
    assert cli_common.progress_wanted(ns(progress=False, quiet=True)) is False
    assert cli_common.progress_wanted(ns(progress=False, quiet=False)) == "auto"


def test_cli_mc_bar_on_a_terminal_and_quiet(monkeypatch, no_delay, capsys):
    argv = ["mc", "ornstein-uhlenbeck", "--samples", "3000", "--t-final", "0.5"]
    tty = Terminal()
    monkeypatch.setattr("sys.stderr", tty)
    assert main(argv) == 0
    assert "monte_carlo" in tty.getvalue() and "3000/3000" in tty.getvalue()
    quiet = Terminal()
    monkeypatch.setattr("sys.stderr", quiet)
    assert main(argv + ["--quiet"]) == 0
    assert quiet.getvalue() == ""
    # and the printed numbers do not depend on it
    out = capsys.readouterr().out.split("model ")
    assert len(out) == 3 and out[1] == out[2]


def test_cli_sweep_is_quiet_off_a_terminal(tmp_path, capsys):
    argv = ["sweep", "rigid-body", "--grid", "J[1]=11:13:3", "--outputs", "K.var", "--out", str(tmp_path / "s.npz")]
    assert main(argv) == 0
    assert "sweep" not in capsys.readouterr().err  # pytest's stderr is not a terminal


@pytest.mark.slow
def test_study_shows_its_stages_on_a_terminal(monkeypatch, no_delay, tmp_path):
    from casmom.studies import rigid_body_study

    tty = Terminal()
    monkeypatch.setattr("sys.stderr", tty)
    rigid_body_study(samples=200, seed=0, t_final=5.0, out=tmp_path / "a")
    shown = tty.getvalue()
    for stage in ("moment ODE, gaussian", "Monte Carlo, 200 paths", "validation", "cumulant:6 (recommended)",
                  "figures and report", "5/5"):
        assert stage in shown, stage
    quiet = Terminal()
    monkeypatch.setattr("sys.stderr", quiet)
    rigid_body_study(samples=200, seed=0, t_final=5.0, out=tmp_path / "b", progress=False)
    assert quiet.getvalue() == ""
