"""Where the explicit integrators fail: the time step over its computed limit, by dx.

Each of the plant's three explicit integrators is run on a small problem of its own
at a forced step ``dt = ratio x limit``, ``limit`` being the stability limit the plant
computes for it, and compared with the same problem at a small step (``ratio`` =
:data:`REFERENCE_RATIO`). A cell of the map is

* ``"stable"``: the run finished and its error against the small-step run is within
  the integrator's stated bound;
* ``"inaccurate"``: it finished, error above the bound;
* ``"diverged"``: the integrator's own divergence guard stopped it, with the
  message the plant would raise (:class:`lpbf_env.sph.stability.StabilityError`);
  every ratio at or past a diverged one is expected to diverge too;
* ``"failed"``: the problem itself cannot be posed or measured at that dx (the
  reason is given), independent of the step.

A finished run with a non-finite field would be a silent divergence; it raises
``AssertionError`` here, so a map that lists no such cell is the check that the
guards see every divergence on these problems.

The integrators, problems, limits and bounds:

* **conduction** (:mod:`lpbf_env.sph.integrator`, forward Euler on the enthalpy):
  a semi-infinite 304L body (the plant's k(T), cp(T) and latent heat) at 293 K whose
  base is stepped to 3000 K, so that it melts; 6 columns x 0.5 mm. Limit:
  :func:`lpbf_env.sph.stability.diffusion_dt_limit` (the Gershgorin bound of the
  monotone scheme over 293-6000 K); the plant takes 0.9 of it. Error: the largest
  temperature difference at 1.5 ms over the span (3000 - 293 K); bound
  :data:`CONDUCTION_BOUND`. The run then goes on to 15 ms: a temperature outside the
  boundaries' (the maximum principle) makes the cell inaccurate however small its error.
* **flow** (:mod:`lpbf_env.sph.flow`, the weakly compressible step): the molten
  40 um grain that meets the part (:func:`.fluid.molten_grain`, the plant's liquid
  and surface model), 10 us of its spreading. Limit: the binding one of
  :func:`lpbf_env.sph.stability.flow_dt_limits` at the start (acoustic at every dx
  here); the plant takes 1.0 of it. Error: the RMS distance of the liquid particles
  from their small-step positions, in dx; bound :data:`FLOW_BOUND`.
* **contact** (:mod:`lpbf_env.sph.dem`, velocity Verlet with Hertz contacts and
  Tsuji damping): a 40 um grain's lowest rim particle (radius dx / 2; two astride the
  axis where the rim has none on it) hitting a surface particle at 0.5 m/s
  (:func:`lpbf_env.sph.dem.normal_impact`). Limit: :func:`lpbf_env.sph.dem.verlet_dt_limit`
  with the contact's damping; the plant takes t_c / 20, 0.12 of it. Error: the
  restitution's relative difference; bound :data:`CONTACT_BOUND`. The guard is the
  DEM's own: the grain's kinetic energy may not exceed the impact's (that of a whole
  bed may not exceed the potential energy it was rained with,
  :func:`lpbf_env.sph.dem.settle_layer`). A grain that passes into the surface and
  does not come back is not caught by it: the cell is inaccurate, and says so.

Every reference is checked against a run at half its step (:func:`column`).
``scripts/studies/stability_map.py`` runs the grid and draws it; docs/stability.md
reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...config import FluidConfig, MaterialConfig, PowderConfig
from ..integrator import NONFINITE, OK, TOO_COLD, TOO_HOT, advance_set
from ..stability import T_CAP, StabilityError, binding_limit, diffusion_dt_limit, divergence_message
from ..thermal import FIXED, update_properties

INTEGRATORS = ("conduction", "flow", "contact")
STABLE, INACCURATE, DIVERGED, FAILED = "stable", "inaccurate", "diverged", "failed"

REFERENCE_RATIO = {"conduction": 0.05, "flow": 0.05, "contact": 0.005}
"""dt over the limit of each integrator's small-step reference run (-). Each column also
runs the reference at half that step; the two must agree within a tenth of the bound
(``reference_error`` in every cell), else the column raises ``AssertionError``."""

CONDUCTION_BOUND = 0.01
"""Largest temperature error of a stable cell, share of the span (-): 1 %, about the
space error of the plant's conduction at dx = 14 um on the Rosenthal and Stefan
problems (0.6-0.9 %, tests/test_verification.py)."""

FLOW_BOUND = 0.05
"""RMS particle displacement against the small-step run of a stable cell, in dx (-)."""

CONTACT_BOUND = 0.02
"""Relative restitution error of a stable cell (-): the plant's contact law is stated to
keep the restitution within 1.2 % at its step (PowderConfig.contact_steps)."""

PLANT_RATIO = {"conduction": 0.9, "flow": 1.0, "contact": None}
"""dt over the limit that the plant takes (contact: t_c / 20 over the Verlet limit,
:func:`plant_ratio`)."""


@dataclass
class Cell:
    """One cell of the stability map (SI; ``dx`` m, ``dt`` and ``limit`` s)."""

    integrator: str
    dx: float
    ratio: float
    dt: float
    limit: float
    limit_name: str
    status: str
    error: float
    bound: float
    steps: int
    message: str = ""
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The cell as JSON values (a non-finite number as None)."""
        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v
        return {k: clean(getattr(self, k)) for k in (
            "integrator", "dx", "ratio", "dt", "limit", "limit_name", "status", "error",
            "bound", "steps", "message", "extra")}


