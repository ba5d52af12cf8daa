"""Sweeps that scale out and survive: many independent tasks, one result file each.

A sweep is a list of task specifications (JSON-able dicts: seeds, env overrides,
...) and one module-level function ``fn(task) -> dict``; the result of a task is a
dict of numpy arrays and JSON-able values. :func:`run_sweep` runs the tasks on a
backend and writes every result, as soon as it arrives, to its own file in a run
directory, atomically (``task_000012.npz``, arrays plus a JSON metadata entry, no
pickle). A sweep that is killed and started again on the same run directory with
``resume=True`` skips the tasks whose result files are there and reads them back,
so the final, merged output is the same as that of an uninterrupted run.

Backends:

* ``"process"`` (default): a local pool of ``workers`` processes, ``spawn`` start
  method (Numba and threads do not survive ``fork``); ``workers=1`` runs the tasks
  in this process.
* ``"ray"``: Ray tasks (one CPU each). With ``address=None`` a local Ray instance
  with ``workers`` CPUs is started (no dashboard, no usage reporting) and shut down
  at the end; with ``address="host:port"`` or ``"auto"`` the sweep joins an
  existing cluster. Results come back to this process, which writes the files, so
  workers need no shared file system.

Both backends show a tqdm bar over tasks.

Usage::

    from agents.sweep import run_sweep
    results = run_sweep(my_task, [{"seed": s} for s in range(100)], "runs/sweep_a",
                        backend="ray", workers=2, resume=True)
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lpbf_env.io import atomic_write, dumps, read_npz, utc_now

BACKENDS = ("process", "ray")
"""Backends :func:`run_sweep` knows."""

_RESULT_FORMAT = "lpbf-gym sweep result v1"
_MANIFEST_FORMAT = "lpbf-gym sweep v1"
_MANIFEST = "sweep.json"
_META_KEY = "__metadata__"


class SweepError(RuntimeError):
    """A task of a sweep failed; the message names the task and its result file."""


# ----------------------------------------------------------------------------- files


def task_key(task: Mapping[str, Any]) -> str:
    """SHA-256 of the task's JSON (sorted keys): what identifies a task across restarts."""
    return hashlib.sha256(dumps(task).encode()).hexdigest()


def fn_name(fn: Callable[..., Any]) -> str:
    """``module:qualname`` of a task function (it must be importable by the workers)."""
    return f"{fn.__module__}:{fn.__qualname__}"


def result_path(run_dir: str | os.PathLike[str], index: int) -> Path:
    """File of task ``index`` in ``run_dir``."""
    return Path(run_dir) / f"task_{index:06d}.npz"


def write_result(path: str | os.PathLike[str], index: int, key: str,
                 result: Mapping[str, Any]) -> None:
    """Write one task's result atomically: arrays as npz entries, the rest as JSON."""
    if not isinstance(result, Mapping):
        raise TypeError(f"a task must return a dict, got {type(result).__name__}")
    arrays: dict[str, np.ndarray] = {}
    values: dict[str, Any] = {}
    for name, value in result.items():
        if name == _META_KEY:
            raise ValueError(f"result key {_META_KEY!r} is reserved")
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                raise TypeError(f"result {name!r} is an object array (would need pickle)")
            arrays[name] = value
        else:
            values[name] = value
    meta = {"format": _RESULT_FORMAT, "task_index": int(index), "task_key": key,
            "values": values, "arrays": sorted(arrays), "date": utc_now()}
    text = dumps(meta)  # raises TypeError naming the type of a value JSON cannot hold
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays, **{_META_KEY: np.array(text)})


