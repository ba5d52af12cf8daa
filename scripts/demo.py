"""The main job on its default scene: a 10-layer print of the brick, with figures.

    python scripts/demo.py --out runs

Writes to ``--out``: ``open_loop_125W_timeseries.png`` (power, depth with the
30 um reference, length and melt pool temperature over all layers, last layer
zoomed), ``layer_averages.png`` (layer averages of depth, length, end-of-scan
surface temperature and power), ``open_loop_125W.npz`` (all traces) and
``summary.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym

import lpbf_env  # noqa: F401  (registers the envs)
from agents.open_loop import OpenLoopAgent
from lpbf_env.plots import plot_layer_averages, plot_time_series
from lpbf_env.rollout import run_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="runs")
    ap.add_argument("--geometry", default="brick", choices=["brick", "overhang"])
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env_id = "LPBF-Brick-v0" if args.geometry == "brick" else "LPBF-Overhang-v0"
    env = gym.make(env_id, dx=args.dx, n_layers=args.n_layers, max_episode_steps=args.n_layers)
    target = env.unwrapped.cfg.process.target_depth

    rec = run_episode(env, OpenLoopAgent(125.0), seed=args.seed, label="open loop 125 W")
    rec.save(out / "open_loop_125W.npz")
    plot_time_series(rec, out / "open_loop_125W_timeseries.png", target)
    plot_layer_averages([rec], out / "layer_averages.png", target)
    summary = rec.summary()
    (out / "summary.json").write_text(json.dumps([summary], indent=1))
    print(f"{'layer':>5} {'theta K':>8} {'depth um':>9} {'length um':>10} {'surf T K':>9}")
    for i in range(rec.n_layers):
        print(f"{i + 1:5d} {summary['theta_K'][i]:8.0f} {summary['mean_depth_m'][i] * 1e6:9.1f} "
              f"{summary['mean_length_m'][i] * 1e6:10.1f} "
              f"{summary['surface_end_of_scan_K'][i]:9.0f}")
    print(f"plant wall time {summary['wall_s']:.1f} s; figures in {out}/")


if __name__ == "__main__":
    main()
