"""Progress of long work (a Monte Carlo, a study, a sweep, a mixture propagation), on stderr.

One helper, one vocabulary for the ``progress=`` argument of every long-running function:

- ``"auto"`` (the default of the library and the command line): a tqdm bar when stderr is a
  terminal, nothing otherwise (a pipe, a log file, pytest's capture, a notebook's stream);
  the bar appears only once the work has taken `AUTO_DELAY` seconds, so short work
  stays silent;
- ``True``: a bar on stderr, terminal or not, from the start;
- ``False``: nothing (the command line's ``--quiet``);
- a callable ``f(done, total, elapsed_s, eta_s)``: called after every update, for a caller
  that shows progress its own way (a GUI, a log line).

Work is counted in any unit the caller chooses (paths, points, stages, model time):
``total`` and the updates may be floats. ``initial`` units done before (a resumed sweep) do
not count towards the rate, so the time left is estimated from this run's work only::

    with Progress(t[-1] - t[0], mode=progress, desc="mixture", unit="s") as bar:
        for ...:
            bar.set(t_reached - t[0])        # or bar.update(dt)
            bar.describe(f"{ncomp} components")
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

from tqdm import tqdm

__all__ = ["Progress", "progress_mode", "AUTO_DELAY"]

#: Seconds of work after which an ``"auto"`` bar appears (work shorter than this prints nothing).
AUTO_DELAY = 0.5

_MODES = "'auto', True, False or a callable f(done, total, elapsed_s, eta_s)"


def progress_mode(mode) -> bool | str | Callable:
    """``mode`` checked: ``'auto'``, ``True``, ``False`` or a callable; anything else is a
    ``ValueError``/``TypeError`` naming the valid ones."""
    if isinstance(mode, bool) or callable(mode):
        return mode
    if isinstance(mode, str):
        if mode == "auto":
            return mode
        raise ValueError(f"progress must be {_MODES}, got {mode!r}")
    raise TypeError(f"progress must be {_MODES}, got {mode!r} ({type(mode).__name__})")


class Progress:
    """Progress over ``total`` units with an estimate of the time left.

    Parameters
    ----------
    total : int or float
        Units of work in all (paths, points, stages, model time).
    mode : ``'auto'``, bool or callable
        See the module docstring: ``'auto'`` shows a bar only when ``file`` is a terminal.
    desc : str
        The bar's label (``'monte_carlo'``, ``'sweep'``, ...).
    unit : str
        The unit's name on the bar.
    initial : int or float
        Units done before this run (a resumed run); not counted in the rate.
    file : text stream, optional
        Where the bar goes; default ``sys.stderr`` (read when the bar is made, so that a
        redirected stderr is honoured).

    Notes
    -----
    Use it as a context manager (the bar is closed on exit, also on an exception), or call
    `close`.
    """

    def __init__(self, total, *, mode="auto", desc: str = "", unit: str = "it", initial=0, file=None):
        mode = progress_mode(mode)
        self.total, self.done, self._start_done = total, initial, initial
        self.desc = desc
        self._t0 = time.perf_counter()
        self._lock = threading.Lock()  # chunks running in threads report their own progress
        self._callback = mode if callable(mode) else None
        file = sys.stderr if file is None else file
        show = mode is True or (mode == "auto" and _is_terminal(file))
        self._bar = None
        if show:
            # leave=None: a bar shown beneath another (a study's Monte Carlo) goes when done
            self._bar = tqdm(total=total, initial=initial, unit=unit, desc=desc, file=file, dynamic_ncols=True,
                             delay=AUTO_DELAY if mode == "auto" else 0.0, leave=None)

    @property
    def shown(self) -> bool:
        """Whether a bar is drawn (or will be, after the ``'auto'`` delay)."""
        return self._bar is not None

    def eta(self) -> float:
        """Seconds left at the rate observed in this run (``inf`` before any progress)."""
        elapsed = time.perf_counter() - self._t0
        now = self.done - self._start_done
        if now <= 0:
            return float("inf")
        return elapsed / now * (self.total - self.done)

    def update(self, n=1) -> None:
        """``n`` more units done (safe to call from several threads; a callback is called in
        the thread that reports)."""
        with self._lock:
            self.done += n
            if self._bar is not None:
                self._bar.update(n)
            if self._callback is not None:
                self._callback(self.done, self.total, time.perf_counter() - self._t0, self.eta())

    def set(self, done) -> None:
        """``done`` units done in all (for work measured by where it has reached, e.g. model time)."""
        self.update(done - self.done)

    def describe(self, text: str) -> None:
        """Show what is being done now beside the bar (a stage of a study, a component count)."""
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _is_terminal(file) -> bool:
    try:
        return bool(file.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