def read_result(path: str | os.PathLike[str], key: str | None = None) -> dict[str, Any]:
    """Read a result file; ``ValueError`` naming the file if it is truncated, corrupt,
    not a sweep result, or (with ``key``) the result of another task."""
    entries = read_npz(path, "sweep result")
    if _META_KEY not in entries:
        raise ValueError(f"{path}: not a sweep result file (no metadata entry)")
    try:
        meta = json.loads(str(entries[_META_KEY]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: unreadable sweep result metadata ({exc})") from exc
    if meta.get("format") != _RESULT_FORMAT:
        raise ValueError(f"{path}: not a sweep result file (format {meta.get('format')!r})")
    missing = [name for name in meta.get("arrays", []) if name not in entries]
    if missing:
        raise ValueError(f"{path}: sweep result lacks arrays {missing}")
    out: dict[str, Any] = {name: entries[name] for name in meta["arrays"]}
    if key is not None and meta.get("task_key") != key:
        raise ValueError(f"{path}: holds the result of another task (key mismatch)")
    out.update(meta["values"])
    return out


def _check_manifest(run_dir: Path, name: str, keys: list[str], resume: bool) -> None:
    """Write the sweep's manifest, or check that the run directory holds this sweep."""
    path = run_dir / _MANIFEST
    manifest = {"format": _MANIFEST_FORMAT, "fn": name, "n_tasks": len(keys), "task_keys": keys}
    if path.exists():
        if not resume:
            raise FileExistsError(f"{run_dir} already holds a sweep; pass resume=True "
                                  "(--resume) to continue it, or choose another run directory")
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: unreadable sweep manifest ({exc})") from exc
        if old.get("format") != _MANIFEST_FORMAT:
            raise ValueError(f"{path}: not a sweep manifest")
        if old.get("fn") != name:
            raise ValueError(f"{run_dir} holds a sweep of {old.get('fn')}, not of {name}")
        if old.get("task_keys") != keys:
            old_keys = old.get("task_keys") or []
            diff = next((i for i, (a, b) in enumerate(zip(old_keys, keys, strict=False))
                         if a != b),
                        min(len(old_keys), len(keys)))
            raise ValueError(f"{run_dir} holds a different sweep ({len(old_keys)} tasks, "
                             f"this one {len(keys)}; first difference at task {diff}); "
                             "choose another run directory")
        return
    with atomic_write(path) as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=1))


def finished_tasks(run_dir: str | os.PathLike[str], tasks: Sequence[Mapping[str, Any]]
                   ) -> list[int]:
    """Indices of the tasks whose result file in ``run_dir`` reads back and matches."""
    done = []
    for i, task in enumerate(tasks):
        path = result_path(run_dir, i)
        if not path.exists():
            continue
        try:
            read_result(path, task_key(task))
        except ValueError as exc:
            warnings.warn(f"{exc}; task {i} runs again", RuntimeWarning, stacklevel=2)
            continue
        done.append(i)
    return done


# ----------------------------------------------------------------------------- workers

_worker_ready = False


def one_numba_thread() -> None:
    """Worker initializer: one Numba thread per worker process. Two workers with two
    threads each would oversubscribe two cores and run slower than either alone."""
    import numba

    numba.set_num_threads(1)


def _call(job: tuple[Callable[..., Any], int, Mapping[str, Any]]) -> tuple[int, Any]:
    fn, index, task = job
    try:
        return index, fn(task)
    except Exception as exc:
        # the pool re-raises in the parent without saying which task it was
        raise SweepError(f"task {index} ({dumps(task)[:200]}) failed: "
                         f"{type(exc).__name__}: {exc}") from None


def _ray_call(fn: Callable[..., Any], index: int, task: Mapping[str, Any],
              initializer: Callable[[], None] | None) -> tuple[int, Any]:
    global _worker_ready
    if initializer is not None and not _worker_ready:
        initializer()
        _worker_ready = True
    return index, fn(task)


def _run_process(fn, pending, tasks, workers, initializer, on_result) -> None:
    if workers <= 1 or len(pending) <= 1:
        for i in pending:
            on_result(i, fn(tasks[i]))
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    jobs = [(fn, i, tasks[i]) for i in pending]
    with ctx.Pool(processes=min(workers, len(pending)), initializer=initializer) as pool:
        for i, result in pool.imap_unordered(_call, jobs, chunksize=1):
            on_result(i, result)


