"""The fidelity ladder: every plant on the same inputs, its cost and its error against a reference.

    python scripts/ladder.py                        # the ladder of docs/ladder.md
    python scripts/ladder.py --preset quick         # a tiny ladder in about a minute
    python scripts/ladder.py --resume --ship        # continue a killed or changed run; ship it
    python scripts/ladder.py --stages summary       # summarise what is on disk, run nothing
    python scripts/ladder.py --stages prints,closed-loop --workers 2 --backend ray

Rungs (:data:`PRESETS`) are ``gym.make`` overrides: the thermo-fluid plant and the
thermal one at several dx, both powder models, the surrogate plant; beside them the
LPV model as a pure predictor (it needs theta, which it takes from the reference's
prints: its error is that of the model within a layer, not of the layer-to-layer heat).
Every rung prints every geometry under every input (``const125``: 125 W on every lit
segment; ``valP``: validation print P of ``scripts/run/identify.py``'s excitation, three
sections per layer from U[100, 150] W, drawn from ``SeedSequence(100000, spawn_key=(P,))``
so that all rungs and seeds see the same powers) for every seed (the env seed).

Stages:

* ``prints``: every print a task of :func:`agents.sweep.run_sweep` (one result file
  each, ``--resume`` skips those on disk, a progress bar over prints), one Numba thread
  per worker; with ``--resume`` a run directory whose task list changed (inputs,
  rungs, seeds) keeps the prints it has (:func:`agents.sweep.adopt_finished`). Recorded per layer:
  depth, length, remelt depth and mask per segment (m), theta (K), unmelted fraction
  (-), wall and CPU seconds; per print the peak resident memory (MiB, the worker's
  high-water mark reset before the print).
* ``closed-loop``: for each rung of ``closed_loop_rungs``, the LPV model identified on
  that rung (``n_train`` prints of identification excitation, output-error fit) drives
  the LPV-MPC on the reference plant; the RMS depth error over layers 3-10 of each
  seed (the evaluator's protocol, :func:`agents.evaluate.evaluate_agents`).
* ``summary``: :func:`lpbf_env.ladder.build_ladder` (errors, intervals, floors, costs)
  into ``--out`` (JSON; ``--ship`` also to ``lpbf_env/data/ladder.json``, which
  :func:`lpbf_env.ladder.recommend` reads) and the table printed. Alone it runs nothing:
  it summarises the prints on disk (``partial`` in the JSON when some are missing).

The chart and the tables of docs/ladder.md are drawn from ``--out`` by
``scripts/report.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from agents.sweep import adopt_finished, one_numba_thread, run_sweep  # noqa: E402
from lpbf_env.io import atomic_write, code_version, dumps, utc_now  # noqa: E402

VALIDATION_ROOT_SEED = 100_000
"""Root seed of ``scripts/run/identify.py``'s validation prints (its ``--seed`` 0 + 100000)."""

