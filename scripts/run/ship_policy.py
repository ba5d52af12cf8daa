"""Ship a trained policy: its pickle-free files to ``agents/data/rl`` and the reference
actions the tests hold the shipped files to.

    python scripts/run/ship_policy.py runs/rl_recipe/finetune_dx14/sac_residual_s2/final

Reads the run's own SB3 ``model.zip`` (trusted: your own training run), writes
``policy.json``, ``policy.npz``, ``normalization.npz`` and ``hyperparams.yml`` to
``--dest`` (:func:`agents.rl.training.convert_policy`, which records the zip's sha256),
and records the SB3-loaded policy's ``act()`` on 60 inputs (theta across the range,
layer indices, brick and overhang masks) in ``tests/data/rl_shipped_actions.npz``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from agents.rl import RLAgent
    from agents.rl.policy_files import MODEL_FILE, NORM_FILE
    from agents.rl.training import convert_policy
    from lpbf_env.geometry import overhang

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="the run's policy directory (with model.zip)")
    ap.add_argument("--dest", default="agents/data/rl")
    ap.add_argument("--reference", default="tests/data/rl_shipped_actions.npz")
    args = ap.parse_args()
    src = Path(args.src)
    trusted = RLAgent(src, trusted=True)
    rng = np.random.default_rng(0)
    masks = np.concatenate([np.ones((1, 40), bool), overhang().masks])
    rows = {k: [] for k in ("theta", "next_layer", "next_mask", "power", "knots")}
    for k in range(60):
        theta = float(rng.uniform(293.0, 1500.0))
        layer = int(k % 10)
        mask = masks[k % masks.shape[0]]
        trusted.reset()
        u = trusted.act(np.array([theta]), {"next_layer": layer, "next_mask": mask})
        for key, v in (("theta", theta), ("next_layer", layer), ("next_mask", mask),
                       ("power", u), ("knots", trusted.last["knots"])):
            rows[key].append(v)
    convert_policy(src, args.dest)
    meta = {"loader": "stable_baselines3 load + NumPy forward pass (trusted, the run's own "
                      "model.zip)",
            "model_zip_sha256": hashlib.sha256((src / MODEL_FILE).read_bytes()).hexdigest(),
            "normalization_sha256": hashlib.sha256((src / NORM_FILE).read_bytes()).hexdigest(),
            "source": str(src)}
    ref = Path(args.reference)
    ref.parent.mkdir(parents=True, exist_ok=True)
    np.savez(ref, **{k: np.array(v) for k, v in rows.items()},
             metadata=np.array(json.dumps(meta)))
    print(f"shipped {src} to {args.dest}; reference actions in {ref}")


if __name__ == "__main__":
    main()