def _error(integrator: str, run: dict, ref: dict, dx: float) -> float:
    """``run``'s error against ``ref`` in the integrator's measure (module docstring):
    the largest temperature difference over the span, the liquid's RMS displacement in
    dx, or the restitution's relative difference (-)."""
    if integrator == "conduction":
        return float(np.max(np.abs(run["T"] - ref["T"])) / (_SPAN[1] - _SPAN[0]))
    if integrator == "flow":
        return float(np.sqrt(np.mean((run["x"] - ref["x"]) ** 2
                                     + (run["z"] - ref["z"]) ** 2)) / dx)
    return abs(run["restitution"] - ref["restitution"]) / ref["restitution"]


def _grain_too_coarse(dx: float) -> bool:
    """The flow problem's 40 um grain is under the 3.5 dx the thermo-fluid plant accepts."""
    return 40e-6 < 3.5 * dx


def _classify(error: float, bound: float) -> str:
    if not math.isfinite(error):
        raise AssertionError("a finished run returned a non-finite field: a divergence the "
                             "guard did not see")
    return STABLE if error <= bound else INACCURATE


# --------------------------------------------------------------------------- conduction
_SPAN = (293.0, 3000.0)


def conduction_run(dx: float, ratio: float, t_end: float = 1.5e-3, height: float = 0.5e-3,
                   n_cols: int = 6, t_long: float = 0.0) -> dict:
    """The conduction problem of the module docstring at ``dt = ratio x limit`` (or the
    step that divides ``t_end`` evenly just below it). Returns T (K, every particle, at
    ``t_end``), dt, limit (s), steps, ``message`` (the plant's divergence message, or
    "") and, when ``t_long`` > ``t_end`` (s), the run continued to ``t_long`` in 20 calls:
    ``t_max``/``t_min``, the highest and lowest temperature (K) of the free particles
    after any of them, and ``t_extreme`` (s) when the highest was reached."""
    from .thermal import block

    material = MaterialConfig()
    t0, t_wall = _SPAN
    parts, mat = block(n_cols, int(round(height / dx)), dx, 1.3, t0, t_wall, material)
    limit = diffusion_dt_limit(parts.max_row_sum_over_mass(), material, t0)
    n = max(1, math.ceil(t_end / (ratio * limit)))
    dt = t_end / n
    energy = np.zeros(3)
    trace = np.zeros((1, 5))

    def advance(n_steps, step0):
        return advance_set(parts, mat, dt, n_steps, step0 * dt, 0.0, 0.0, 0.0, 40e-6, 1e9, 0.0,
                           0.0, t0, 0, step0, trace, 0, t0 - 50.0, T_CAP, 4, energy)

    def named(status, bad, step):
        what = {NONFINITE: "a non-finite temperature (K)",
                TOO_COLD: "temperature (K) below the coldest boundary minus 50 K",
                TOO_HOT: f"temperature (K) above the model's cap {T_CAP} K"}[status]
        return divergence_message(step, step * dt, dt, limit, bad, parts.x[bad], parts.z[bad],
                                  float(parts.T[bad]), what)

    status, bad, step, _ = advance(n, 0)
    out = {"dt": dt, "limit": limit, "steps": int(step),
           "message": named(status, bad, step) if status != OK else ""}
    update_properties(parts.H, parts.kind, mat, parts.T, parts.k)
    out["T"] = parts.T.copy()
    if t_long > t_end and status == OK:
        free = parts.kind != FIXED
        hi, lo, when = float(parts.T[free].max()), float(parts.T[free].min()), t_end
        per = max(1, math.ceil((t_long - t_end) / dt / 20))
        while step * dt < t_long * (1.0 - 1e-12):
            status, bad, step, _ = advance(per, step)
            if status != OK:
                out["message"] = named(status, bad, step)
                break
            update_properties(parts.H, parts.kind, mat, parts.T, parts.k)
            if parts.T[free].max() > hi:
                hi, when = float(parts.T[free].max()), step * dt
            lo = min(lo, float(parts.T[free].min()))
        out.update(t_max=hi, t_min=lo, t_extreme=when, steps_long=int(step))
    return out


