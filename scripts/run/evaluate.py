"""Judge any set of agents on the same geometries, seeds and plants.

    python scripts/run/evaluate.py --agents mpc,open-loop:125,rl --geometries brick,overhang \
        --seeds 0-4 --processes 2 --out runs/eval
    python scripts/run/evaluate.py --agents rl --fidelities thermal:14e-6 --out runs/eval_dx14
    python scripts/run/evaluate.py --learning-curve runs/rl/sac_s0,runs/rl/sac_s1,runs/rl/sac_s2 \
        --out runs/eval

Agent specs (``agents.evaluate.make_agent``), optionally as ``label=spec``:
``mpc[:model.npz]`` (the default fast path),
``mpc-cvxpy[:model.npz]``, ``open-loop[:W]``, ``rl[:policy dir]`` (default: the
shipped policy). Plants: ``--fidelities fidelity:dx,...``; by default the default
plant (thermal, dx = 7 um) and, where this version has it, the thermo-fluid one.

Writes to ``--out``: ``evaluation.json`` (every print and the summary),
``table.md`` (RMS depth error over ``--layers``, default 3-10 cut to ``--n-layers``,
mean +- std over seeds, bound
violations, energy per layer, act time median and p95), ``rl_layer_averages_<geometry>.png``
(one per geometry, default plant) and, with ``--learning-curve``,
``rl_learning_curve.png`` (evaluation RMS depth error against environment steps
for each training run, with the MPC and open loop on the same seeds and plant as
horizontal lines). ``--figures DIR`` writes the figures there as well. Finished
prints are kept in ``--out/episodes`` and reused; the prints still to run go through
the sweep runner (``agents.sweep``, ``--backend process|ray``, ``--address``), so an
interrupted run resumes from its last finished print. The cache keys every print on
the agent's files (model, policy directory), the plant settings and seed, and the
sources of ``lpbf_env`` and ``agents``: a changed file runs the print again.

Every argument is checked before the first print (a bad one exits with status 2 and a
message naming it): agent specs and their files, seeds, geometries, plants, the layer
window against ``--n-layers``, ``--processes``, ``--address`` (Ray only) and the
training runs of ``--learning-curve``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from agents.evaluate import (
    DEFAULT_FIDELITIES,
    MISMATCHES,
    evaluate_agents,
    markdown_comparisons,
    markdown_table,
    plot_agent_layer_averages,
    plot_comparisons,
    plot_learning_curve,
)
from agents.model_agent import DEFAULT_MODEL_PATH
from lpbf_env.config import FIDELITIES

LABELS = {"mpc": "LPV-MPC", "mpc-fast": "LPV-MPC", "mpc-daqp": "LPV-MPC (DAQP)",
          "mpc-cvxpy": "LPV-MPC (CVXPY)", "mpc-paper": "LPV-MPC, paper (no estimator)",
          "nominal": "nominal", "rl": "RL (shipped)"}


PRESETS: dict[str, list[dict]] = {
    "controllers": [
        {"name": "nominal plant",
         "agents": {"open loop 125 W": "open-loop:125", "nominal": "nominal",
                    "LPV-MPC, paper (no estimator)": "mpc-paper", "LPV-MPC": "mpc",
                    "RL (shipped)": "rl"},
         "geometries": ["brick", "overhang"], "seeds": list(range(10)),
         "fidelities": DEFAULT_FIDELITIES},
        {"name": "mismatch",
         "agents": {"nominal": "nominal", "LPV-MPC, paper (no estimator)": "mpc-paper",
                    "LPV-MPC": "mpc"},
         "geometries": ["brick"], "seeds": list(range(10)),
         "fidelities": {**DEFAULT_FIDELITIES,
                        **{k: {**DEFAULT_FIDELITIES["thermal dx=7um"], **v}
                           for k, v in MISMATCHES.items()}}},
    ],
}
"""Named evaluations (``--preset``): ``controllers`` is the controller study of
docs/control.md: open loop, nominal, the paper's MPC, the default MPC and the shipped
RL policy on 10 paired seeds, brick and overhang, on the default plant; then the model-based agents
on the brick under each mismatch (the nominal-plant prints are shared, cached)."""


def label_of(spec: str) -> str:
    name, _, arg = spec.partition(":")
    if name == "open-loop":
        return f"open loop {float(arg or 125):g} W"
    if name == "rl" and arg:
        return f"RL ({Path(arg).parent.name or arg}/{Path(arg).name})"
    return LABELS.get(name, spec) + (f" ({Path(arg).name})" if arg and name != "rl" else "")


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` or ``"0,3,7"`` (or a mix) as a list of distinct seeds >= 0."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if b else int(a)
        except ValueError:
            raise ValueError(f"--seeds {text!r}: {part!r} is not a seed or a range a-b") from None
        if lo < 0 or hi < lo:
            raise ValueError(f"--seeds {text!r}: {part!r} is not a range of seeds >= 0 "
                             "(first <= last)")
        out.extend(range(lo, hi + 1))
    if len(set(out)) != len(out):
        raise ValueError(f"--seeds {text!r} names a seed twice")
    return out


def parse_layers(text: str, n_layers: int) -> tuple[int, int]:
    """The scored window ``"a-b"`` (1-based, inclusive), cut to ``n_layers``."""
    a, _, b = text.partition("-")
    try:
        lo, hi = int(a), int(b or a)
    except ValueError:
        raise ValueError(f"--layers {text!r} must be a-b, e.g. 3-10") from None
    if not 1 <= lo <= hi:
        raise ValueError(f"--layers {text!r}: need 1 <= first <= last")
    if lo > n_layers:
        raise ValueError(f"--n-layers {n_layers} leaves no layer of the scored window "
                         f"{lo}-{hi} (--layers); print more layers or pass e.g. "
                         f"--layers 1-{n_layers}")
    return lo, min(hi, n_layers)


def parse_fidelities(text: str | None) -> dict[str, dict]:
    if not text:
        fids = {"thermal dx=7um": {"fidelity": "thermal", "dx": 7e-6}}
        if "thermofluid" in FIDELITIES:
            fids["thermofluid dx=7um"] = {"fidelity": "thermofluid", "dx": 7e-6,
                                          "powder": "rainfall"}
        return fids
    out = {}
    for item in text.split(","):
        fid, _, dx = item.partition(":")
        if fid not in FIDELITIES:
            raise ValueError(f"--fidelities {text!r}: unknown fidelity {fid!r}; choose from "
                             f"{sorted(FIDELITIES)}")
        try:
            dx = float(dx) if dx else 7e-6
        except ValueError:
            raise ValueError(f"--fidelities {text!r}: dx {dx!r} is not a number (m)") from None
        if not (np.isfinite(dx) and 0.0 < dx < 1e-3):
            raise ValueError(f"--fidelities {text!r}: dx={dx} m must lie in (0, 1e-3)")
        out[f"{fid} dx={dx * 1e6:g}um"] = {"fidelity": fid, "dx": dx}
        if fid == "thermofluid":  # it melts real grains
            out[f"{fid} dx={dx * 1e6:g}um"]["powder"] = "rainfall"
    return out


def learning_curve(runs: list[str], out: Path, processes: int) -> Path:
    """The curve of the training runs, with the MPC and open loop printed on the same
    evaluation seeds and plant as the runs' evaluation callback."""
    meta = json.loads(str(np.load(Path(runs[0]) / "evaluations.npz")["metadata"]))
    with np.load(Path(runs[0]) / "evaluations.npz") as z:
        seeds = z["eval_seeds"].tolist()
    kw = {k: v for k, v in meta["eval_env_kwargs"].items()}
    fid = f"{kw.get('fidelity', 'thermal')} dx={kw.get('dx', 7e-6) * 1e6:g}um"
    layers = tuple(meta.get("layers", (3, 10)))
    # the training plant (often dx = 14 um) has no model of its own: the shipped one,
    # named, is a recorded mismatch (agents.lpv.shipped)
    res = evaluate_agents({"LPV-MPC (shipped model)": f"mpc:{DEFAULT_MODEL_PATH}",
                           "open loop 125 W": "open-loop:125"},
                          seeds=seeds, fidelities={fid: kw}, layers=layers,
                          processes=processes, out=out / "learning_curve_baselines")
    base = {f"{r['agent']} ({fid}, same seeds)": r["rms_mean_m"] for r in res["summary"]}
    return plot_learning_curve(runs, out / "rl_learning_curve.png", base)


