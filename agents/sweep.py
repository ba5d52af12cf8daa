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

  Network exposure. Ray on Linux binds its servers (GCS, raylet, every worker's
  gRPC server, the runtime-env agent) to the node's address, and resolves a
  loopback ``node_ip_address`` to the machine's routable one, i.e. they listen on
  all interfaces unless told otherwise. The local instance of ``address=None`` is
  therefore started with Ray's single-machine switch
  (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, set for the start only), which keeps the
  node address at 127.0.0.1: all its servers listen on 127.0.0.1 only, and
  :func:`run_sweep` refuses to run if the started node reports another address.
  The same is done when ``address`` is a loopback ``host:port`` (127.0.0.1, ::1,
  localhost). Joining any other cluster (``"auto"``, a remote ``host:port``), this
  process's Ray driver listens the way that cluster's nodes do (Ray's default: all
  interfaces of the node's address); what protects it then is the cluster's own
  guard (Ray's token authentication, ``RAY_AUTH_MODE=token``, and its network), not
  this module.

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

from lpbf_env.io import atomic_write, dumps, is_jsonable, read_npz, utc_now

BACKENDS = ("process", "ray")
"""Backends :func:`run_sweep` knows."""

_RESULT_FORMAT = "lpbf-gym sweep result v1"
_MANIFEST_FORMAT = "lpbf-gym sweep v1"
_MANIFEST = "sweep.json"
_META_KEY = "__metadata__"


class SweepError(RuntimeError):
    """A task of a sweep failed; the message names the task and its result file."""


def _non_json(value: Any, path: str) -> str | None:
    """The dotted path of the first part of ``value`` that :func:`lpbf_env.io.dumps`
    cannot store, with its type (None if all of it can)."""
    if is_jsonable(value):
        return None
    if isinstance(value, Mapping):
        for k, v in value.items():
            if not isinstance(k, str | int | float | bool) and k is not None:
                return f"{path} (key {k!r} of type {type(k).__name__})"
            found = _non_json(v, f"{path}.{k}")
            if found:
                return found
    elif isinstance(value, list | tuple):
        for j, v in enumerate(value):
            found = _non_json(v, f"{path}[{j}]")
            if found:
                return found
    return f"{path} (type {type(value).__name__})"


def check_result(result: Any) -> None:
    """``TypeError`` naming the offending key unless ``result`` is what a task may
    return: a dict with string keys, each value a numpy array of a non-object dtype or
    something JSON can hold (numbers, strings, None, lists, dicts, numpy scalars)."""
    if not isinstance(result, Mapping):
        raise TypeError(f"a task must return a dict, got {type(result).__name__}")
    for name, value in result.items():
        if not isinstance(name, str):
            raise TypeError(f"result key {name!r} is not a string")
        if name == _META_KEY:
            raise ValueError(f"result key {_META_KEY!r} is reserved")
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                raise TypeError(f"result {name!r} is an object array (would need pickle)")
            continue
        bad = _non_json(value, name)
        if bad:
            raise TypeError(f"result {bad} is not JSON serialisable (return arrays, numbers, "
                            "strings, lists or dicts)")


def check_task(index: int, task: Any) -> None:
    """``TypeError`` naming the task and key unless ``task`` is a JSON-able dict."""
    if not isinstance(task, Mapping):
        raise TypeError(f"task {index} is a {type(task).__name__}, not a dict")
    bad = next((b for k, v in task.items() if (b := _non_json(v, str(k)))), None)
    if bad:
        raise TypeError(f"task {index}: entry {bad} is not JSON serialisable (a task "
                        "specification must be JSON: it identifies the task on resume)")


def _checked(fn: Callable[..., Any], index: int, task: Mapping[str, Any]) -> Any:
    """``fn(task)`` with its result checked where it was produced, so that a result the
    files cannot hold fails naming the task and the key, not later in the parent."""
    result = fn(task)
    try:
        check_result(result)
    except (TypeError, ValueError) as exc:
        raise SweepError(f"task {index} ({dumps(task)[:200]}) returned a result that cannot "
                         f"be stored: {exc}") from None
    return result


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
    check_result(result)
    arrays: dict[str, np.ndarray] = {}
    values: dict[str, Any] = {}
    for name, value in result.items():
        if isinstance(value, np.ndarray):
            arrays[name] = value
        else:
            values[name] = value
    meta = {"format": _RESULT_FORMAT, "task_index": int(index), "task_key": key,
            "values": values, "arrays": sorted(arrays), "date": utc_now()}
    text = dumps(meta)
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


def adopt_finished(run_dir: str | os.PathLike[str], tasks: Sequence[Mapping[str, Any]]) -> int:
    """Keep the results a run directory already has when a study's task list changed
    (powers, inputs, rungs or seeds added or removed), so that ``resume`` then runs only
    the new tasks: the old sweep moves to ``<run_dir>.<n>`` and every result whose task
    is still wanted is copied to its new place, checked by its task key. Returns the
    number kept (0 if there was no sweep or nothing changed)."""
    import shutil

    run_dir = Path(run_dir)
    manifest = run_dir / "sweep.json"
    if not manifest.exists():
        return 0
    old_keys = json.loads(manifest.read_text()).get("task_keys") or []
    new_keys = [task_key(t) for t in tasks]
    if old_keys == new_keys:
        return 0
    n = 0
    while run_dir.with_name(f"{run_dir.name}.{n}").exists():
        n += 1
    old_dir = run_dir.with_name(f"{run_dir.name}.{n}")
    run_dir.rename(old_dir)
    run_dir.mkdir()
    where = {k: j for j, k in enumerate(new_keys)}
    kept = 0
    for i, key in enumerate(old_keys):
        src = result_path(old_dir, i)
        if key not in where or not src.exists():
            continue
        try:
            read_result(src, key)
        except ValueError:
            continue  # a truncated or foreign file: that task runs again
        shutil.copy2(src, result_path(run_dir, where[key]))
        kept += 1
    print(f"the task list changed: kept {kept} finished results of {old_dir}")
    return kept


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

    from lpbf_env.threads import set_process_cap

    numba.set_num_threads(1)
    set_process_cap(1)  # the plants' "auto" thread policy keeps to it


def _call(job: tuple[Callable[..., Any], int, Mapping[str, Any]]) -> tuple[int, Any]:
    fn, index, task = job
    try:
        return index, _checked(fn, index, task)
    except SweepError:
        raise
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
    return index, _checked(fn, index, task)


def _run_process(fn, pending, tasks, workers, initializer, on_result) -> None:
    if workers <= 1 or len(pending) <= 1:
        for i in pending:
            on_result(i, _checked(fn, i, tasks[i]))
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    jobs = [(fn, i, tasks[i]) for i in pending]
    with ctx.Pool(processes=min(workers, len(pending)), initializer=initializer) as pool:
        for i, result in pool.imap_unordered(_call, jobs, chunksize=1):
            on_result(i, result)


_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _is_loopback_address(address: str) -> bool:
    """Whether a Ray ``host:port`` address names this machine's loopback interface."""
    host = (address[1:].split("]", 1)[0] if address.startswith("[")
            else address.rsplit(":", 1)[0])
    return host in _LOOPBACK


class _loopback_node:  # noqa: N801 - used as a context manager, like a function
    """Ray's single-machine mode for the duration of a ``ray.init``: the node address
    stays 127.0.0.1 instead of being resolved to a routable one, so Ray's servers bind
    loopback only. The environment variable is what the GCS, raylet and workers
    started now inherit; the constant is Ray's copy of it in this process, read when
    ``ray.init`` resolves the node address (Ray reads the variable once, at import)."""

    _VAR = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"

    def __enter__(self):
        import ray._private.ray_constants as constants

        self._constants = constants
        self._env = os.environ.get(self._VAR)
        self._flag = getattr(constants, "ENABLE_RAY_CLUSTER", None)
        os.environ[self._VAR] = "0"
        constants.ENABLE_RAY_CLUSTER = False
        return self

    def __exit__(self, *exc):
        if self._env is None:
            os.environ.pop(self._VAR, None)
        else:
            os.environ[self._VAR] = self._env
        if self._flag is not None:
            self._constants.ENABLE_RAY_CLUSTER = self._flag
        return False


def start_local_ray(workers: int) -> None:
    """Start the local Ray instance of a sweep: ``workers`` CPUs, no dashboard, no
    usage report, every server bound to 127.0.0.1 (see the module docstring).

    :raises RuntimeError: if the started node reports an address other than
        127.0.0.1 (a Ray version that ignores the single-machine switch); the
        instance is shut down first.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    with _loopback_node():
        ray.init(num_cpus=max(1, int(workers)), include_dashboard=False,
                 log_to_driver=False, _node_ip_address="127.0.0.1")
    node_ip = ray.util.get_node_ip_address()
    if node_ip != "127.0.0.1":
        ray.shutdown()
        raise RuntimeError(f"the local Ray instance came up on {node_ip}, not 127.0.0.1: "
                           "its servers would listen beyond loopback; refusing to run")


def _run_ray(fn, pending, tasks, workers, address, initializer, on_result) -> None:
    # no usage report leaves the machine (Ray reads this before it starts)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    started = False
    if not ray.is_initialized():
        if address is None:
            start_local_ray(workers)
        elif _is_loopback_address(address):
            with _loopback_node():
                ray.init(address=address, include_dashboard=False, log_to_driver=False,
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
        All are checked before anything runs (``TypeError`` naming the task and key);
        each result is checked in the worker that produced it (:func:`check_result`;
        :class:`SweepError` naming the task and the offending key).
    :param run_dir: directory of the result files and of the sweep's manifest.
    :param backend: ``"process"`` (spawn pool) or ``"ray"``.
    :param workers: worker processes (process backend) or CPUs of the local Ray
        instance started when ``address`` is None.
    :param address: Ray cluster to join (``"auto"``, ``"host:port"``); Ray only. A
        loopback ``host:port`` is joined as a loopback-only node; any other cluster is
        joined with Ray's defaults (see "Network exposure" in the module docstring).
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
    for i, task in enumerate(tasks):
        check_task(i, task)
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
