"""Stability map: where the plant's explicit integrators fail, by step and dx.

    python scripts/studies/stability_map.py --run-dir runs/stability_map \
        --out docs/figures/stability_map.json [--workers 2] [--resume]

Every task is one column of :mod:`lpbf_env.sph.verification.step_limits`: one integrator
(conduction, flow, contact) at one dx, every ratio dt / limit of
:data:`~lpbf_env.sph.verification.step_limits.RATIOS` against one small-step reference,
on the sweep runner (one result file per task, resumable). The JSON holds every cell
(status, error against the stated bound, the divergence message) and, per integrator
and dx, the measured boundary: the largest ratio up to which every cell is stable and
the smallest that diverged, beside the computed limit (ratio 1) and the plant's step.
``docs/figures/stability_map.png`` draws it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.sweep import one_numba_thread, run_sweep
from lpbf_env.io import atomic_write, code_version, dumps, utc_now
from lpbf_env.sph.verification import step_limits as sl

STATUS_STYLE = {sl.STABLE: ("o", "tab:green"), sl.INACCURATE: ("s", "tab:orange"),
                sl.DIVERGED: ("x", "tab:red"), sl.FAILED: ("^", "0.6")}


def map_column(task: dict) -> dict:
    """The cells (JSON) of one integrator at one dx (m)."""
    cells = sl.column(task["integrator"], task["dx"], sl.RATIOS[task["integrator"]])
    return {"cells": [c.as_dict() for c in cells]}


def tasks() -> list[dict]:
    """One task per integrator and dx."""
    return [{"integrator": i, "dx": dx} for i in sl.INTEGRATORS for dx in sl.DXS]


def edges(cells: list[dict]) -> dict:
    """Per dx (m) of one integrator's cells (JSON): :func:`step_limits.boundary` (the
    largest ratio up to which every cell is stable, the smallest that diverged), with
    the column's cells sorted by ratio; None for a column that failed throughout."""
    out = {}
    for dx, b in sl.boundary([sl.Cell(**c) for c in cells]).items():
        col = sorted((c for c in cells if c["dx"] == dx), key=lambda c: c["ratio"])
        out[dx] = None if all(c["status"] == sl.FAILED for c in col) else {**b, "column": col}
    return out


def summarise(cells: list[dict]) -> dict:
    """Per integrator: the plant's ratio and, per dx (um), the measured boundary."""
    out = {}
    for integ in sl.INTEGRATORS:
        mine = [c for c in cells if c["integrator"] == integ]
        rows = {}
        for dx, e in edges(mine).items():
            if e is None:
                rows[f"{dx * 1e6:g}"] = {"failed": next(c["message"] for c in mine
                                                        if c["dx"] == dx)}
                continue
            plant = sl.plant_ratio(integ, dx)
            at_plant = min(e["column"], key=lambda c: abs(c["ratio"] - plant))
            rows[f"{dx * 1e6:g}"] = {"stable_up_to": e["stable_up_to"],
                                     "first_diverged": e["first_diverged"],
                                     "plant_ratio": plant,
                                     "status_at_plant_ratio": at_plant["status"],
                                     "error_at_plant_ratio": at_plant["error"]}
        out[integ] = rows
    return out


def draw(cells: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 3, figsize=(14.5, 4.2), constrained_layout=True)
    titles = {"conduction": "conduction (forward Euler)", "flow": "flow (WCSPH step)",
              "contact": "DEM contact (velocity Verlet)"}
    for ax, integ in zip(axes, sl.INTEGRATORS, strict=True):
        mine = [c for c in cells if c["integrator"] == integ]
        for status, (marker, colour) in STATUS_STYLE.items():
            pts = [(c["dx"] * 1e6, c["ratio"]) for c in mine if c["status"] == status]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.scatter(xs, ys, marker=marker, color=colour, s=36)
        # the measured edges: halfway (geometric) between the last stable ratio and the
        # next, and the first ratio that diverged
        bx, by, fx, fy = [], [], [], []
        for dx, e in edges(mine).items():
            if e is None:
                continue
            ratios = [c["ratio"] for c in e["column"]]
            last = e["stable_up_to"]
            if last is not None and last != ratios[-1]:
                bx.append(dx * 1e6)
                by.append((last * ratios[ratios.index(last) + 1]) ** 0.5)
            if e["first_diverged"] is not None:
                fx.append(dx * 1e6)
                fy.append(e["first_diverged"])
        if bx:
            ax.plot(bx, by, "-", color="tab:green", lw=1.2, label="measured edge of stable")
        if fx:
            ax.plot(fx, fy, "-", color="tab:red", lw=1.0, label="measured first divergence")
        ax.axhline(1.0, color="k", lw=1.0, ls="--", label="computed limit")
        ax.axhline(sl.plant_ratio(integ), color="tab:blue", lw=1.0, ls=":",
                   label="plant's step")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks([d * 1e6 for d in sl.DXS])
        ax.set_xticklabels([f"{d * 1e6:g}" for d in sl.DXS])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("particle spacing dx (um)")
        ax.set_ylabel("time step / computed limit (-)")
        ax.set_title(titles[integ])
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="", marker=m, color=c, label=k)
               for k, (m, c) in STATUS_STYLE.items()]
    handles += axes[2].get_legend_handles_labels()[0][-4:]
    fig.legend(handles=handles, loc="outside right center", fontsize=8)
    fig.savefig(path, dpi=130)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", default="runs/stability_map")
    ap.add_argument("--out", default="docs/figures/stability_map.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--redraw", action="store_true",
                    help="run nothing: draw the figure from --out")
    args = ap.parse_args()
    out = Path(args.out)
    if args.redraw:
        draw(json.loads(out.read_text())["cells"], out.with_suffix(".png"))
        return
    task_list = tasks()
    results = run_sweep(map_column, task_list, args.run_dir, workers=args.workers,
                        resume=args.resume, initializer=one_numba_thread,
                        desc="stability map", unit="column")
    cells = [c for r in results for c in r["cells"]]
    summary = summarise(cells)
    doc = {"command": "python scripts/studies/stability_map.py", "code_version": code_version(),
           "date": utc_now(), "bounds": {"conduction": sl.CONDUCTION_BOUND,
                                         "flow": sl.FLOW_BOUND, "contact": sl.CONTACT_BOUND},
           "reference_ratio": sl.REFERENCE_RATIO, "cells": cells, "summary": summary}
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as tmp:
        Path(tmp).write_text(dumps(doc))
    draw(cells, out.with_suffix(".png"))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