def _run_ray(fn, pending, tasks, workers, address, initializer, on_result) -> None:
    # no usage report leaves the machine (Ray reads this before it starts)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    started = False
    if not ray.is_initialized():
        if address is None:
            # a local instance on the loopback interface: nothing is looked up or exposed
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                     _node_ip_address="127.0.0.1")
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_call)
        fn_ref = ray.put(fn)
        refs = {remote.remote(fn_ref, i, tasks[i], initializer): i for i in pending}
        waiting = list(refs)
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            for ref in ready:
                try:
                    i, result = ray.get(ref)
                except Exception as exc:
                    for other in waiting:
                        ray.cancel(other)
                    raise SweepError(f"task {refs[ref]} failed on Ray: {exc}") from exc
                on_result(i, result)
    finally:
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------- sweep


def run_sweep(
    fn: Callable[[Mapping[str, Any]], Mapping[str, Any]],
    tasks: Sequence[Mapping[str, Any]],
    run_dir: str | os.PathLike[str],
    *,
    backend: str = "process",
    workers: int = 2,
    address: str | None = None,
    resume: bool = False,
    initializer: Callable[[], None] | None = None,
    warmup: Callable[[], Any] | None = None,
    progress: bool = True,
    desc: str = "sweep",
    unit: str = "task",
) -> list[dict[str, Any]]:
    """Run ``fn`` on every task; one atomic result file per task in ``run_dir``.

    :param fn: module-level function (importable by the workers) of one task spec,
        returning a dict of numpy arrays and JSON-able values.
    :param tasks: task specs, JSON-able dicts; their JSON identifies a task on resume.
    :param run_dir: directory of the result files and of the sweep's manifest.
    :param backend: ``"process"`` (spawn pool) or ``"ray"``.
    :param workers: worker processes (process backend) or CPUs of the local Ray
        instance started when ``address`` is None.
    :param address: Ray cluster to join (``"auto"``, ``"host:port"``); Ray only.
    :param resume: continue the sweep already in ``run_dir`` (finished tasks are read
        back, not run); without it an existing sweep in ``run_dir`` is an error.
    :param initializer: called once in each worker process before its first task
        (not when the tasks run in this process: ``workers=1``, or one task left).
    :param warmup: called once in this process before workers start, when tasks are
        left and they run in other processes on this machine (``workers > 1``, or a
        local Ray instance), e.g. :func:`lpbf_env.warmup.warm_kernels` for the plants
        of the tasks: workers then read compiled kernels from the cache instead of
        compiling them at the same time, which Numba's unlocked cache index does not
        survive (:mod:`lpbf_env.warmup`).
    :param progress: show a tqdm bar over tasks.
    :param desc: label of the bar. :param unit: what the bar counts.
    :return: the results of all tasks in task order, as read back from their files
        (so a resumed sweep returns exactly what an uninterrupted one does).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r}; choose one of {BACKENDS}")
    if address is not None and backend != "ray":
        raise ValueError(f"address={address!r} is for backend='ray', not {backend!r}")
    if workers < 1:
        raise ValueError(f"workers={workers} must be at least 1")
    tasks = list(tasks)
    if not tasks:
        raise ValueError("a sweep needs at least one task")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    keys = [task_key(t) for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("tasks must be distinct (two tasks have the same specification)")
    _check_manifest(run_dir, fn_name(fn), keys, resume)
    done = set(finished_tasks(run_dir, tasks)) if resume else set()
    pending = [i for i in range(len(tasks)) if i not in done]

    from tqdm.auto import tqdm

    bar = tqdm(total=len(tasks), initial=len(done), desc=desc, unit=unit,
               disable=not progress)

    def on_result(i: int, result: Mapping[str, Any]) -> None:
        write_result(result_path(run_dir, i), i, keys[i], result)
        bar.update(1)

    parallel = len(pending) > 1 and (workers > 1 if backend == "process" else address is None)
    if warmup is not None and parallel:
        warmup()
    try:
        if pending and backend == "process":
            _run_process(fn, pending, tasks, workers, initializer, on_result)
        elif pending:
            _run_ray(fn, pending, tasks, workers, address, initializer, on_result)
    finally:
        bar.close()
    return [read_result(result_path(run_dir, i), keys[i]) for i in range(len(tasks))]