LONG_RUN = 10.0
"""The conduction cells are continued to this many times their 1.5 ms (s / s), where a
step past the limit shows whether its error stays bounded."""

OVERSHOOT = 1.0
"""K: a free particle above the hottest boundary (or below the coldest) by more than this
breaks the maximum principle that the exact solution and the monotone scheme keep."""


def conduction_cell(dx: float, ratio: float, reference: dict | None = None) -> Cell:
    """A cell of the conduction map (``reference``: :func:`conduction_run` at the
    reference ratio, computed when not given). Error against the reference at 1.5 ms;
    the run is then continued to :data:`LONG_RUN` x 1.5 ms and a temperature beyond the
    boundaries' (:data:`OVERSHOOT`) makes the cell inaccurate whatever the error."""
    ref = reference or conduction_run(dx, REFERENCE_RATIO["conduction"])
    run = conduction_run(dx, ratio, t_long=LONG_RUN * 1.5e-3)
    steps = run.get("steps_long", run["steps"])
    if run["message"]:
        return Cell("conduction", dx, ratio, run["dt"], run["limit"], "conduction", DIVERGED,
                    math.inf, CONDUCTION_BOUND, steps, run["message"])
    err = _error("conduction", run, ref, dx)
    extra = {"t_max": run["t_max"], "t_min": run["t_min"], "t_extreme": run["t_extreme"]}
    status = _classify(err, CONDUCTION_BOUND)
    message = ""
    if run["t_max"] > _SPAN[1] + OVERSHOOT or run["t_min"] < _SPAN[0] - OVERSHOOT:
        status = INACCURATE
        message = (f"maximum principle broken: a particle reaches {run['t_max']:.0f} K "
                   f"(boundaries {_SPAN[0]:.0f}-{_SPAN[1]:.0f} K; lowest {run['t_min']:.0f} K) "
                   f"at t = {run['t_extreme'] * 1e3:.2f} ms; the guard has not tripped by then")
    return Cell("conduction", dx, ratio, run["dt"], run["limit"], "conduction", status, err,
                CONDUCTION_BOUND, steps, message, extra)


# --------------------------------------------------------------------------- flow
def flow_run(dx: float, ratio: float, t_end: float = 10e-6) -> dict:
    """The flow problem of the module docstring at ``dt = ratio x`` the binding limit of
    the initial state. Returns the liquid's x, z (m), dt, limit (s), the limit's name,
    steps, peak speed (m/s) and ``message`` (the divergence message, or "")."""
    from ..flow import run
    from .fluid import molten_grain

    st = molten_grain(FluidConfig().surface_model, dx, wall_half=int(round(175e-6 / dx)))
    st.prime()  # the initial accelerations, which the force limit reads
    fl = st.fluid
    name, limit = binding_limit(st.limits())
    message = ""
    try:
        run(st, t_end, dt=ratio * limit)
    except StabilityError as exc:
        message = str(exc)
    return {"x": st.x[fl].copy(), "z": st.z[fl].copy(), "dt": ratio * limit, "limit": limit,
            "limit_name": name, "steps": int(st.steps), "v_max": float(st.v_max),
            "message": message}


