"""Fit the surrogate plant (``fidelity="surrogate"``) to prints of the thermal plant.

    python scripts/run/fit_surrogate.py                     # the shipped surrogate
    python scripts/run/fit_surrogate.py --out runs/sur.npz  # elsewhere

Prints (resumable, ``--data-dir``; identification excitation, 10 layers, dx = 7 um):
6 + 6 reference prints (brick, overhang) to fit the noise and the theta transition,
2 + 2 separate ones to validate it, and 2 each at absorptivity 0.24 and 0.30 and at
layer thickness 20 and 30 um for its scaling with them (:mod:`agents.lpv.surrogate_fit`).
Writes the surrogate (with its validation inside), ``docs/figures/surrogate_validation.json``
and ``.png``: per layer, the surrogate's noise-free error against the plant on the
validation prints beside the plant's own seed-to-seed scatter.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

SETS = {  # name: (root seed, env kwargs beyond dx and n_layers, prints)
    "train_brick": (11, {}, 6),
    "train_overhang": (12, {"geometry": "overhang"}, 6),
    "val_brick": (13, {}, 2),
    "val_overhang": (14, {"geometry": "overhang"}, 2),
    "abs024": (15, {"absorptivity": 0.24}, 2),
    "abs030": (16, {"absorptivity": 0.30}, 2),
    "lt20": (17, {"layer_thickness": 20e-6}, 2),
    "lt30": (18, {"layer_thickness": 30e-6}, 2),
}
REFERENCE = ("train_brick", "train_overhang")
VALIDATION = ("val_brick", "val_overhang")


def main() -> None:
    from agents.lpv.identification import IdentificationData, generate_dataset
    from agents.lpv.model import LPVModel
    from agents.lpv.surrogate_fit import fit_surrogate, validate
    from lpbf_env.config import LaserConfig, ProcessConfig
    from lpbf_env.io import dumps, utc_now
    from lpbf_env.surrogate import DEFAULT_SURROGATE
    from lpbf_env.versions import plant_version

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--model", default="agents/data/lpv_thermal_dx7.npz",
                    help="the plant's identified LPV model")
    ap.add_argument("--data-dir", default="runs/surrogate_data")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", default=str(DEFAULT_SURROGATE))
    ap.add_argument("--figures", default="docs/figures")
    args = ap.parse_args()

    model = LPVModel.load(args.model)
    meta = model.metadata
    if abs(float(meta.get("dx", args.dx)) - args.dx) > 1e-12:
        raise SystemExit(f"--model {args.model} is for dx={meta.get('dx')}, not --dx {args.dx}")
    a_ref, t_ref = LaserConfig().absorptivity, ProcessConfig().layer_thickness
    data: dict[str, IdentificationData] = {}
    sets = {}
    for name, (seed, extra, n) in SETS.items():
        kw = {"dx": args.dx, "n_layers": args.n_layers, **extra}
        h5 = Path(args.data_dir) / f"{name}.h5"
        if h5.is_file():
            d = IdentificationData.load(h5)
        else:
            d = generate_dataset(n, seed, kw, processes=args.processes,
                                 run_dir=Path(args.data_dir) / name, resume=True)
            d.save(h5)
        data[name] = d
        sets[name] = (d, float(extra.get("absorptivity", a_ref)),
                      float(extra.get("layer_thickness", t_ref)))
    stands_for = {"fidelity": meta.get("fidelity", "thermal"), "dx": args.dx,
                  "melt_pool_measure": meta.get("melt_pool_measure", "liquidus"),
                  "plant_version": plant_version(meta.get("fidelity", "thermal")),
                  "layer_thickness": t_ref, "absorptivity": a_ref,
                  "n_controls": int(data[REFERENCE[0]].n_controls),
                  "n_layers": int(args.n_layers)}
    fit_sets = {k: v for k, v in sets.items() if k not in VALIDATION}
    sur, report = fit_surrogate(
        model, fit_sets, REFERENCE, stands_for,
        metadata={"lpv_model": args.model, "sets": {k: {"seed": s, "env_kwargs": e,
                                                         "prints": n}
                                                     for k, (s, e, n) in SETS.items()},
                  "reference_sets": list(REFERENCE), "validation_sets": list(VALIDATION),
                  "date": utc_now(), "command": "python scripts/run/fit_surrogate.py"})
    val = {name: validate(sur, data[name]) for name in VALIDATION}
    # the scaled sets, scored with their own conditions (they were fitted on: in-sample)
    for name in ("abs024", "abs030", "lt20", "lt30"):
        _, a, t = sets[name]
        val[name + " (fitted)"] = validate(sur, data[name], a / a_ref, t - t_ref)
    sur = dataclasses.replace(sur, validation=val)
    sur.save(args.out)
    out = {"surrogate": args.out, "fit": report, "validation": val}
    fig_dir = Path(args.figures)
    fig_dir.mkdir(parents=True, exist_ok=True)
    (fig_dir / "surrogate_validation.json").write_text(dumps(out) + "\n")
    _plot(val, fig_dir / "surrogate_validation.png")
    n = report["noise"]
    print(f"noise: segment {n['segment_std'] * 1e6:.2f} um (AR {n['segment_ar']:+.2f}), "
          f"layer {n['layer_std'] * 1e6:.2f} um, print {n['seed_std'] * 1e6:.2f} um; "
          f"model bias {sur.depth_offset * 1e6:+.2f} um; thickness gain "
          f"{sur.thickness_gain:+.3f} m/m; theta residual {sur.theta_std:.1f} K")
    print(json.dumps(report["sets"], indent=1))
    for name, v in val.items():
        print(f"{name}: layer-mean depth RMS (um) "
              + " ".join(f"{x * 1e6:.2f}" for x in v["layer_mean_depth_rms_m"])
              + "; theta RMS (K) " + " ".join(f"{x:.0f}" for x in v["theta_rms_K"]))


def _plot(val: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, v in val.items():
        if "(fitted)" in name:
            continue
        layers = v["layers"]
        line, = axes[0].plot(layers, np.array(v["layer_mean_depth_rms_m"]) * 1e6, "o-",
                             label=f"{name}: surrogate error")
        axes[0].plot(layers, np.array(v["noise_floor_layer_mean_m"]) * 1e6, ":",
                     color=line.get_color(), label=f"{name}: plant noise floor")
        axes[1].plot(layers, v["theta_rms_K"], "o-", label=f"{name}: surrogate error")
    axes[1].axhline(next(iter(val.values()))["theta_one_step_std_K"], color="k", ls=":",
                    label="one-step residual of the transition")
    axes[0].set_xlabel("layer")
    axes[0].set_ylabel("layer-mean depth, RMS error (um)")
    axes[1].set_xlabel("layer")
    axes[1].set_ylabel("theta, RMS error (K)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Noise-free surrogate against the thermal plant (dx = 7 um) on prints "
                 "it was not fitted to")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
