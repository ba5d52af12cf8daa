"""The thread policy (lpbf_env.threads): measured free cores, fixed counts, worker processes,
and results that do not depend on the thread count."""

from __future__ import annotations

import multiprocessing as mp

import numba
import numpy as np
import pytest

from lpbf_env import threads as th
from lpbf_env.config import make_config
from lpbf_env.sph.fidelity import make_plant


@pytest.mark.parametrize("bad", [0, -1, 1.5, "two", True, None])
def test_threads_argument_is_checked(bad):
    with pytest.raises(ValueError, match="threads"):
        th.ThreadPolicy(bad)


class _FakeMachine:
    """A 2-core machine whose other processes use ``others`` cores: /proc/stat, the
    process's CPU time and the clock advance by ``dt`` per measurement."""

    def __init__(self, monkeypatch, others: float, own: float = 1.0):
        self.t, self.busy, self.total, self.own = 100.0, 50.0, 400.0, 10.0
        self.others, self.own_rate = others, own
        monkeypatch.setattr(th, "_machine_busy", lambda: (self.busy, self.total))
        monkeypatch.setattr(th, "_own_cpu", lambda: self.own)
        monkeypatch.setattr(th.time, "perf_counter", lambda: self.t)
        monkeypatch.setattr(th.os, "cpu_count", lambda: 2)
        monkeypatch.setattr(th, "usable_cores", lambda: 2)
        monkeypatch.setattr(th.numba.config, "NUMBA_NUM_THREADS", 2)
        monkeypatch.setattr(th, "_process_cap", None)  # whatever an earlier test set

    def advance(self, dt: float = 0.2) -> None:
        self.t += dt
        self.total += 2 * dt
        self.busy += (self.others + self.own_rate) * dt
        self.own += self.own_rate * dt


@pytest.mark.parametrize("others, expected", [(0.0, 2), (0.2, 2), (0.5, 1), (1.0, 1),
                                              (1.9, 1)])
def test_auto_leaves_the_cores_others_keep_busy(monkeypatch, others, expected):
    machine = _FakeMachine(monkeypatch, others)
    policy = th.ThreadPolicy("auto")
    machine.advance()
    assert policy.decide() == expected
    assert policy.others == pytest.approx(others)


def test_auto_follows_a_load_that_starts_and_stops(monkeypatch):
    machine = _FakeMachine(monkeypatch, 0.0)
    policy = th.ThreadPolicy("auto")
    machine.advance()
    assert policy.decide() == 2
    machine.others = 1.0
    machine.advance()
    assert policy.decide() == 1
    machine.others = 0.0
    machine.advance()
    assert policy.decide() == 2


def test_auto_keeps_its_decision_between_close_measurements(monkeypatch):
    machine = _FakeMachine(monkeypatch, 0.0)
    policy = th.ThreadPolicy("auto")
    machine.advance(0.01)  # shorter than MIN_INTERVAL: no measurement yet, one thread
    assert policy.decide() == 1 and policy.decisions == 0
    machine.advance(0.1)
    assert policy.decide() == 2 and policy.decisions == 1
    machine.others = 1.0
    machine.advance(0.01)
    assert policy.decide() == 2 and policy.decisions == 1
    machine.advance(0.1)
    assert policy.decide() == 1 and policy.decisions == 2


@pytest.mark.parametrize("load, expected", [(0.2, 2), (2.0, 1)])
def test_without_proc_stat_auto_reads_the_load_average(monkeypatch, load, expected):
    _FakeMachine(monkeypatch, 0.0)
    monkeypatch.setattr(th, "_machine_busy", lambda: None)
    monkeypatch.setattr(th.os, "getloadavg", lambda: (load, load, load))
    policy = th.ThreadPolicy("auto")
    assert policy.decide() == expected


def test_a_fixed_count_is_capped_by_the_pool():
    policy = th.ThreadPolicy(64)
    assert policy.decide() == numba.config.NUMBA_NUM_THREADS


def _worker_threads(queue) -> None:
    queue.put(th.ThreadPolicy("auto").decide())


def test_a_worker_process_runs_one_thread():
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_worker_threads, args=(q,))
    p.start()
    got = q.get(timeout=120)
    p.join()
    assert got == 1


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two Numba threads")
def test_results_do_not_depend_on_the_thread_count():
    cfg = make_config(dx=14e-6, n_layers=2)
    out = []
    for n in (1, 2):
        plant = make_plant(cfg, threads=n)
        plant.reset(3)
        r = [plant.print_layer(np.full(40, 125.0)) for _ in range(2)]
        assert {x.timings["threads"] for x in r} == {float(n)}
        out.append((np.concatenate([x.depth for x in r]), plant.particles.H.copy()))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    assert np.array_equal(out[0][0], out[1][0])
    assert np.array_equal(out[0][1], out[1][1])


def test_layer_timings_break_scan_and_cooling_down():
    plant = make_plant(make_config(dx=14e-6, n_layers=1))
    plant.reset(0)
    t = plant.print_layer(np.full(40, 125.0)).timings
    parts = sum(t[k] for k in ("conduction", "flow", "rebinning", "segment_measures"))
    assert t["conduction"] > 0 and parts <= t["scan"] + t["cool"]


def test_a_process_cap_holds_auto_to_it(monkeypatch):
    _FakeMachine(monkeypatch, 0.0)
    th.set_process_cap(1)  # undone by monkeypatch (the fake machine's _process_cap)
    assert th.ThreadPolicy("auto").decide() == 1
    th.set_process_cap(None)
    assert th.ThreadPolicy("auto").cores == 2
    with pytest.raises(ValueError):
        th.set_process_cap(0)
