"""Where the models fail, from runs: surface tension, the grain's resolution, sound speed.

    python scripts/studies/model_limits.py --run-dir runs/model_limits \
        --out docs/figures/model_limits.json [--workers 2] [--resume]

Three families of runs on the sweep runner (one result file per task, resumable):

* ``drop``: the mode-2 drop (:func:`lpbf_env.sph.verification.capillary.drop_oscillation`,
  R = 11 dx, a lattice start and one jittered by +-0.2 dx, 3 periods) under each
  surface-tension model
  (CSF and the plant's pair force) at the plant's Ohnesorge number (0.013) and above;
* ``grain``: the molten 40 um grain meeting the part
  (:func:`lpbf_env.sph.verification.fluid.molten_grain`, 100 us, its peak speed and
  density deviation sampled every 0.25 us), under each model; at
  grain sizes of 2.9-11.4 dx (the plant accepts 3.5 dx and up); and at sound speeds of
  15-150 m/s (the plant's 100 m/s; c0 must stay above 10x the peak speed); with the
  plant's density tolerance (20 %). ``spread`` is four mass-weighted standard
  deviations of x (m), ``width`` the extent of the liquid particles (m).

Each run is given a verdict (``liquid``, ``diverged``, ``grows``, ``no oscillation``,
``refused``, ``within c0 / 10``, ``over c0 / 10``) from its measures; the JSON holds the
measures, the printed table the verdicts. docs/stability.md reads it.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from agents.sweep import one_numba_thread, run_sweep
from lpbf_env.config import FluidConfig
from lpbf_env.io import atomic_write, code_version, dumps, utc_now
from lpbf_env.sph.stability import SOUND_SPEED_MARGIN, StabilityError

PLANT_OHNESORGE = 0.013
"""The plant's Ohnesorge number mu / sqrt(rho sigma R) for a 40 um grain of liquid 304L (-)."""

GRAIN_DX = (14e-6, 11.4e-6, 10e-6, 7e-6, 5e-6, 3.5e-6)
"""m: a 40 um grain 2.86, 3.51, 4, 5.7, 8 and 11.4 dx across (the plant accepts 3.5 and up)."""

SOUND_SPEEDS = (15.0, 20.0, 30.0, 50.0, 100.0, 150.0)
"""m/s."""

GRAIN_TIME = 100e-6
"""s, the molten grain's run."""


def drop_task(task: dict) -> dict:
    """One mode-2 drop: the oscillation's measures and its verdict."""
    from lpbf_env.sph.verification.capillary import drop_oscillation

    t0 = time.perf_counter()
    r = drop_oscillation(mode=2, ohnesorge=task["ohnesorge"], resolution=11,
                         jitter=task["jitter"],
                         seed=0, surface_model=task["model"], periods=3.0)
    amp = np.asarray(r["amplitudes"], dtype=float)
    # growth: a negative measured decay rate, or the last half-cycle peak above the first
    grows = bool((np.isfinite(r["damping"]) and r["damping"] < 0.0)
                 or (amp.size >= 3 and amp[-1] > amp[0]))
    if r["diverged"]:
        verdict = "diverged"
    elif grows:
        verdict = "grows"
    elif r["crossings"] < 3:
        verdict = "no oscillation"
    else:
        verdict = "liquid" if r["period_error"] <= 0.15 else "oscillates, period off"
    return {"verdict": verdict, "crossings": r["crossings"], "period_error": r["period_error"],
            "damping_error": r["damping_error"], "damping": r["damping"],
            "damping_exact": r["damping_exact"], "amplitudes": amp.tolist(),
            "peak": r["peak"], "final_aspect": r["final_aspect"], "speed": r["speed"],
            "diverged": r["diverged"] or "", "t_diverged": r["t_diverged"],
            "period_exact": r["period_exact"], "steps": int(r["steps"]),
            "wall_s": time.perf_counter() - t0}


