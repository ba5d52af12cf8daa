"""The surrogate plant against the thermal plant it stands for, and act() in the loop.

    python scripts/bench/bench_surrogate.py --out runs/bench_surrogate.json
    python scripts/bench/bench_surrogate.py --skip-dx7     # without the 40 s thermal print

Measures, in one run: the wall time of a 10-layer brick at 125 W on the surrogate
(median of ``--repeat`` prints) and on the thermal plant at dx = 14 um and 7 um (one
print each, kernels warmed first), and their ratios; and the median and p95 of every
``act()`` call of the nominal agent, the MPC (fast path) and the shipped RL policy in
closed loop on the surrogate (``--prints`` prints each: the estimator updates and the
residual's base agent included). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def print_time(kwargs: dict) -> float:
    """Wall seconds of one brick (10 layers unless ``kwargs`` say) at 125 W on the plant
    of ``kwargs``."""
    import gymnasium as gym

    import lpbf_env  # noqa: F401

    env = gym.make("LPBF-Brick-v0", **kwargs)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(env.unwrapped.cfg.process.n_layers):
        env.step(np.full(40, 125.0))
    return time.perf_counter() - t0


def act_times(spec: str, prints: int) -> dict:
    """act() wall times (ms) of ``spec`` in closed loop on the surrogate."""
    import gymnasium as gym

    from agents.evaluate import _TimedAgent, make_agent
    from lpbf_env.rollout import run_episode

    times = []
    for s in range(prints):
        env = gym.make("LPBF-Brick-v0", fidelity="surrogate",
                       geometry="brick" if s % 2 == 0 else "overhang")
        timed = _TimedAgent(make_agent(spec, env))
        run_episode(env, timed, seed=s, progress=False)
        times.extend(timed.times)
    t = np.array(times[10:]) * 1e3  # the first print's calls warm the compiled paths
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "n": int(t.size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--prints", type=int, default=20)
    ap.add_argument("--skip-dx7", action="store_true")
    ap.add_argument("--out", default="runs/bench_surrogate.json")
    args = ap.parse_args()
    from lpbf_env.warmup import warm_kernels

    warm_kernels([{}])
    plants = {"surrogate": float(np.median([print_time({"fidelity": "surrogate"})
                                            for _ in range(args.repeat)]))}
    print_time({"dx": 14e-6, "n_layers": 1})  # warm the dx = 14 um plant's first layer
    plants["thermal dx=14um"] = print_time({"dx": 14e-6})
    if not args.skip_dx7:
        plants["thermal dx=7um"] = print_time({})
    acts = {spec: act_times(spec, args.prints) for spec in ("nominal", "mpc", "rl")}
    base = plants["surrogate"]
    print("| plant | 10-layer brick (s) | / surrogate |")
    print("| --- | --- | --- |")
    for name, t in plants.items():
        print(f"| {name} | {t:.4g} | {t / base:.3g} |")
    print("\n| agent (closed loop, surrogate) | act median (ms) | act p95 (ms) |")
    print("| --- | --- | --- |")
    for name, r in acts.items():
        print(f"| {name} | {r['median_ms']:.4f} | {r['p95_ms']:.4f} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"print_s": plants, "act": acts,
                               "ratios_to_surrogate": {k: v / base for k, v in plants.items()}},
                              indent=1) + "\n")


if __name__ == "__main__":
    main()
