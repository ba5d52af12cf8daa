"""The sweep runner: atomic per-task results, resume after a kill, process and Ray backends."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.sweep import (
    SweepError,
    adopt_finished,
    one_numba_thread,
    read_result,
    result_path,
    run_sweep,
    write_result,
)

sys.path.insert(0, str(Path(__file__).parent))
import sweep_tasks  # noqa: E402
import sweep_tasks_checks  # noqa: E402

TESTS = Path(__file__).parent
ROOT = TESTS.parent


def _same(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert set(ra) == set(rb)
        for k in ra:
            if isinstance(ra[k], np.ndarray):
                np.testing.assert_array_equal(ra[k], rb[k])
                assert ra[k].dtype == rb[k].dtype
            else:
                assert ra[k] == rb[k]


def _tasks(n, **extra):
    return [{"seed": s, **extra} for s in range(n)]


def test_inline_results_round_trip_in_task_order(tmp_path):
    res = run_sweep(sweep_tasks.noisy_task, _tasks(4), tmp_path / "a", workers=1, progress=False)
    direct = [sweep_tasks.noisy_task(t) for t in _tasks(4)]
    _same(res, direct)
    assert sorted(p.name for p in (tmp_path / "a").glob("task_*.npz")) == [
        f"task_{i:06d}.npz" for i in range(4)]


def test_spawn_pool_equals_inline(tmp_path):
    inline = run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path / "a", workers=1,
                       progress=False)
    pool = run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path / "b", workers=2,
                     progress=False)
    _same(inline, pool)


def test_warmup_runs_in_the_parent_only_before_workers(tmp_path):
    calls = []

    def warm():
        # the tasks' results must not exist yet: the warm-up comes before the workers
        calls.append(sorted(p.name for p in (tmp_path / "b").glob("task_*.npz")))

    run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path / "a", workers=1, warmup=warm,
              progress=False)
    assert calls == []  # no worker processes: nothing to warm
    run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path / "b", workers=2, warmup=warm,
              progress=False)
    assert calls == [[]]
    run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path / "b", workers=2, warmup=warm,
              resume=True, progress=False)
    assert len(calls) == 1  # all finished: no workers start


def test_existing_sweep_needs_resume_and_the_same_tasks(tmp_path):
    run_sweep(sweep_tasks.noisy_task, _tasks(2), tmp_path, workers=1, progress=False)
    with pytest.raises(FileExistsError, match="resume"):
        run_sweep(sweep_tasks.noisy_task, _tasks(2), tmp_path, workers=1, progress=False)
    with pytest.raises(ValueError, match="different sweep.*first difference at task 2"):
        run_sweep(sweep_tasks.noisy_task, _tasks(3), tmp_path, workers=1, resume=True,
                  progress=False)
    with pytest.raises(ValueError, match="holds a sweep of"):
        run_sweep(sweep_tasks.failing_task, _tasks(2), tmp_path, workers=1, resume=True,
                  progress=False)


def test_resume_skips_finished_and_reruns_corrupt(tmp_path):
    log = tmp_path / "log"
    tasks = _tasks(4, log=str(log))
    full = run_sweep(sweep_tasks.noisy_task, tasks, tmp_path / "run", workers=1, progress=False)
    assert len(list(log.iterdir())) == 4
    # a result lost and one truncated (as a copy by hand or a full disk would leave it)
    result_path(tmp_path / "run", 1).unlink()
    p3 = result_path(tmp_path / "run", 3)
    p3.write_bytes(p3.read_bytes()[:100])
    with pytest.warns(RuntimeWarning, match="task_000003.npz: not a readable"):
        again = run_sweep(sweep_tasks.noisy_task, tasks, tmp_path / "run", workers=1,
                          resume=True, progress=False)
    _same(full, again)
    runs = sorted(int(p.name.split("_")[0]) for p in log.iterdir())
    assert runs == [0, 1, 1, 2, 3, 3]


def test_a_changed_task_list_keeps_the_finished_results_and_runs_only_the_new(tmp_path):
    log = tmp_path / "log"
    old = _tasks(3, log=str(log))  # seeds 0, 1, 2
    first = run_sweep(sweep_tasks.noisy_task, old, tmp_path / "run", workers=1, progress=False)
    new = [{"seed": s, "log": str(log)} for s in (5, 2, 0)]  # one added, one dropped
    assert adopt_finished(tmp_path / "run", new) == 2
    assert (tmp_path / "run.0" / "sweep.json").exists()  # the old sweep is kept aside
    again = run_sweep(sweep_tasks.noisy_task, new, tmp_path / "run", workers=1, resume=True,
                      progress=False)
    _same([again[1], again[2]], [first[2], first[0]])
    runs = sorted(int(p.name.split("_")[0]) for p in log.iterdir())
    assert runs == [0, 1, 2, 5]  # only seed 5 ran again
    assert adopt_finished(tmp_path / "run", new) == 0  # unchanged: nothing to do
    assert adopt_finished(tmp_path / "none", new) == 0  # no sweep there


def test_failing_task_names_the_task_and_keeps_finished_results(tmp_path):
    with pytest.raises(SweepError, match="task 2"):
        run_sweep(sweep_tasks.failing_task, _tasks(4), tmp_path, workers=2, progress=False)
    # the results that arrived before the failure are on disk and read back
    for p in tmp_path.glob("task_*.npz"):
        assert read_result(p)["seed"] != 2


def test_result_files_are_checked(tmp_path):
    p = tmp_path / "r.npz"
    write_result(p, 0, "k0", {"a": np.arange(3), "b": 1.5})
    with pytest.raises(ValueError, match="another task"):
        read_result(p, "k1")
    with pytest.raises(TypeError, match="object array"):
        write_result(p, 0, "k0", {"a": np.array([{}], dtype=object)})
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_result(p, 0, "k0", {"a": object()})
    # the failed writes left the good file as it was
    assert read_result(p, "k0")["b"] == 1.5
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz: not a readable sweep result"):
        read_result(tmp_path / "junk.npz")


def test_kill_mid_sweep_then_resume_gives_the_same_results(tmp_path):
    """A sweep in its own process group is SIGKILLed after some results are written;
    the restarted sweep runs only the missing tasks and returns what an uninterrupted
    run returns."""
    n = 8
    log = tmp_path / "log"
    run = tmp_path / "run"
    tasks = _tasks(n, sleep=0.4, log=str(log))
    code = (f"import sys; sys.path.insert(0, {str(TESTS)!r}); import sweep_tasks; "
            "from agents.sweep import run_sweep; "
            f"run_sweep(sweep_tasks.noisy_task, {tasks!r}, {str(run)!r}, workers=2, "
            "progress=False)")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(run.glob("task_*.npz"))) < 3:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool workers
        proc.wait()
    written = sorted(int(p.stem.split("_")[1]) for p in run.glob("task_*.npz"))
    assert 3 <= len(written) < n
    before = {p.name for p in log.iterdir()}
    res = run_sweep(sweep_tasks.noisy_task, tasks, run, workers=2, resume=True, progress=False)
    _same(res, [sweep_tasks.noisy_task({**t, "log": ""}) for t in tasks])
    rerun = sorted(int(name.split("_")[0]) for name in {p.name for p in log.iterdir()} - before)
    assert not set(rerun) & set(written), "finished tasks ran again"
    assert set(rerun) | set(written) == set(range(n))


def test_ray_backend_equals_process_backend(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    # Ray workers import the task module by name: they inherit this environment
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), str(ROOT)]))
    from agents.sweep import start_local_ray

    start_local_ray(2)
    try:
        res = run_sweep(sweep_tasks.noisy_task, _tasks(4), tmp_path / "ray", backend="ray",
                        progress=False)
        threads = run_sweep(sweep_tasks.numba_threads_task, _tasks(2), tmp_path / "t",
                            backend="ray", initializer=one_numba_thread, progress=False)
        with pytest.raises(SweepError, match="task 2"):
            run_sweep(sweep_tasks.failing_task, _tasks(3), tmp_path / "f", backend="ray",
                      progress=False)
    finally:
        ray.shutdown()
    _same(res, [sweep_tasks.noisy_task(t) for t in _tasks(4)])
    assert [r["threads"] for r in threads] == [1, 1]


def _listening(pids):
    """(process name, address) of every TCP socket in LISTEN state held by ``pids``."""
    import psutil  # after ``import ray``: Ray ships one in ray/thirdparty_files

    out = set()
    for c in psutil.net_connections(kind="inet"):
        if c.status == psutil.CONN_LISTEN and c.pid in pids:
            try:
                name = psutil.Process(c.pid).name()
            except psutil.Error:
                continue
            out.add((name, c.laddr.ip))
    return out


def test_local_ray_instance_listens_on_loopback_only(monkeypatch):
    """Every server of the local instance (GCS, raylet, the driver's and a worker's
    gRPC servers, the runtime-env agent) listens on 127.0.0.1, nowhere else."""
    ray = pytest.importorskip("ray")
    from agents.sweep import start_local_ray

    pytest.importorskip("psutil")
    import psutil

    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    start_local_ray(1)
    try:
        def pid():  # nested: Ray ships it by value, the worker needs no import
            import os

            return os.getpid()

        worker_pid = ray.get(ray.remote(pid).remote())  # a worker is up
        me = psutil.Process()
        pids = {me.pid} | {p.pid for p in me.children(recursive=True)}
        sockets = _listening(pids)
    finally:
        ray.shutdown()
    assert worker_pid in pids
    names = {n for n, _ in sockets}
    assert {"gcs_server", "raylet"} <= names, sockets
    exposed = {(n, ip) for n, ip in sockets if ip not in ("127.0.0.1", "::ffff:127.0.0.1", "::1")}
    assert not exposed, f"listening beyond loopback: {sorted(exposed)}"
    # the switch was set for the start only
    assert "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ


def test_loopback_addresses_are_recognised():
    from agents.sweep import _is_loopback_address

    for a in ("127.0.0.1:6379", "localhost:6379", "[::1]:6379"):
        assert _is_loopback_address(a)
    for a in ("auto", "10.0.0.5:6379", "ray://127.0.0.1:10001", "[2001:db8::1]:6379"):
        assert not _is_loopback_address(a)


def test_a_result_json_cannot_hold_names_the_task_and_key(tmp_path):
    log = tmp_path / "log"
    with pytest.raises(SweepError, match=r"task 1 .*result tag\.when \(type set\)"):
        run_sweep(sweep_tasks_checks.unstorable_task, _tasks(3, log=str(log)), tmp_path / "a",
                  workers=1, progress=False)
    assert sorted(p.name.split("_")[0] for p in log.iterdir()) == ["0", "1"]  # stopped at task 1
    with pytest.raises(SweepError, match=r"task 1 .*result tag\.when"):
        run_sweep(sweep_tasks_checks.unstorable_task, _tasks(3), tmp_path / "b", workers=2,
                  progress=False)
    with pytest.raises(TypeError, match=r"result a\[1\] \(type object\)"):
        write_result(tmp_path / "r.npz", 0, "k", {"a": [1, object()]})


def test_tasks_are_checked_before_any_runs(tmp_path):
    log = tmp_path / "log"
    tasks = _tasks(3, log=str(log)) + [{"seed": 3, "opts": {"ids": {1, 2}}}]
    with pytest.raises(TypeError, match=r"task 3: entry opts\.ids \(type set\)"):
        run_sweep(sweep_tasks.noisy_task, tasks, tmp_path / "a", workers=1, progress=False)
    assert not log.exists()  # nothing ran
    with pytest.raises(TypeError, match="task 0 is a list"):
        run_sweep(sweep_tasks.noisy_task, [[1]], tmp_path / "b", workers=1, progress=False)


def test_bad_arguments():
    with pytest.raises(ValueError, match="backend"):
        run_sweep(sweep_tasks.noisy_task, _tasks(1), "unused", backend="dask")
    with pytest.raises(ValueError, match="address"):
        run_sweep(sweep_tasks.noisy_task, _tasks(1), "unused", address="auto")
    with pytest.raises(ValueError, match="distinct"):
        run_sweep(sweep_tasks.noisy_task, [{"seed": 1}, {"seed": 1}], "unused_dir_x")


TINY = {"dx": 18e-6, "track_length": 0.5e-3, "n_layers": 2, "max_episode_steps": 2}


def test_identification_data_resumes_to_the_same_dataset(tmp_path):
    from agents.lpv.identification import generate_dataset

    run = tmp_path / "prints"
    full = generate_dataset(3, seed=5, env_kwargs=TINY, processes=1, progress=False,
                            run_dir=run)
    result_path(run, 1).unlink()  # killed before print 1 was finished
    again = generate_dataset(3, seed=5, env_kwargs=TINY, processes=1, progress=False,
                             run_dir=run, resume=True)
    fresh = generate_dataset(3, seed=5, env_kwargs=TINY, processes=1, progress=False)
    for ds in (again, fresh):
        for name in ds._ARRAYS:
            a, b = getattr(ds, name), getattr(full, name)
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        assert {k: v for k, v in ds.metadata.items() if k != "date"} == {
            k: v for k, v in full.metadata.items() if k != "date"}
    np.testing.assert_array_equal(full.print_index, [0, 0, 1, 1, 2, 2])
    with pytest.raises(FileExistsError, match="resume"):
        generate_dataset(3, seed=5, env_kwargs=TINY, processes=1, progress=False, run_dir=run)