def grain_task(task: dict) -> dict:
    """One molten grain: where it went, its peak speed and density deviation, verdict."""
    from lpbf_env.sph.flow import run
    from lpbf_env.sph.verification.fluid import molten_grain

    t0 = time.perf_counter()
    dx, c0 = task["dx"], task.get("sound_speed")
    try:
        st = molten_grain(task["model"], dx, sound_speed=c0,
                          wall_half=int(round(175e-6 / dx)))
    except ValueError as exc:  # a configuration the flow refuses, with its reason
        return {"verdict": "refused", "message": str(exc), "wall_s": time.perf_counter() - t0}
    c0 = float(st.params.sound_speed) if c0 is None else c0
    fl = st.fluid
    rho0 = float(st.params.density)
    peak, dev, message, t_div = 0.0, 0.0, "", math.nan
    samples = 400  # every 0.25 us: the peaks last a few microseconds
    for _ in range(samples):
        try:
            run(st, GRAIN_TIME / samples, rho_tol=FluidConfig().density_tolerance)
        except StabilityError as exc:
            message, t_div = str(exc), st.time
            break
        peak = max(peak, float(np.hypot(st.u[fl], st.w[fl]).max()))
        dev = max(dev, float(np.abs(st.rho[fl] / rho0 - 1.0).max()))
    out = {"n_grain": int(fl.sum()), "diameter_over_dx": 40e-6 / dx, "sound_speed": c0,
           "v_peak": peak, "density_deviation": dev, "diverged": message,
           "t_diverged": t_div, "steps": int(st.steps), "wall_s": time.perf_counter() - t0,
           "z_centre": float(np.average(st.z[fl], weights=st.mass[fl])),
           "z_min": float(st.z[fl].min()), "width": float(np.ptp(st.x[fl])),
           "spread": 4.0 * float(np.sqrt(np.average((st.x[fl] - np.average(
               st.x[fl], weights=st.mass[fl])) ** 2, weights=st.mass[fl])))}
    if message:
        out["verdict"] = "diverged"
    elif peak * SOUND_SPEED_MARGIN > c0:
        out["verdict"] = "over c0 / 10"
    else:
        out["verdict"] = "within c0 / 10"
    return out


def model_task(task: dict) -> dict:
    """Dispatch on ``task["kind"]``."""
    return drop_task(task) if task["kind"] == "drop" else grain_task(task)


def tasks() -> list[dict]:
    plant = FluidConfig().surface_model
    out = [{"kind": "drop", "model": m, "ohnesorge": oh, "jitter": j}
           for m in ("csf", plant) for j in (0.0, 0.2) for oh in (PLANT_OHNESORGE, 0.03, 0.1)]
    out += [{"kind": "grain", "family": "model", "model": m, "dx": 7e-6}
            for m in ("csf", plant)]
    out += [{"kind": "grain", "family": "size", "model": plant, "dx": dx} for dx in GRAIN_DX]
    out += [{"kind": "grain", "family": "sound", "model": plant, "dx": 7e-6, "sound_speed": c}
            for c in SOUND_SPEEDS]
    return out


def table(task_list: list[dict], results: list[dict]) -> list[str]:
    lines = []
    for t, r in zip(task_list, results, strict=True):
        if t["kind"] == "drop":
            lines.append(f"drop   {t['model']:<10} Oh {t['ohnesorge']:<6g} jitter "
                         f"{t['jitter']:<4g} {r['verdict']:<22} "
                         f"crossings {r['crossings']}, period {r['period_error'] * 100:.1f} %, "
                         f"decay {r['damping'] / r['damping_exact']:.2f}x, peak {r['peak']:.3f}")
        elif r["verdict"] == "refused":
            lines.append(f"grain  {t['family']:<6} {t['model']:<10} c0 {t.get('sound_speed')} "
                         f"refused: {r['message'][:90]}")
        else:
            lines.append(f"grain  {t['family']:<6} {t['model']:<10} dx {t['dx'] * 1e6:5.2f} um "
                         f"({r['diameter_over_dx']:.2f} dx) c0 {r['sound_speed']:g}: "
                         f"{r['verdict']:<15} v {r['v_peak']:.2f} m/s, drho "
                         f"{r['density_deviation'] * 100:.1f} %, centre "
                         f"{r['z_centre'] * 1e6:.1f} um, spread {r['spread'] * 1e6:.0f} um, "
                         f"width {r['width'] * 1e6:.0f} um"
                         + (f", at {r['t_diverged'] * 1e6:.1f} us" if r["diverged"] else ""))
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", default="runs/model_limits")
    ap.add_argument("--out", default="docs/figures/model_limits.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args()
    task_list = tasks()
    results = run_sweep(model_task, task_list, args.run_dir, workers=args.workers,
                        resume=args.resume, initializer=one_numba_thread,
                        desc="model limits", unit="run")
    lines = table(task_list, results)
    doc = {"command": "python scripts/studies/model_limits.py", "code_version": code_version(),
           "date": utc_now(), "tasks": task_list, "results": results, "table": lines}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out) as tmp:
        Path(tmp).write_text(dumps(doc))
    print("\n".join(lines))
    print(json.dumps({"runs": len(results)}))


if __name__ == "__main__":
    main()