TF = {"fidelity": "thermofluid", "powder": "rainfall"}
PRESETS: dict[str, dict[str, Any]] = {
    "full": {
        "reference": "thermofluid-dx7",
        "reference_why": (
            "the finest thermo-fluid plant affordable for 24 prints of 10 layers on two "
            "cores (dx = 5 um costs about 3x, 3.5 um about 8x); its convergence in dx is "
            "not shown (docs/thermofluid.md), so errors below are against this plant, not "
            "against a converged one"),
        "rungs": {
            "thermofluid-dx7": {**TF, "dx": 7e-6},
            "thermofluid-dx10": {**TF, "dx": 10e-6},
            # dx = 14 um is not posed: the plant needs grains of at least 3.5 dx (40 um)
            "thermal-rainfall-dx5": {"fidelity": "thermal", "powder": "rainfall", "dx": 5e-6},
            "thermal-rainfall-dx7": {"fidelity": "thermal", "powder": "rainfall", "dx": 7e-6},
            "thermal-rainfall-dx10": {"fidelity": "thermal", "powder": "rainfall", "dx": 10e-6},
            "thermal-rainfall-dx14": {"fidelity": "thermal", "powder": "rainfall", "dx": 14e-6},
            "thermal-packing-dx5": {"fidelity": "thermal", "powder": "packing", "dx": 5e-6},
            "thermal-packing-dx7": {"fidelity": "thermal", "powder": "packing", "dx": 7e-6},
            "thermal-packing-dx10": {"fidelity": "thermal", "powder": "packing", "dx": 10e-6},
            "thermal-packing-dx14": {"fidelity": "thermal", "powder": "packing", "dx": 14e-6},
            "surrogate": {"fidelity": "surrogate"},
        },
        "predictors": {"lpv-thermal-dx7": "agents/data/lpv_thermal_dx7.npz"},
        "inputs": ["const125", "val0", "val1", "val2"],
        "geometries": ["brick", "overhang"],
        "seeds": [0, 1, 2],
        "n_layers": 10,
        "closed_loop_rungs": ["thermal-packing-dx14", "thermal-packing-dx7"],
        # every arm identified the same way (not the shipped model, which had 20 prints
        # and its own noise figures): the difference is then the rung's
        "closed_loop_models": {},
        "closed_loop_geometries": ["brick"],
        "n_train": 10,
        "train_layers": 15,
    },
    "quick": {
        "reference": "thermal-packing-dx14",
        "reference_why": "the quick preset's stand-in reference (a tiny run of the machinery)",
        "rungs": {
            "thermal-packing-dx14": {"fidelity": "thermal", "powder": "packing", "dx": 14e-6},
            "thermal-packing-dx18": {"fidelity": "thermal", "powder": "packing", "dx": 18e-6},
            "surrogate": {"fidelity": "surrogate"},
        },
        "predictors": {"lpv-thermal-dx7": "agents/data/lpv_thermal_dx7.npz"},
        "inputs": ["const125", "val0"],
        "geometries": ["brick"],
        "seeds": [0, 1],
        "n_layers": 3,
        "closed_loop_rungs": ["thermal-packing-dx18"],
        "closed_loop_models": {},
        "closed_loop_geometries": ["brick"],
        "n_train": 2,
        "train_layers": 3,
    },
}
"""Ladder configurations: rungs (label -> ``gym.make`` overrides), predictors (label ->
LPV model file), inputs, geometries, seeds, layers per print; the rungs whose identified
MPC runs on the reference (``closed_loop_rungs``), with ``n_train`` identification prints
of ``train_layers`` layers each, unless ``closed_loop_models`` names the model file
already identified on that rung."""


def _input_power(name: str):
    """Per-layer power (W) as a function of the lit mask for input ``name``."""
    from agents.lpv.identification import identification_profile

    if name.startswith("const"):
        power = float(name[5:])
        return lambda mask: np.full(mask.size, power)
    if name.startswith("val") and name[3:].isdigit():
        rng = np.random.default_rng(np.random.SeedSequence(VALIDATION_ROOT_SEED,
                                                           spawn_key=(int(name[3:]),)))
        return lambda mask: identification_profile(rng, mask)
    raise ValueError(f"input {name!r}: expected 'const<W>' or 'val<P>'")


