"""Hash the reference prints: the check that a refactor left the plant's results unchanged.

Each reference print runs through ``gym.make`` at 125 W with seed 0 and is reduced
to one SHA-256 over every layer's per-segment depth, length and peak temperature
(both melt pool measures), theta, and the plant's final enthalpy and particle
positions. Same hash before and after a change: bit-identical results. Each hash is
compared with the one recorded for the fidelity's current plant version
(:data:`lpbf_env.versions.REFERENCE_HASHES`): a change that alters one must bump
that version.

    python scripts/bench/reference_hashes.py [--out runs/reference_hashes.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json

import gymnasium as gym
import numpy as np

import lpbf_env  # noqa: F401  (registers the envs)

REFERENCES = {
    "thermal dx=7um packing brick 3 layers": dict(dx=7e-6, n_layers=3),
    "thermal dx=14um packing brick 3 layers": dict(dx=14e-6, n_layers=3),
    "thermal dx=14um rainfall brick 3 layers": dict(dx=14e-6, n_layers=3, powder="rainfall"),
    "thermal dx=10um packing overhang 3 layers": dict(dx=10e-6, n_layers=3,
                                                      geometry="overhang"),
    "thermofluid dx=10um rainfall brick 2 layers": dict(dx=10e-6, n_layers=2,
                                                        fidelity="thermofluid",
                                                        powder="rainfall"),
}


def reference_hash(kwargs: dict, power: float = 125.0, seed: int = 0) -> str:
    """SHA-256 (hex) of one print's measured results and final plant state."""
    env = gym.make("LPBF-Brick-v0", **kwargs)
    h = hashlib.sha256()
    obs, _ = env.reset(seed=seed)
    h.update(np.asarray(obs, np.float64).tobytes())
    done = False
    while not done:
        obs, _, done, _, info = env.step(np.full(env.action_space.shape, power))
        for key in ("depth_liquidus", "length_liquidus", "depth_box", "length_box",
                    "peak_temperature"):
            h.update(np.asarray(info[key], np.float64).tobytes())
        h.update(np.float64(info["theta"]).tobytes())
        h.update(np.asarray(obs, np.float64).tobytes())
    parts = env.unwrapped.plant.particles
    for name in ("H", "x", "z"):
        if hasattr(parts, name):
            h.update(np.ascontiguousarray(getattr(parts, name), np.float64).tobytes())
    env.close()
    return h.hexdigest()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="write the hashes to this JSON file")
    ap.add_argument("--only", default="", help="comma-separated substrings of reference names")
    args = ap.parse_args()
    wanted = [s for s in args.only.split(",") if s]
    from lpbf_env.versions import PLANT_VERSIONS, REFERENCE_HASHES

    hashes = {}
    for name, kwargs in REFERENCES.items():
        if wanted and not any(w in name for w in wanted):
            continue
        hashes[name] = reference_hash(kwargs)
        version = PLANT_VERSIONS[kwargs.get("fidelity", "thermal")]
        recorded = REFERENCE_HASHES.get(version, {}).get(name)
        verdict = ("matches " + version if recorded == hashes[name][:16] else
                   f"DIFFERS from {version}'s {recorded}: bump the plant version "
                   "(lpbf_env/versions.py)" if recorded else f"not recorded for {version}")
        print(f"{hashes[name][:16]}  {name}  ({verdict})", flush=True)
    if args.out:
        from lpbf_env.io import atomic_write

        with atomic_write(args.out) as tmp, open(tmp, "w") as fh:
            fh.write(json.dumps(hashes, indent=2) + "\n")


if __name__ == "__main__":
    main()