def check_arguments(args: argparse.Namespace) -> dict:
    """Every argument of the command line checked, before any print: ``ValueError`` or
    ``FileNotFoundError`` naming the argument. Returns the parsed agents, plants,
    geometries, seeds and layer window."""
    from agents.evaluate import agent_files
    from lpbf_env import ENV_IDS

    if args.n_layers < 1:
        raise ValueError(f"--n-layers {args.n_layers} must be at least 1")
    if args.processes < 1:
        raise ValueError(f"--processes {args.processes} must be at least 1")
    if args.address is not None and args.backend != "ray":
        raise ValueError("--address is for --backend ray")
    plan: dict = {"layers": parse_layers(args.layers, args.n_layers)}
    if args.agents:
        agents: dict[str, str] = {}
        for item in args.agents.split(","):
            label, spec = item.split("=", 1) if "=" in item else (None, item)
            if not spec:
                raise ValueError(f"--agents {args.agents!r}: an empty agent spec")
            agent_files(spec)  # an unknown spec or a missing model/policy fails here
            label = label if label is not None else label_of(spec)
            if not label.strip() or label in agents:
                raise ValueError(f"--agents: label {label!r} is empty or used twice")
            agents[label] = spec
        geoms = args.geometries.split(",")
        bad = [g for g in geoms if g not in ENV_IDS]
        if bad or len(set(geoms)) != len(geoms):
            raise ValueError(f"--geometries {args.geometries!r}: choose distinct ones from "
                             f"{sorted(ENV_IDS)}")
        plan.update(agents=agents, geoms=geoms, seeds=parse_seeds(args.seeds),
                    fids=parse_fidelities(args.fidelities))
    if args.learning_curve:
        for run in args.learning_curve.split(","):
            if not (Path(run) / "evaluations.npz").is_file():
                raise FileNotFoundError(f"--learning-curve: {run}/evaluations.npz not found")
    if not args.agents and not args.learning_curve and not getattr(args, "preset", None):
        raise ValueError("nothing to do: pass --agents and/or --learning-curve")
    return plan


