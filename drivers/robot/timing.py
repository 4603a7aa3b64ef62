"""A cycle timer that sleeps until shortly before each deadline and then spins, plus jitter
statistics. Deadlines are fixed multiples of the period from the start, so errors do not
accumulate; a tick that is more than one period late skips the missed deadlines."""

from __future__ import annotations

import select
import time
from collections import deque
from dataclasses import dataclass

import numpy as np


class Ticker:
    """Fixed-rate deadlines ``t0 + k * period`` on ``time.perf_counter``.

    Parameters
    ----------
    period : float
        [s].
    spin_s : float
        The last ``spin_s`` [s] before a deadline are busy-waited (OS sleeps overshoot by
        ~50-100 µs; spinning the whole cycle would starve other threads).
    """

    def __init__(self, period: float, spin_s: float = 0.0005, keep: int = 200_000):
        self.period = period
        self.spin_s = spin_s
        self._t0 = time.perf_counter()
        self._k = 0
        self.tick_times: deque[float] = deque(maxlen=keep)
        self.skipped = 0

    @property
    def next_deadline(self) -> float:
        return self._t0 + (self._k + 1) * self.period

    def wait(self, sock=None, on_readable=None) -> float:
        """Wait for the next deadline; while sleeping, call ``on_readable()`` whenever
        ``sock`` has data. Returns the actual tick time [s]."""
        deadline = self.next_deadline
        while True:
            remaining = deadline - self.spin_s - time.perf_counter()
            if remaining <= 0:
                break
            if sock is not None:
                r, _, _ = select.select([sock], [], [], remaining)
                if r and on_readable is not None:
                    on_readable()
            else:
                time.sleep(remaining)
        while time.perf_counter() < deadline:
            pass
        now = time.perf_counter()
        self._k += 1
        late = int((now - self.next_deadline) // self.period) + 1
        if late > 0:  # more than one period behind: do not burst to catch up
            self._k += late
            self.skipped += late
        self.tick_times.append(now)
        return now


@dataclass(frozen=True)
class JitterStats:
    """Interval statistics [s] of a series of event times."""

    n: int
    mean: float
    p50: float
    p99: float
    max: float
    p99_abs_dev: float  # p99 of |interval - nominal|

    def to_ms(self) -> dict:
        return {"n": self.n, "mean_ms": self.mean * 1e3, "p50_ms": self.p50 * 1e3,
                "p99_ms": self.p99 * 1e3, "max_ms": self.max * 1e3,
                "p99_abs_jitter_ms": self.p99_abs_dev * 1e3}


def interval_stats(times, nominal: float) -> JitterStats:
    """Statistics of the intervals between consecutive ``times`` [s] around ``nominal`` [s]."""
    t = np.asarray(list(times), dtype=float)
    if len(t) < 2:
        return JitterStats(0, float("nan"), float("nan"), float("nan"), float("nan"),
                           float("nan"))
    d = np.diff(t)
    dev = np.abs(d - nominal)
    return JitterStats(len(d), float(d.mean()), float(np.percentile(d, 50)),
                       float(np.percentile(d, 99)), float(d.max()),
                       float(np.percentile(dev, 99)))


def set_realtime_priority(priority: int) -> bool:
    """Put the calling process under SCHED_FIFO at ``priority`` (1-99) if the OS allows it.

    A cycle loop that shares its cores with other work misses deadlines by whole scheduler
    slices (several ms); real-time scheduling is how controller-side loops avoid that.
    Returns False (and changes nothing) without the privilege or with ``priority <= 0``.
    """
    import os

    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True