def flow_cell(dx: float, ratio: float, reference: dict | None = None) -> Cell:
    """A cell of the flow map (``reference``: :func:`flow_run` at the reference ratio)."""
    if _grain_too_coarse(dx):
        return Cell("flow", dx, ratio, math.nan, math.nan, "acoustic", FAILED, math.nan,
                    FLOW_BOUND, 0, f"a 40 um grain is {40e-6 / dx:.2f} dx across, under the "
                    "3.5 dx the thermo-fluid plant accepts")
    ref = reference or flow_run(dx, REFERENCE_RATIO["flow"])
    run = flow_run(dx, ratio)
    extra = {"v_max": run["v_max"]}
    if run["message"]:
        return Cell("flow", dx, ratio, run["dt"], run["limit"], run["limit_name"], DIVERGED,
                    math.inf, FLOW_BOUND, run["steps"], run["message"], extra)
    err = _error("flow", run, ref, dx)
    return Cell("flow", dx, ratio, run["dt"], run["limit"], run["limit_name"],
                _classify(err, FLOW_BOUND), err, FLOW_BOUND, run["steps"], "", extra)


# --------------------------------------------------------------------------- contact
IMPACT_SPEED = 0.5
"""m/s, the contact problem's impact speed (a grain falling about 13 mm; the bed's
grains fall less, and the restitution of the damped Hertz law does not depend on it)."""


def contact_limit(dx: float, cfg: PowderConfig | None = None) -> tuple[float, float]:
    """(Verlet limit with the contact's damping, Hertz contact time), s, of the contact
    problem at ``dx``."""
    from ..dem import effective_modulus, hertz_contact_time, restitution_damping, verlet_dt_limit

    cfg = cfg or PowderConfig()
    m = MaterialConfig().density * math.pi * cfg.grain_diameter ** 3 / 6.0
    reff = 0.25 * dx  # rim and surface particles of radius dx / 2
    estar = effective_modulus(cfg)
    return (verlet_dt_limit(m, reff, estar, IMPACT_SPEED, restitution_damping(cfg.restitution)),
            hertz_contact_time(m, reff, estar, IMPACT_SPEED))


def contact_run(dx: float, ratio: float) -> dict:
    """The contact problem at ``dt = ratio x`` :func:`contact_limit`. Returns restitution
    (-), dt, limit (s), steps, ``diverged`` (the guard's message, or "") and ``message``
    ("" or why the rebound could not be measured)."""
    from ..dem import normal_impact

    cfg = PowderConfig()
    limit, tc = contact_limit(dx, cfg)
    dt = ratio * limit
    out = {"restitution": math.nan, "dt": dt, "limit": limit, "contact_time": tc,
           "steps": max(4, math.ceil(4.0 * tc / dt)), "diverged": "", "message": ""}
    try:
        res = normal_impact(cfg, MaterialConfig().density, IMPACT_SPEED,
                            surface_radius=0.5 * dx, dt=dt)
    except StabilityError as exc:
        out["diverged"] = str(exc)
    except RuntimeError as exc:
        out["message"] = str(exc)
    else:
        out["restitution"] = float(res["restitution"])
    return out


def contact_cell(dx: float, ratio: float, reference: dict | None = None) -> Cell:
    """A cell of the contact map (``reference``: :func:`contact_run` at the reference
    ratio). Diverged: the DEM's energy guard stopped it. A grain that does not come back
    (it passed into the surface particle) is inaccurate, with that message: no guard of
    the DEM sees it."""
    ref = reference or contact_run(dx, REFERENCE_RATIO["contact"])
    run = contact_run(dx, ratio)
    extra = {"restitution": run["restitution"], "restitution_reference": ref["restitution"],
             "dt_over_contact_time": run["dt"] / run["contact_time"]}
    if ref["message"] or ref["diverged"] or not 0.0 < ref["restitution"] <= 1.0:
        return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet", FAILED, math.nan,
                    CONTACT_BOUND, run["steps"],
                    f"the impact cannot be measured at the small step: "
                    f"{ref['message'] or ref['diverged'] or ref['restitution']}", extra)
    if run["diverged"]:
        return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet", DIVERGED, math.inf,
                    CONTACT_BOUND, run["steps"], run["diverged"], extra)
    e = run["restitution"]
    if not run["message"] and not math.isfinite(e):
        _classify(e, CONTACT_BOUND)  # a finished run with no finite answer: unseen divergence
    if run["message"] or e < 0.0:
        return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet", INACCURATE,
                    math.inf, CONTACT_BOUND, run["steps"],
                    "the grain did not come back: it passed into the surface particle "
                    f"(restitution {e:.3g}; no guard of the DEM sees this); time step dt = "
                    f"{run['dt']:.4e} s against the Verlet limit {run['limit']:.4e} s "
                    f"(ratio {ratio:.2f})", extra)
    err = _error("contact", run, ref, dx)
    return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet",
                _classify(err, CONTACT_BOUND), err, CONTACT_BOUND, run["steps"], "", extra)


