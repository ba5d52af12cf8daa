"""Identify the LPV model from the plant: the paper's excitation, training and validation.

    python scripts/run/identify.py                      # 20 + 8 prints of 15 layers, dx = 7 um
    python scripts/run/identify.py --dx 14e-6 --out runs/lpv_dx14.npz
    python scripts/run/identify.py --backend ray                # on a local Ray instance
    python scripts/run/identify.py --backend ray --address auto # on a running Ray cluster
    python scripts/run/identify.py --resume                     # continue a killed run
    python scripts/run/identify.py --fidelity thermofluid --n-train 4 --n-val 2 --n-layers 10 \
        --out runs/lpv_thermofluid_dx7.npz --data-dir runs/identification_tf \
        --figure docs/figures/model_validation_thermofluid.png   # on the paper's plant

Runs ``--n-train`` brick prints of ``--n-layers`` layers with random three-section
power profiles (U[100, 150] W per section, seeded) and an independent validation
set made the same way. Fifteen layers (the paper prints ten) make the data reach
the theta the closed loop reaches (overhang, ten layers). Fits the interpolated
LPV model (hat functions in theta) by output error (``--method output-error``, the
default: the free-run error the model is scored on, minimised by a trust-region Gauss-Newton
method from the equation-error fit, knots by cross-validation over the training prints and
the one-standard-error rule, :mod:`agents.lpv.output_error`) or by the one-step
equation error alone (``--method joint``, :meth:`agents.lpv.LPVModel.fit_joint`),
once per melt pool measure (the liquidus crossing, the env's default, and the
paper's bounding box). Reports the depth and length RMSE (um) of each model
simulated through each layer from x0 = 0 with the applied powers, beside the other
method's, the paper's table and the paper's one-model-per-layer fit. Writes the models
(``--out``, default the shipped ``agents/data/lpv_thermal_dx7.npz``, and
``<out>_box.npz``), the datasets (HDF5), a JSON report and the model-validation
figure. A print that raises a ``StabilityError`` (the thermo-fluid plant's checks)
keeps the layers before it and is named in the output and the data's metadata.
``--reuse`` refits on the datasets already in ``--data-dir``. Every
finished print is kept in ``--data-dir/{train,val}_prints/`` at once; ``--resume``
skips the prints already there (a killed run continues to the same data set).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.lpv import LPVModel
from agents.lpv.identification import IdentificationData, generate_dataset, plant_metadata
from agents.lpv.output_error import fit_output_error
from agents.lpv.plots import plot_validation

PAPER_RMSE_UM = {"depth": (3.71, 3.38), "length": (15.81, 15.87)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n-train", type=int, default=20)
    ap.add_argument("--n-val", type=int, default=8)
    ap.add_argument("--dx", type=float, default=7e-6, help="particle spacing, m")
    ap.add_argument("--fidelity", default="thermal")
    ap.add_argument("--n-layers", type=int, default=15,
                    help="layers per print: 15 brick layers reach the theta that the "
                    "closed loop reaches on the overhang at 10 layers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--processes", type=int, default=2,
                    help="local worker processes, or CPUs of the local Ray instance")
    ap.add_argument("--backend", default="process", choices=["process", "ray"])
    ap.add_argument("--method", default="output-error", choices=["output-error", "joint"],
                    help="the fit of the shipped model (the other is reported beside it)")
    ap.add_argument("--address", default=None,
                    help="Ray cluster to join ('auto' or host:port); default: start one")
    ap.add_argument("--resume", action="store_true",
                    help="continue the generation in --data-dir (finished prints are kept)")
    ap.add_argument("--out", default="runs/identification/lpv_model.npz",
                    help="model file to write (by default under runs/: the shipped models in "
                         "agents/data are written only when named)")
    ap.add_argument("--data-dir", default="runs/identification")
    ap.add_argument("--figure", default="runs/identification/model_validation.png")
    ap.add_argument("--reuse", action="store_true", help="reuse datasets already in --data-dir")
    ap.add_argument("--val-from-train", type=int, default=0,
                    help="hold out the last N training prints as the validation set instead "
                    "of printing a separate one (they are never fitted)")
    args = ap.parse_args()
    data_dir = Path(args.data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    env_kwargs = {"dx": args.dx, "fidelity": args.fidelity, "n_layers": args.n_layers}
    if args.fidelity == "thermofluid":  # it melts real grains
        env_kwargs["powder"] = "rainfall"
    sets = {}
    todo = [("train", args.n_train, args.seed)]
    if not args.val_from_train:
        todo.append(("val", args.n_val, args.seed + 100_000))
    for name, n, seed in todo:
        path = data_dir / f"{name}.h5"
        if args.reuse and path.exists():
            sets[name] = IdentificationData.load(path)
        else:
            sets[name] = generate_dataset(n, seed, env_kwargs, processes=args.processes,
                                          backend=args.backend, address=args.address,
                                          run_dir=data_dir / f"{name}_prints",
                                          resume=args.resume)
            sets[name].save(path)
        for index, message in sets[name].metadata.get("stability_errors", {}).items():
            print(f"{name} print {index} cut short (its earlier layers are kept): {message}")
    if args.val_from_train:
        prints = np.unique(sets["train"].print_index)
        held = prints[-args.val_from_train:]
        sets["val"] = sets["train"].prints(held)
        sets["train"] = sets["train"].prints(prints[:-args.val_from_train])
    measures = ("liquidus", "box")
    models, rmse, rmse_per_layer, rmse_joint = {}, {}, {}, {}
    theta_range = {name: [float(ds.theta.min()), float(ds.theta.max())]
                   for name, ds in sets.items()}
    command = "python scripts/run/identify.py " + " ".join(
        f"--{k.replace('_', '-')}={v}" for k, v in vars(args).items()
        if k not in ("reuse", "resume", "address"))
    for measure in measures:
        train = sets["train"].with_measure(measure)
        val = sets["val"].with_measure(measure)
        joint = LPVModel.fit_joint(train, metadata={"melt_pool_measure": measure})
        if args.method == "output-error":
            model = fit_output_error(train, metadata={"melt_pool_measure": measure})
        else:
            model = joint
        per_layer = LPVModel.fit(train)
        rmse[measure] = {"train": model.rmse(train), "val": model.rmse(val)}
        rmse_joint[measure] = {"train": joint.rmse(train), "val": joint.rmse(val)}
        rmse_per_layer[measure] = {"train": per_layer.rmse(train), "val": per_layer.rmse(val)}
        model.metadata.update({"validation_rmse": rmse[measure]["val"],
                               "theta_range": theta_range, "command": command,
                               **plant_metadata(env_kwargs)})
        models[measure] = model
    out = Path(args.out)
    models["liquidus"].save(out)
    box_path = out.with_name(out.stem + "_box" + out.suffix)
    models["box"].save(box_path)
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    plot_validation(models["liquidus"], sets["val"], args.figure, max_layers=args.n_layers)
    um = {m: {n: {k: rmse[m][n][k] * 1e6 for k in ("depth", "length")} for n in rmse[m]}
          for m in measures}
    um_pl = {m: {n: {k: rmse_per_layer[m][n][k] * 1e6 for k in ("depth", "length")}
                 for n in rmse_per_layer[m]} for m in measures}
    um_joint = {m: {n: {k: rmse_joint[m][n][k] * 1e6 for k in ("depth", "length")}
                    for n in rmse_joint[m]} for m in measures}
    report = {"method": args.method, "rmse_um": um, "rmse_um_one_model_per_layer": um_pl,
              "rmse_um_equation_error_joint": um_joint,
              "n_clamped_val": {m: rmse[m]["val"]["n_clamped"] for m in measures},
              "n_knots": {m: models[m].metadata["n_knots"] for m in measures},
              "smoothness": {m: models[m].metadata["smoothness"] for m in measures},
              "paper_rmse_um": PAPER_RMSE_UM, "theta_range_K": theta_range,
              "model": str(out), "model_box": str(box_path), "figure": args.figure,
              "stability_errors": {name: d.metadata.get("stability_errors", {})
                                   for name, d in sets.items()},
              "n_layers_used": {name: int(d.n_layers) for name, d in sets.items()}}
    (data_dir / "report.json").write_text(json.dumps(report, indent=1))
    m = models["liquidus"]
    print(f"\nLPV model: {m.n_points} knots, theta {m.theta_range[0]:.0f}-"
          f"{m.theta_range[1]:.0f} K -> {out} (bounding-box measure: {box_path})")
    print(f"{'RMSE (um)':<22} {'train':>8} {'val':>8} {'paper train':>12} {'paper val':>10}")
    for measure in measures:
        for k in ("depth", "length"):
            print(f"{k + ' ' + measure:<22} {um[measure]['train'][k]:8.2f} "
                  f"{um[measure]['val'][k]:8.2f} {PAPER_RMSE_UM[k][0]:12.2f} "
                  f"{PAPER_RMSE_UM[k][1]:10.2f}")
        print(f"  equation-error joint fit, {measure}: depth "
              f"{um_joint[measure]['train']['depth']:.2f} / "
              f"{um_joint[measure]['val']['depth']:.2f} um (train / val)")
        print(f"  one model per layer (the paper's method), {measure}: depth "
              f"{um_pl[measure]['train']['depth']:.2f} / {um_pl[measure]['val']['depth']:.2f}"
              " um (train / val)")
    print(f"theta range (K): train {theta_range['train']}, val {theta_range['val']}")


if __name__ == "__main__":
    main()