def _rss_mib(field: str) -> float:
    """A field of /proc/self/status in MiB (nan where there is no /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _reset_peak_rss() -> bool:
    """Reset this process's resident high-water mark (Linux clear_refs 5)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def ladder_print(task: Mapping[str, Any]) -> dict[str, Any]:
    """One print of ``task`` (rung overrides ``env``, ``geometry``, ``input``, ``seed``,
    ``n_layers``): per-layer arrays (SI) and the print's cost."""
    import gymnasium as gym

    import lpbf_env  # noqa: F401  (registers the envs)
    from lpbf_env import ENV_IDS
    from lpbf_env.sph.stability import StabilityError

    n_layers = int(task["n_layers"])
    peak_reset = _reset_peak_rss()
    rss_before = _rss_mib("VmRSS")
    env = gym.make(ENV_IDS[task["geometry"]], n_layers=n_layers, **dict(task["env"]))
    policy = _input_power(task["input"])
    rows: dict[str, list] = {k: [] for k in ("depth", "length", "remelt", "mask", "power",
                                             "theta", "unmelted", "wall_s", "cpu_s")}
    error, failed_s = None, (0.0, 0.0)
    try:
        _, info = env.reset(seed=int(task["seed"]))
        n_seg = int(env.unwrapped.cfg.process.n_controls)
        for _ in range(n_layers):
            mask = np.asarray(info["next_mask"], dtype=bool)
            u = policy(mask).astype(np.float32)
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                _, _, _, _, info = env.step(u)
            except StabilityError as exc:  # the print ends; its finished layers count
                error = str(exc)
                failed_s = (time.perf_counter() - t0, time.process_time() - c0)
                break
            rows["wall_s"].append(time.perf_counter() - t0)
            rows["cpu_s"].append(time.process_time() - c0)
            rows["depth"].append(np.asarray(info["depth"], dtype=float))
            rows["length"].append(np.asarray(info["length"], dtype=float))
            rows["remelt"].append(np.asarray(info.get("remelt_depth", np.full(n_seg, np.nan)),
                                             dtype=float))
            rows["mask"].append(mask)
            rows["power"].append(np.asarray(info["power"], dtype=float))
            rows["theta"].append(float(info["theta"]))
            rows["unmelted"].append(float(info.get("unmelted_fraction", np.nan)))
    finally:
        env.close()
    out: dict[str, Any] = {}
    for k, v in rows.items():
        if k in ("depth", "length", "remelt", "mask", "power"):
            out[k] = np.asarray(v, dtype=bool if k == "mask" else float).reshape(-1, n_seg)
        else:
            out[k] = np.asarray(v, dtype=float)
    peak = _rss_mib("VmHWM") if peak_reset else (
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    out.update(peak_rss_mib=peak, rss_before_mib=rss_before, peak_reset=peak_reset,
               stability_error=error, failed_layer_wall_s=failed_s[0],
               failed_layer_cpu_s=failed_s[1], pid=os.getpid())
    return out


def print_tasks(cfg: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Every print of the ladder, the reference's first (the longest tasks start first)."""
    order = [cfg["reference"]] + [r for r in cfg["rungs"] if r != cfg["reference"]]
    return [{"rung": r, "env": cfg["rungs"][r], "geometry": g, "input": i, "seed": int(s),
             "n_layers": int(cfg["n_layers"])}
            for r in order for g in cfg["geometries"] for i in cfg["inputs"]
            for s in cfg["seeds"]]


def finished_prints(cfg: Mapping[str, Any], run_dir: Path) -> list[dict[str, Any]]:
    """The prints of the ladder already on disk (what an unfinished run has), found by
    their task keys in the run directory's manifest, wherever its task list put them."""
    from agents.sweep import read_result, result_path, task_key

    manifest = run_dir / "prints" / "sweep.json"
    if not manifest.exists():
        return []
    where = {k: i for i, k in enumerate(json.loads(manifest.read_text()).get("task_keys", []))}
    out = []
    for t in print_tasks(cfg):
        i = where.get(task_key(t))
        path = result_path(run_dir / "prints", i) if i is not None else None
        if path is None or not path.exists():
            continue
        try:
            out.append({**t, **read_result(path, task_key(t))})
        except ValueError:
            continue  # truncated or foreign: not finished
    return out


def run_prints(cfg: Mapping[str, Any], run_dir: Path, workers: int, resume: bool,
               backend: str, address: str | None) -> list[dict[str, Any]]:
    from lpbf_env.config import make_config
    from lpbf_env.warmup import warm_kernels

    for name, env in cfg["rungs"].items():  # a plant that refuses its config fails here
        try:
            make_config(n_layers=int(cfg["n_layers"]), **dict(env))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"rung {name!r}: {exc}") from None
    tasks = print_tasks(cfg)
    if resume:
        adopt_finished(run_dir / "prints", tasks)
    envs = [dict(e) for e in cfg["rungs"].values()]
    results = run_sweep(ladder_print, tasks, run_dir / "prints", workers=workers,
                        resume=resume, backend=backend, address=address,
                        initializer=one_numba_thread, warmup=partial(warm_kernels, envs),
                        desc="ladder prints", unit="print")
    return [{**t, **r} for t, r in zip(tasks, results, strict=True)]


def lpv_predictions(model_path: str | Path, prints: list[dict[str, Any]], reference: str
                    ) -> list[dict[str, Any]]:
    """The LPV model of ``model_path`` as a pure predictor of every reference print: each
    layer free-run from x = 0 at the reference's theta under its applied powers (the
    model's own form). Theta is taken, not predicted (stored as nan), and the model
    knows no remelt or unfused powder; ``cpu_s`` is the prediction's own time."""
    from agents.lpv import LPVModel

    model = LPVModel.load(ROOT / model_path if not Path(model_path).is_absolute()
                          else model_path)
    out = []
    for p in prints:
        if p["rung"] != reference:
            continue
        mask = np.asarray(p["mask"], dtype=bool)
        depth = np.zeros_like(np.asarray(p["depth"], float))
        length = np.zeros_like(depth)
        cpu = []
        for k in range(mask.shape[0]):
            c0 = time.process_time()
            x = model.simulate(float(p["theta"][k]), np.asarray(p["power"][k], float), mask[k])
            cpu.append(time.process_time() - c0)
            depth[k] = np.where(mask[k], x[:, 0], 0.0)
            length[k] = np.where(mask[k], x[:, 1], 0.0)
        n = mask.shape[0]
        out.append({**{k: p[k] for k in ("geometry", "input", "seed", "mask", "power")},
                    "depth": depth, "length": length, "remelt": np.full_like(depth, np.nan),
                    "theta": np.full(n, np.nan), "unmelted": np.full(n, np.nan),
                    "cpu_s": np.asarray(cpu), "wall_s": np.asarray(cpu),
                    "peak_rss_mib": float("nan"), "stability_error": None})
    return out


def closed_loop_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """Identify the LPV model on one rung (``n_train`` prints of ``train_layers``) and
    save it to ``model_path``; returns its fit figures."""
    from agents.lpv.identification import generate_dataset
    from agents.lpv.output_error import fit_output_error

    env = {**dict(task["env"]), "n_layers": int(task["train_layers"])}
    data = generate_dataset(int(task["n_train"]), 0, env, processes=1, progress=False)
    model = fit_output_error(data)
    model.save(task["model_path"])
    return {"n_layers_data": int(len(data.theta)),
            "theta_range_K": [float(np.min(data.theta)), float(np.max(data.theta))]}


def run_closed_loop(cfg: Mapping[str, Any], run_dir: Path, workers: int, resume: bool,
                    backend: str, address: str | None) -> dict[str, Any]:
    """The MPC identified on each closed-loop rung, printed on the reference plant."""
    from agents.evaluate import evaluate_agents

    model_dir = run_dir / "models"
    model_dir.mkdir(parents=True, exist_ok=True)
    rungs = list(cfg["closed_loop_rungs"])
    given = dict(cfg.get("closed_loop_models", {}))
    tasks = [{"rung": r, "env": cfg["rungs"][r], "n_train": int(cfg["n_train"]),
              "train_layers": int(cfg["train_layers"]),
              "model_path": str(model_dir / f"{r}.npz")} for r in rungs if r not in given]
    fitted = run_sweep(closed_loop_task, tasks, run_dir / "identification", workers=workers,
                       resume=resume, backend=backend, address=address,
                       initializer=one_numba_thread, desc="identification on rungs",
                       unit="rung") if tasks else []
    fits = {t["rung"]: {**f, "model": t["model_path"]}
            for t, f in zip(tasks, fitted, strict=True)}
    for r, path in given.items():
        from agents.lpv import LPVModel

        m = LPVModel.load(ROOT / path)
        fits[r] = {"model": path, "theta_range_K": list(m.theta_range),
                   "n_layers_data": m.metadata.get("n_layers")}
    agents = {f"mpc@{r}": f"mpc:{fits[r]['model']}" for r in rungs}
    ref_env = dict(cfg["rungs"][cfg["reference"]])
    res = evaluate_agents(agents, geometries=cfg["closed_loop_geometries"],
                          seeds=cfg["seeds"], fidelities={"reference": ref_env},
                          layers=(min(3, cfg["n_layers"]), cfg["n_layers"]),
                          processes=workers, out=run_dir / "closed_loop",
                          backend=backend, address=address, n_layers=cfg["n_layers"])
    return reduce_closed_loop(res["episodes"], rungs, fits, (min(3, cfg["n_layers"]),
                                                             cfg["n_layers"]))


def reduce_closed_loop(episodes: list[dict[str, Any]], rungs: list[str], fits: dict[str, Any],
                       layers: tuple[int, int]) -> dict[str, Any]:
    """Per rung: the mean over seeds of the per-print layer-mean RMS depth error (m) over
    ``layers`` with its bootstrap interval (:mod:`agents.protocol`), the prints the
    plant stopped, and the paired comparison with the rung of the lowest mean
    (``vs_best``, absent on the best one itself)."""
    from agents import protocol

    per_seed, stopped = {}, {}
    for r in rungs:
        eps = sorted((e for e in episodes if e["agent"] == f"mpc@{r}"), key=lambda e: e["seed"])
        per_seed[r] = [protocol.print_scores(np.asarray(e["depth_m"]), np.asarray(e["power_W"]),
                                             e["target_depth_m"], layers)["layer_rms"]
                       if e["n_layers_done"] == e["n_layers_planned"] else float("nan")
                       for e in eps]
        stopped[r] = sum(1 for e in eps if e["n_layers_done"] != e["n_layers_planned"])
    means = {r: float(np.nanmean(v)) if np.isfinite(v).any() else float("inf")
             for r, v in per_seed.items()}
    best = min(means, key=means.get)
    out = {}
    for r in rungs:
        b = protocol.bootstrap_mean(per_seed[r])
        out[r] = {"error": b["mean"], "lo": b["lo"], "hi": b["hi"], "n": b["n"],
                  "per_seed": per_seed[r], "stopped": stopped[r], "layers": list(layers),
                  "identification": fits[r]}
        if r != best:
            out[r]["vs_best"] = {"rung": best, **protocol.paired(per_seed[r], per_seed[best])}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="full")
    ap.add_argument("--stages", default="prints,closed-loop,summary",
                    help="comma list of prints, closed-loop, summary")
    ap.add_argument("--run-dir", default=None, help="default runs/ladder_<preset>")
    ap.add_argument("--out", default=None,
                    help="summary JSON (default lpbf_env/data/ladder.json for the full "
                    "preset, <run-dir>/ladder.json otherwise)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--backend", default="process", choices=("process", "ray"))
    ap.add_argument("--address", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--seeds", default=None, help="override the preset's seeds, e.g. 0,1,2")
    ap.add_argument("--reference", default=None,
                    help="judge against another rung of the preset (summary stage; e.g. "
                    "thermal-packing-dx5 for the thermal plant's own ladder)")
    ap.add_argument("--inputs", default=None,
                    help="override the preset's inputs, e.g. const125,val0")
    ap.add_argument("--ship", action="store_true",
                    help="also write the summary to lpbf_env/data/ladder.json, which "
                    "recommend() reads (refused unless every print of the full preset, on "
                    "at least 3 seeds, is on disk)")
    args = ap.parse_args(argv)
    cfg = dict(PRESETS[args.preset])
    if args.seeds:
        cfg["seeds"] = [int(s) for s in args.seeds.split(",")]
    if args.reference:
        if args.reference not in cfg["rungs"]:
            ap.error(f"--reference {args.reference!r}: not a rung of preset {args.preset!r} "
                     f"({sorted(cfg['rungs'])})")

    if args.inputs:
        cfg["inputs"] = args.inputs.split(",")
        for name in cfg["inputs"]:
            _input_power(name)  # a bad name fails before anything runs
    stages = args.stages.split(",")
    unknown = set(stages) - {"prints", "closed-loop", "summary"}
    if unknown:
        ap.error(f"--stages: unknown {sorted(unknown)}")
    run_dir = Path(args.run_dir or f"runs/ladder_{args.preset}")
    run_dir.mkdir(parents=True, exist_ok=True)
    out = Path(args.out or (run_dir / "ladder.json"))
    prints = closed = None
    if "prints" in stages:
        prints = run_prints(cfg, run_dir, args.workers, args.resume, args.backend, args.address)
    if "closed-loop" in stages:
        closed = run_closed_loop(cfg, run_dir, args.workers, args.resume, args.backend,
                                 args.address)
        with atomic_write(run_dir / "closed_loop.json") as tmp:
            Path(tmp).write_text(dumps(closed))
    if "summary" in stages:
        from lpbf_env import ladder

        if prints is None:  # the summary alone reads what is on disk and runs nothing
            prints = finished_prints(cfg, run_dir)
        if closed is None and (run_dir / "closed_loop.json").exists():
            closed = json.loads((run_dir / "closed_loop.json").read_text())
        have = {p["rung"] for p in prints}
        closed = {r: c for r, c in (closed or {}).items() if r in have} or None
        # the task list keeps the preset's reference first; --reference only changes the
        # judge (the closed loop ran on the preset's reference plant, so it is left out)
        judge = args.reference or cfg["reference"]
        why = (f"chosen with --reference (the preset's is {cfg['reference']})"
               if args.reference else cfg["reference_why"])
        if args.reference:
            closed = None
        planned = len(print_tasks(cfg))
        predicted = {name: lpv_predictions(path, prints, judge)
                     for name, path in cfg["predictors"].items()}
        doc = ladder.build_ladder(prints, judge, predicted=predicted, closed_loop=closed)
        doc.update(created=utc_now(), code_version=code_version(), preset=args.preset,
                   reference_why=why,
                   command="python scripts/ladder.py" + (
                       f" --preset {args.preset}" if args.preset != "full" else "")
                   + (f" --inputs {args.inputs}" if args.inputs else "")
                   + (f" --seeds {args.seeds}" if args.seeds else "")
                   + (f" --reference {args.reference}" if args.reference else ""),
                   n_prints=len(prints), n_prints_planned=planned,
                   partial=len(prints) < planned,
                   config={k: v for k, v in cfg.items() if k != "reference_why"})
        ladder.save_ladder(doc, out)
        if args.ship:
            if (args.preset != "full" or len(cfg["seeds"]) < 3 or len(prints) < planned
                    or args.reference):
                ap.error(f"--ship: the summary has {len(prints)} of {planned} prints of "
                         f"preset {args.preset!r} on {len(cfg['seeds'])} seeds; only a "
                         "finished full preset on at least 3 seeds ships")
            ladder.save_ladder(doc, ladder.DATA_FILE)
        print(ladder.markdown_table(ladder.Ladder.from_dict(doc)))
        print(f"wrote {out}" + (f" and {ladder.DATA_FILE}" if args.ship else "")
              + (f" (partial: {len(prints)} of {planned} prints)" if len(prints) < planned
                 else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
