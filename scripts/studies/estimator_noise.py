"""The noise figures of the bias filter, measured: q and r by maximum likelihood, p0 from
the plausible mismatches, and whether the first layer's bias should be used.

    python scripts/studies/estimator_noise.py --nominal-data runs/id_thermal_dx7 \
        --model agents/data/lpv_thermal_dx7.npz --write-model

For every print (the identification prints of the model's plant, training and
validation, and ``--n-prints`` identification-style prints on each mismatched plant:
absorptivity 0.24 and 0.30, layer thickness 20 and 30 um) the least-squares bias of
each layer (:func:`agents.estimation.bias_measurement`, the applied powers, the
layer's theta) is one measurement m_k. Then:

- p0: the mean square, over the mismatch conditions, of each condition's mean bias
  (layers 2 on): the spread of the bias a plausible mismatch gives before anything is
  measured;
- q, r: maximum likelihood of the local-level model over all sequences (layers 2 on),
  with that p0 (:func:`agents.estimation.fit_bias_noise`); the likelihood-ratio
  statistic against q = 0 says whether the bias drifts at all;
- layer 1: its bias minus the mean of the later layers' in the same print (mean and
  spread over prints): a systematic offset means that using it would put the cold
  substrate's transient into every later plan.

Writes ``--json`` (default docs/figures/estimator_noise.json) and, with
``--write-model``, the figures into the model's metadata (``bias_noise``), where the
agents read them. The mismatch prints are cached as HDF5 in ``--out-dir`` (a rerun
reuses them).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from agents.estimation import bias_measurement, fit_bias_noise
from agents.evaluate import MISMATCHES
from agents.lpv import LPVModel
from agents.lpv.identification import IdentificationData, generate_dataset
from lpbf_env.io import atomic_write


def bias_sequences(model: LPVModel, data: IdentificationData) -> list[np.ndarray]:
    """Per print, the bias measurement of every layer (m; NaN for an unlit layer)."""
    out = []
    for p in np.unique(data.print_index):
        rows = np.flatnonzero(data.print_index == p)
        rows = rows[np.argsort(data.layer[rows])]
        seq = []
        for k in rows:
            A, B, c, _ = model.at(data.theta[k])
            m = bias_measurement(A, B, c, data.power[k], data.depth[k], data.mask[k], True)
            seq.append(np.nan if m is None else m)
        out.append(np.array(seq))
    return out


def load_nominal(directory: Path) -> list[IdentificationData]:
    files = sorted(directory.glob("*.h5")) + sorted(directory.glob("*.hdf5"))
    if not files:
        raise FileNotFoundError(f"no identification data (*.h5) in {directory}")
    return [IdentificationData.load(f) for f in files]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="agents/data/lpv_thermal_dx7.npz")
    ap.add_argument("--nominal-data", required=True,
                    help="directory of the model's identification data sets (HDF5)")
    ap.add_argument("--out-dir", default="runs/estimator_noise")
    ap.add_argument("--n-prints", type=int, default=2, help="prints per mismatched plant")
    ap.add_argument("--n-layers", type=int, default=10)
    ap.add_argument("--dx", type=float, default=7e-6)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--json", default="docs/figures/estimator_noise.json")
    ap.add_argument("--write-model", action="store_true",
                    help="store the figures in the model's metadata (bias_noise)")
    ap.add_argument("--generate-only", action="store_true",
                    help="print the mismatched plants' data and stop")
    args = ap.parse_args()

    model = LPVModel.load(args.model)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mismatch: dict[str, list[np.ndarray]] = {}
    for k, (name, kw) in enumerate(MISMATCHES.items()):
        path = out_dir / f"mismatch_{k}.h5"
        if path.exists():
            data = IdentificationData.load(path)
        else:
            print(f"printing {args.n_prints} prints on the plant with {name}", flush=True)
            data = generate_dataset(args.n_prints, args.seed + k,
                                    {"dx": args.dx, "n_layers": args.n_layers, **kw},
                                    processes=args.processes, run_dir=out_dir / f"run_{k}",
                                    resume=True)
            data.save(path)
        mismatch[name] = bias_sequences(model, data)
    if args.generate_only:
        return
    nominal: list[np.ndarray] = []
    for data in load_nominal(Path(args.nominal_data)):
        nominal += bias_sequences(model, data)

    skip = 1
    cond_mean = {name: float(np.nanmean(np.concatenate([s[skip:] for s in seqs])))
                 for name, seqs in mismatch.items()}
    nominal_mean = float(np.nanmean(np.concatenate([s[skip:] for s in nominal])))
    prior_std = math.sqrt(float(np.mean([m**2 for m in cond_mean.values()])))
    sequences = [s[skip:] for s in nominal] + [s[skip:] for seqs in mismatch.values()
                                                for s in seqs]
    noise, report = fit_bias_noise(
        sequences, prior_std, skip_layers=skip,
        source=f"scripts/studies/estimator_noise.py on {Path(args.model).name}: ML over "
               f"{len(sequences)} prints, p0 from {len(mismatch)} mismatched plants")
    first = np.array([s[0] - np.nanmean(s[skip:]) for s in nominal if np.isfinite(s[0])])
    first_mis = {name: [float(s[0] - np.nanmean(s[skip:])) for s in seqs]
                 for name, seqs in mismatch.items()}
    _, report_mis = fit_bias_noise([s[skip:] for seqs in mismatch.values() for s in seqs],
                                   prior_std, skip_layers=skip)
    within = np.array([np.nanstd(s[skip:], ddof=1) for s in nominal])
    A_mid = model.at(float(np.mean(model.theta_range)))[0]
    depth_per_bias = 1.0 / (1.0 - A_mid[0, 0])
    result = {
        "model": str(args.model), "plant_version": model.metadata.get("plant_version"),
        "noise": noise.to_dict(), "fit": report,
        "mean_bias_m": {"nominal": nominal_mean, **cond_mean},
        "first_layer_minus_later_m": {"mean": float(first.mean()),
                                      "std": float(first.std(ddof=1)), "n": int(first.size),
                                      "mismatch": first_mis},
        "fit_mismatch_prints_only": report_mis,
        "within_print_std_m": {"mean": float(within.mean()), "n": int(within.size)},
        "steady_depth_per_unit_bias": depth_per_bias,
        "note": "bias in m per segment on the depth equation; times "
                "steady_depth_per_unit_bias it is the steady depth offset (mid-range theta)",
        "n_prints": {"nominal": len(nominal),
                     **{k: len(v) for k, v in mismatch.items()}},
        "command": "python scripts/studies/estimator_noise.py " + " ".join(
            f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()
            if v not in (False, None)),
    }
    with atomic_write(args.json) as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1))
    um = 1e6
    print(f"r: sqrt = {noise.measurement_std * um:.3f} um, q: sqrt = "
          f"{noise.process_std * um:.4f} um, p0: sqrt = {prior_std * um:.3f} um; steady gain "
          f"{noise.steady_gain:.3f}; LR against q = 0: {report['likelihood_ratio']:.2f}")
    print("mean bias (um):", {k: round(v * um, 3) for k, v in result["mean_bias_m"].items()})
    print(f"layer 1 minus later layers: {first.mean() * um:.3f} +- {first.std(ddof=1) * um:.3f} "
          f"um over {first.size} prints")
    print("layer 1 minus later layers, mismatched plants (um):",
          {k: [round(v * um, 2) for v in vals] for k, vals in first_mis.items()})
    print(f"mismatch prints alone: LR against q = 0 {report_mis['likelihood_ratio']:.2f}")
    if args.write_model:
        model.metadata["bias_noise"] = noise.to_dict()
        model.save(args.model)
        print(f"bias_noise written into {args.model}")


if __name__ == "__main__":
    main()