# --------------------------------------------------------------------------- maps
_RUN = {"conduction": conduction_run, "flow": flow_run, "contact": contact_run}
_CELL = {"conduction": conduction_cell, "flow": flow_cell, "contact": contact_cell}


RATIOS = {"conduction": (0.25, 0.5, 0.9, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0),
          "flow": (0.25, 0.5, 0.9, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0),
          "contact": (0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9, 1.0, 1.1, 1.5, 2.0,
                      3.0)}
"""The map's ratios dt / limit (-) per integrator (the plant's contact step is 0.12 of its
limit, so that grid starts lower); :func:`column` adds the plant's own ratio."""

DXS = (14e-6, 10e-6, 7e-6, 5e-6, 3.5e-6)
"""The map's particle spacings (m): the ladder's, and the reference's 3.5 um."""


def plant_ratio(integrator: str, dx: float = 7e-6) -> float:
    """dt over the computed limit (-) that the plant's step rule gives ``integrator``."""
    if integrator == "contact":
        limit, tc = contact_limit(dx)
        return tc / PowderConfig().contact_steps / limit
    return PLANT_RATIO[integrator]


BOUNDS = {"conduction": CONDUCTION_BOUND, "flow": FLOW_BOUND, "contact": CONTACT_BOUND}


def column(integrator: str, dx: float, ratios) -> list[Cell]:
    """The cells of ``integrator`` at ``dx`` (m) for every ratio and the plant's own, on
    one reference run, itself checked against a run at half its step (within a tenth of
    the bound, else ``AssertionError``; the difference is ``reference_error`` in every
    cell's ``extra``)."""
    if integrator not in _CELL:
        raise ValueError(f"integrator={integrator!r}: one of {INTEGRATORS}")
    ratios = sorted({float(r) for r in ratios} | {round(plant_ratio(integrator, dx), 4)})
    if integrator == "flow" and _grain_too_coarse(dx):
        return [flow_cell(dx, r) for r in ratios]
    ref = _RUN[integrator](dx, REFERENCE_RATIO[integrator])
    finer = _RUN[integrator](dx, 0.5 * REFERENCE_RATIO[integrator])
    measurable = not (integrator == "contact" and (ref["message"] or ref["diverged"]))
    ref_err = _error(integrator, ref, finer, dx) if measurable else math.nan
    if measurable and not ref_err <= 0.1 * BOUNDS[integrator]:
        raise AssertionError(f"{integrator} at dx = {dx:g} m: the reference (ratio "
                             f"{REFERENCE_RATIO[integrator]}) differs from a run at half its "
                             f"step by {ref_err:.3g}, over a tenth of the bound")
    cells = [_CELL[integrator](dx, r, ref) for r in ratios]
    for c in cells:
        c.extra["reference_error"] = ref_err
    return cells


def boundary(cells: list[Cell]) -> dict:
    """Per dx, the largest ratio still stable below which every ratio is stable, and the
    smallest ratio that diverged (None where none did), from the cells of one integrator."""
    out = {}
    for dx in sorted({c.dx for c in cells}):
        col = sorted((c for c in cells if c.dx == dx), key=lambda c: c.ratio)
        last_stable = None
        for c in col:
            if c.status != STABLE:
                break
            last_stable = c.ratio
        diverged = [c.ratio for c in col if c.status == DIVERGED]
        out[dx] = {"stable_up_to": last_stable,
                   "first_diverged": min(diverged) if diverged else None}
    return out


__all__ = ["Cell", "INTEGRATORS", "RATIOS", "DXS", "STABLE", "INACCURATE", "DIVERGED", "FAILED",
           "REFERENCE_RATIO", "CONDUCTION_BOUND", "FLOW_BOUND", "CONTACT_BOUND", "column",
           "conduction_cell", "flow_cell", "contact_cell", "conduction_run", "flow_run",
           "contact_run", "contact_limit", "plant_ratio", "boundary"]
