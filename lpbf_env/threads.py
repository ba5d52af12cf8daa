"""How many Numba threads the plant uses: from a measurement of the cores other processes keep busy.

The plant's threaded kernels split each step into one equal range of particles per
thread and wait for the slowest (a fork-join barrier every few hundred microseconds).
When another process keeps one of two cores busy, the thread that shares that core
runs in the scheduler's time slices (milliseconds), and every barrier waits for it:
measured on the 2-core machine, a dx = 7 um thermal layer ran 7x slower on two threads
than on one, and a small flow step 25x (``docs/benchmarks.md``, ``scripts/bench/bench_threads.py``).
One thread per *free* core avoids that, at no cost to the results: every kernel gives
the same result bit for bit whatever the thread count (tested).

:class:`ThreadPolicy` measures, from ``/proc/stat`` and the process's own CPU time, how
many cores the rest of the machine used since its last measurement, and sets Numba's
thread count to the cores left free (at least one, at most the cores this process may
run on and Numba's pool). The plant asks it before each layer and each scan segment, so
a job that starts or stops beside a print is followed within a segment (tens of
milliseconds). It starts on one thread until its first measurement (50 ms). Where
``/proc/stat`` is missing (not Linux) it uses the one-minute load average less its own
threads instead, once a second.

``threads`` (the env's and the plant's argument):

* ``"auto"`` (the default): the measured policy above; in a worker process (a
  sub-environment of Gymnasium's ``AsyncVectorEnv``, a sweep worker, any process
  started by :mod:`multiprocessing`, or one whose initialiser called
  :func:`set_process_cap`) it is one thread, so that N workers on N cores never
  oversubscribe them;
* an integer n >= 1: exactly n threads (capped by Numba's pool,
  ``NUMBA_NUM_THREADS``).
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time

import numba

BUSY_MARGIN = 0.3
"""Cores (fraction) other processes may use before the policy gives up one of its
threads: with ``others`` cores busy elsewhere it keeps ``cores - ceil(others - 0.3)``.
A core busy less than 30 % of the time costs a barrier about one extra time slice in
three; the measurement's own resolution is one clock tick (10 ms) per interval."""

MIN_INTERVAL = 0.05
"""Shortest interval (s) between two measurements; a decision asked for sooner keeps
the previous one (the kernel's CPU counters advance in ticks of 10 ms)."""

_PROC_STAT = "/proc/stat"
_process_cap: int | None = None


def set_process_cap(n: int | None) -> None:
    """Cap every ``"auto"`` policy of this process at ``n`` threads (None: no cap). Pool
    initialisers call it (:func:`agents.sweep.one_numba_thread`), so that a worker keeps
    one thread whatever started it (a Ray worker is not a :mod:`multiprocessing` child)."""
    global _process_cap
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"the process cap must be a positive integer or None, got {n!r}")
    _process_cap = n


def _machine_busy() -> tuple[float, float] | None:
    """(busy, total) CPU seconds of the whole machine since boot, summed over its
    cores, from the first line of /proc/stat; None where it cannot be read."""
    try:
        with open(_PROC_STAT, encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 5:
        return None
    ticks = [int(v) for v in fields[1:9]]
    ticks += [0] * (8 - len(ticks))
    # user nice system idle iowait irq softirq steal: idle and iowait are free time,
    # steal (another virtual machine on the same host) is as busy as any process
    idle = ticks[3] + ticks[4]
    total = sum(ticks)
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    return (total - idle) / hz, total / hz


def _own_cpu() -> float:
    """CPU seconds this process used (user + system, all threads)."""
    t = os.times()
    return t.user + t.system


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def in_worker_process() -> bool:
    """True in a process started by :mod:`multiprocessing` (vector-env and sweep workers)."""
    return multiprocessing.parent_process() is not None


class ThreadPolicy:
    """Chooses Numba's thread count for the plant's kernels; see the module docstring.

    :param threads: ``"auto"`` or a positive integer.
    """

    def __init__(self, threads: int | str = "auto"):
        if isinstance(threads, bool) or not (
                threads == "auto" or (isinstance(threads, int) and threads >= 1)):
            raise ValueError(f"threads must be 'auto' or a positive integer, got {threads!r}")
        self.threads = threads
        self.pool = int(numba.config.NUMBA_NUM_THREADS)
        self.cores = min(usable_cores(), self.pool, _process_cap or self.pool)
        # "auto" starts on one thread until its first measurement (MIN_INTERVAL later): a
        # guess of every core would stall each barrier for that long on a busy machine
        self.current = min(threads, self.pool) if isinstance(threads, int) else 1
        self.others = 0.0  # cores other processes used over the last interval
        self.decisions = 0
        self._load_t = -math.inf  # when the load-average fallback last read
        self._sample = self._measure() if self._measured else None

    @property
    def _measured(self) -> bool:
        # a fixed count, a worker process or a single core leave nothing to decide
        return self.threads == "auto" and not in_worker_process() and self.cores > 1

    @staticmethod
    def _measure() -> tuple[float, float, float, float] | None:
        m = _machine_busy()
        if m is None:
            return None
        return (time.perf_counter(), m[0], m[1], _own_cpu())

    def decide(self) -> int:
        """Measure (if due) and return the thread count to use now."""
        if not self._measured:
            return self.current
        if self._sample is None:
            return self._from_load_average()
        if time.perf_counter() - self._sample[0] < MIN_INTERVAL:
            return self.current  # cheap enough to ask before every kernel call
        now = self._measure()
        if now is None:
            return self.current
        t0, busy0, total0, own0 = self._sample
        if now[2] <= total0:
            return self.current
        # per-core elapsed time of the interval, from the machine's own clock ticks
        span = (now[2] - total0) / max(1, os.cpu_count() or 1)
        busy = now[1] - busy0
        own = now[3] - own0
        self.others = max(0.0, (busy - own) / span) if span > 0 else 0.0
        self._sample = now
        self.current = self._keep()
        self.decisions += 1
        return self.current

    def _from_load_average(self) -> int:
        # without /proc/stat: the one-minute load average less this process's threads (a
        # slower, coarser measure of the same thing)
        now = time.perf_counter()
        if now - self._load_t < 1.0:
            return self.current
        self._load_t = now
        try:
            load = os.getloadavg()[0]
        except (AttributeError, OSError):
            return self.current
        self.others = max(0.0, load - self.current)
        self.current = self._keep()
        self.decisions += 1
        return self.current

    def _keep(self) -> int:
        keep = self.cores - max(0, math.ceil(self.others - BUSY_MARGIN))
        return max(1, min(self.cores, keep))

    def apply(self) -> int:
        """:meth:`decide`, and set Numba's thread count of the calling thread to it."""
        n = self.decide()
        if numba.get_num_threads() != n:
            numba.set_num_threads(n)
        return n

    def describe(self) -> dict:
        """The policy's setting and its last measurement (for ``info`` and benchmarks)."""
        return {"threads": self.threads, "current": self.current, "cores": self.cores,
                "pool": self.pool, "others_busy_cores": round(self.others, 3)}


__all__ = ["ThreadPolicy", "BUSY_MARGIN", "set_process_cap", "usable_cores", "in_worker_process"]
