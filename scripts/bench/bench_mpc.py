"""Per-layer times of the LPV-MPC's three solver paths and how closely they agree.

Runs the same closed loop (theta sweeping the model's range, brick and
overhang-like masks, each layer's depth fed back from the model plus a bias and
noise, so that the bias filter updates as in a print) through
``LPVMPCAgent(solver=...)`` for ``fast`` (the compiled plan), ``daqp`` (the condensed
QP through DAQP) and ``cvxpy`` (CVXPY + OSQP). Reports per path the median, 95th
percentile and maximum of the whole ``act`` call (what the loop pays) and of the
solve (``last["solve_time_s"]``), the QP-only time of the condensed problem by the
Numba solver and by DAQP on the same problems (``qp_only``), and the largest
relative difference of each path's plans from the ``cvxpy`` ones.

    python scripts/bench/bench_mpc.py --out runs/bench_mpc.json
    python scripts/bench/bench_mpc.py --model agents/data/lpv_thermal_dx7.npz --n 500
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.lpv import LPVModel, synthetic_model
from agents.mpc import DEFAULT_MODEL_PATH, LPVMPCAgent
from lpbf_env.io import code_version, utc_now

N = 40
TARGETS_MS = {"cvxpy": 2.0, "fast": 0.05}
"""Median ``act`` targets in the closed loop, ms (the default path, ``fast``; the
CVXPY path)."""
PATHS = ("fast", "daqp", "cvxpy")


def problem_sequence(model: LPVModel, n: int, seed: int) -> list[tuple[float, np.ndarray]]:
    """``n`` (theta, mask) pairs: theta sweeps the identified range back and forth with
    some noise (as it drifts from layer to layer), half the masks are brick-like
    (all on), half are overhang-like (the laser on over a contiguous window), drawn
    from a pool of eight windows as a part has few distinct layers (the CVXPY path
    compiles one problem per distinct mask, the first use is a warm-up)."""
    rng = np.random.default_rng(seed)
    windows = [(int(rng.integers(0, N // 3)), int(rng.integers(2 * N // 3, N + 1)))
               for _ in range(8)]
    lo, hi = model.theta_range
    span = max(hi - lo, 1.0)
    out = []
    for k in range(n):
        theta = lo + span * (0.5 + 0.45 * np.sin(2 * np.pi * k / 50.0)) + rng.normal(0, 0.02 * span)
        mask = np.ones(N, dtype=bool)
        if k % 2:
            a, b = windows[(k // 2) % len(windows)]
            mask[:a] = False
            mask[b:] = False
        out.append((float(theta), mask))
    return out


def _stats(seconds: list[float]) -> dict[str, float]:
    t = np.asarray(seconds) * 1e3
    return {
        "median_ms": float(np.median(t)),
        "p95_ms": float(np.percentile(t, 95)),
        "max_ms": float(np.max(t)),
        "mean_ms": float(np.mean(t)),
        "min_ms": float(np.min(t)),
    }


def run_path(
    model: LPVModel, solver: str, problems: list[tuple[float, np.ndarray]], warmup: int
) -> dict[str, Any]:
    """Time one solver over ``problems`` after ``warmup`` untimed solves, in a closed
    loop: the depth the agent sees after each layer is the model's under its plan plus a
    bias of 0.3 um per segment and 0.5 um of white noise (seeded, the same for every
    path)."""
    t0 = time.perf_counter()
    agent = LPVMPCAgent(model, solver=solver)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 0.5e-6, (len(problems) + warmup, N))

    def loop(seq, timed):
        plans, act_s, info = [], [], None
        for k, (theta, mask) in enumerate(seq):
            info = dict(info or {}, next_mask=mask)
            t = time.perf_counter()
            u = agent.act(np.array([theta]), info)
            if timed:
                act_s.append(time.perf_counter() - t)
                plans.append(u)
            A, B, c, _ = model.at(theta)
            d = model.simulate(theta, u, mask)[:, 0] + 0.3e-6 / (1 - A[0, 0]) + noise[k]
            info = {"depth": d, "power": u, "theta": theta}
        return plans, act_s

    loop(problems[:warmup], False)
    agent.reset()
    plans, act_s = loop(problems, True)
    solve_s = [rec["solve_time_s"] for rec in agent.history]
    statuses: dict[str, int] = {}
    for rec in agent.history:
        statuses[rec["status"]] = statuses.get(rec["status"], 0) + 1
    iters = [rec["iterations"] for rec in agent.history if rec["iterations"] is not None]
    return {
        "build_s": build_s,
        "solve": _stats(solve_s),
        "act": _stats(act_s),
        "statuses": statuses,
        "fallbacks": sum(rec["fallback"] is not None for rec in agent.history),
        "clamped": sum(bool(rec["clamped"]) for rec in agent.history),
        "iterations_mean": float(np.mean(iters)) if iters else None,
        "plans": plans,
    }


def qp_only(model: LPVModel, problems: list[tuple[float, np.ndarray]]) -> dict[str, Any]:
    """The condensed QP alone, by the Numba solver and by DAQP, on the same problems
    (built once, untimed; each solved from a cold start)."""
    import daqp

    from agents.mpc.qp import _box_qp, condensed

    agent = LPVMPCAgent(model, solver="fast", estimator="off")
    t_numba, t_daqp, diff = [], [], []
    for theta, mask in problems:
        A, B, c, _ = model.at(theta)
        As, bv, cv, lo, hi, dinv = agent._scaled(A, B, c, mask)
        H, f, _ = condensed(As, bv, cv, dinv, 1.0, 0.05, N, mask)
        free = lo < hi
        Hf = np.ascontiguousarray(H[np.ix_(free, free)])
        ff = np.ascontiguousarray(f[free] + H[np.ix_(free, ~free)] @ lo[~free])
        lof, hif = np.ascontiguousarray(lo[free]), np.ascontiguousarray(hi[free])
        Az, sense = np.zeros((0, int(free.sum()))), np.zeros(int(free.sum()), dtype=np.int32)
        x0 = np.zeros(N)
        t = time.perf_counter()
        v, _, _ = _box_qp(H, f, lo, hi, x0, 100, 1e-10)
        t_numba.append(time.perf_counter() - t)
        t = time.perf_counter()
        x, _, _, _ = daqp.solve(Hf, ff, Az, hif, lof, sense)
        t_daqp.append(time.perf_counter() - t)
        diff.append(float(np.max(np.abs(v[free] - x))))
    return {"numba": _stats(t_numba), "daqp": _stats(t_daqp),
            "max_abs_diff_scaled": float(np.max(diff))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=None,
                    help=f"LPV model .npz (default: {DEFAULT_MODEL_PATH} if present, "
                    "else the synthetic model)")
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic model")
    ap.add_argument("--n", type=int, default=200, help="number of timed solves per path")
    ap.add_argument("--warmup", type=int, default=16, help="untimed solves first (one per mask)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_mpc.json"))
    args = ap.parse_args(argv)

    if args.synthetic:
        model, source = synthetic_model(), "synthetic"
    elif args.model is not None:
        model, source = LPVModel.load(args.model), str(args.model)
    elif DEFAULT_MODEL_PATH.exists():
        model, source = LPVModel.load(DEFAULT_MODEL_PATH), str(DEFAULT_MODEL_PATH)
    else:
        model, source = synthetic_model(), "synthetic"

    problems = problem_sequence(model, args.n, args.seed)
    results = {s: run_path(model, s, problems, args.warmup) for s in PATHS}
    qp = qp_only(model, problems)
    agreement = {}
    for name in PATHS:
        rel = np.array([np.linalg.norm(uc - uf) / max(np.linalg.norm(uc), 1e-300)
                        for uc, uf in zip(results["cvxpy"]["plans"], results[name]["plans"],
                                          strict=True)])
        agreement[name] = {"max_rel_diff": float(np.max(rel)),
                           "median_rel_diff": float(np.median(rel))}
    for r in results.values():
        del r["plans"]

    import cvxpy
    import numba
    import osqp

    report = {
        "date": utc_now(),
        "code_version": code_version(),
        "model": {"source": source, "n_points": model.n_points,
                  "theta_range_K": list(model.theta_range)},
        "n_solves": args.n,
        "warmup": args.warmup,
        "seed": args.seed,
        "machine": {
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "numpy": np.__version__,
            "cvxpy": cvxpy.__version__,
            "osqp": osqp.__version__,
            "numba": numba.__version__,
            "daqp": importlib.metadata.version("daqp"),
        },
        "paths": results,
        "qp_only": qp,
        "agreement_with_cvxpy": agreement,
        "agreement_tolerance": 1e-4,
        "targets_act_median_ms": TARGETS_MS,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))

    print(f"model: {source}, {args.n} closed-loop layers per path after {args.warmup} "
          "warm-up layers")
    head = f"{'path':<6} {'what':<6} {'median':>10} {'p95':>10} {'max':>10}   target(median)"
    print(head)
    print("-" * len(head))
    for name, r in results.items():
        for what in ("act", "solve"):
            st = r[what]
            tgt = ok = ""
            if what == "act" and name in TARGETS_MS:
                tgt = f"<= {TARGETS_MS[name]:g} ms"
                ok = " ok" if st["median_ms"] <= TARGETS_MS[name] else " MISSED"
            print(f"{name:<6} {what:<6} {st['median_ms']:>8.3f}ms {st['p95_ms']:>8.3f}ms "
                  f"{st['max_ms']:>8.3f}ms   {tgt}{ok}")
    for name in ("numba", "daqp"):
        st = qp[name]
        print(f"QP only, {name:<5}: median {st['median_ms']:.4f} ms, p95 {st['p95_ms']:.4f} ms")
    print(f"QP only: max |v_numba - v_daqp| = {qp['max_abs_diff_scaled']:.1e} (scaled)")
    ratio = results["daqp"]["act"]["median_ms"] / results["fast"]["act"]["median_ms"]
    print(f"act() in the loop: daqp / fast = {ratio:.2f} (the default is the faster one)")
    for name, r in results.items():
        print(f"{name}: statuses {r['statuses']}, fallbacks {r['fallbacks']}, "
              f"clamped {r['clamped']}, mean iterations {r['iterations_mean']}")
    for name, a in agreement.items():
        print(f"agreement with cvxpy: {name}: max rel diff {a['max_rel_diff']:.2e} "
              f"(median {a['median_rel_diff']:.2e}, tolerance 1e-4)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