def write_results(res: dict, out: Path, name: str = "") -> list[Path]:
    """``evaluation.json``, ``table.md`` (summary, floors, paired comparisons) and the
    figures of one evaluation in ``out`` (``name`` prefixes the files)."""
    layers = tuple(res["layers"])
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{name}_" if name else ""
    (out / f"{stem}evaluation.json").write_text(json.dumps(res, indent=1))
    text = (markdown_table(res["summary"], layers) + "\n"
            + markdown_comparisons(res["comparisons"], res["floors"]))
    (out / f"{stem}table.md").write_text(text)
    print(text)
    figures = []
    default = res["summary"][0]["fidelity"]
    for g in dict.fromkeys(r["geometry"] for r in res["summary"]):
        figures.append(plot_agent_layer_averages(res["summary"], g, default,
                                                 out / f"{stem}layer_averages_{g}.png"))
    for kind in ("agents", "plants"):
        if any(c["kind"] == kind for c in res["comparisons"]):
            figures.append(plot_comparisons(res["comparisons"],
                                            out / f"{stem}paired_{kind}.png", kind=kind))
    return figures


def rescore(path: Path, out: Path, name: str = "") -> list[Path]:
    """Tables and figures of a written ``evaluation.json``, scored again with this
    version's protocol (its prints are kept in the file): no print runs."""
    from agents.evaluate import score

    res = json.loads(Path(path).read_text())
    res.update(score(res["episodes"], tuple(res["layers"])))
    return write_results(res, out, name)


def run_preset(name: str, args: argparse.Namespace, out: Path) -> list[Path]:
    figures = []
    for part in PRESETS[name]:
        print(f"\n== {name}: {part['name']} ==", flush=True)
        res = evaluate_agents(part["agents"], geometries=part["geometries"],
                              seeds=part["seeds"], fidelities=part["fidelities"],
                              processes=args.processes, out=out, backend=args.backend,
                              address=args.address, layers=(3, 10), n_layers=10)
        figures += write_results(res, out, part["name"].replace(" ", "_"))
    return figures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rescore", default=None, metavar="EVALUATION_JSON",
                    help="write the tables and figures of an evaluation.json again, scored "
                         "with this version's protocol (no print runs)")
    ap.add_argument("--preset", choices=sorted(PRESETS), default=None,
                    help="a named evaluation (overrides --agents, --geometries, --seeds, "
                         "--fidelities): " + ", ".join(sorted(PRESETS)))
    ap.add_argument("--agents", default="mpc,open-loop:125,rl", help="comma-separated specs")
    ap.add_argument("--geometries", default="brick,overhang")
    ap.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,7")
    ap.add_argument("--fidelities", default=None, help="fidelity:dx,... (default plant(s))")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--layers", default="3-10",
                    help="scored window a-b (1-based), cut to --n-layers (default 3-10)")
    ap.add_argument("--processes", type=int, default=1,
                    help="workers: spawn processes, or CPUs of a local Ray instance")
    ap.add_argument("--backend", choices=("process", "ray"), default="process")
    ap.add_argument("--address", default=None, help="Ray cluster to join (backend ray)")
    ap.add_argument("--learning-curve", default=None, help="comma-separated training run dirs")
    ap.add_argument("--figures", default=None, help="also copy the figures to this directory")
    ap.add_argument("--out", default="runs/eval")
    args = ap.parse_args()
    if args.rescore:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = Path(args.rescore).stem.removesuffix("evaluation").rstrip("_")
        figures = rescore(Path(args.rescore), out, stem)
        print("written:", ", ".join(str(f) for f in figures))
        return
    if args.preset:
        args.agents = None
    try:
        plan = check_arguments(args) if not args.preset else {}
    except (ValueError, FileNotFoundError) as exc:
        ap.error(str(exc))  # exits with status 2 before anything is printed
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures: list[Path] = []
    if args.preset:
        figures += run_preset(args.preset, args, out)
    if args.agents:
        agents, fids, geoms, layers = plan["agents"], plan["fids"], plan["geoms"], plan["layers"]
        res = evaluate_agents(agents, geometries=geoms, seeds=plan["seeds"],
                              fidelities=fids, processes=args.processes, out=out,
                              backend=args.backend, address=args.address, layers=layers,
                              n_layers=args.n_layers)
        figures += write_results(res, out)
    if args.learning_curve:
        figures.append(learning_curve(args.learning_curve.split(","), out, args.processes))
    if args.figures:
        Path(args.figures).mkdir(parents=True, exist_ok=True)
        for f in figures:
            shutil.copyfile(f, Path(args.figures) / f.name)
    print("written:", ", ".join(str(f) for f in figures), f"and {out}/evaluation.json")


if __name__ == "__main__":
    main()
