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
* ``"failed"``: the problem itself cannot be posed or measured at that dx (the
  reason is given), independent of the step.

A finished run with a non-finite field would be a silent divergence; it raises
``AssertionError`` here, so a map that lists no such cell is the check that the
guards see every divergence on these problems.

The integrators, problems, limits and bounds:

* **conduction** (:mod:`lpbf_env.sph.integrator`, forward Euler on the enthalpy):
  a semi-infinite 304L body (the plant's k(T), cp(T) and latent heat) at 293 K whose
  base is stepped to 3000 K, so that it melts; 6 columns x 0.5 mm, run for 1.5 ms.
  Limit: :func:`lpbf_env.sph.stability.diffusion_dt_limit` (the Gershgorin bound of the
  monotone scheme over 293-6000 K); the plant takes 0.9 of it. Error: the largest
  temperature difference over the span (3000 - 293 K); bound :data:`CONDUCTION_BOUND`.
* **flow** (:mod:`lpbf_env.sph.flow`, the weakly compressible step): the molten
  40 um grain that meets the part (:func:`.fluid.molten_grain`, the plant's liquid
  and surface model), 10 us of its spreading. Limit: the binding one of
  :func:`lpbf_env.sph.stability.flow_dt_limits` at the start (acoustic at every dx
  here); the plant takes 1.0 of it. Error: the RMS distance of the liquid particles
  from their small-step positions, in dx; bound :data:`FLOW_BOUND`.
* **contact** (:mod:`lpbf_env.sph.dem`, velocity Verlet with Hertz contacts and
  Tsuji damping): a grain's rim particle (radius dx / 2) hitting a surface particle
  head-on at 0.5 m/s (:func:`lpbf_env.sph.dem.normal_impact`). Limit:
  :func:`lpbf_env.sph.dem.verlet_dt_limit`; the plant takes t_c / 20, 0.10 of it.
  Error: the restitution's relative difference; bound :data:`CONTACT_BOUND`. The
  guard: a damped contact cannot return the grain faster than it came (restitution
  above 1), the check :func:`lpbf_env.sph.dem.settle_layer` makes on a whole bed
  through its kinetic energy.

``scripts/studies/stability_map.py`` runs the grid and draws it; docs/plant.md reads it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...config import FluidConfig, MaterialConfig, PowderConfig
from ..integrator import NONFINITE, OK, TOO_COLD, TOO_HOT, advance_set
from ..stability import T_CAP, StabilityError, binding_limit, diffusion_dt_limit, divergence_message
from ..thermal import update_properties

INTEGRATORS = ("conduction", "flow", "contact")
STABLE, INACCURATE, DIVERGED, FAILED = "stable", "inaccurate", "diverged", "failed"

REFERENCE_RATIO = 0.05
"""dt over the limit of the small-step reference run (-)."""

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
"""dt over the limit that the plant takes (contact: t_c / 20 over the Verlet limit, set
by :func:`contact_limit`)."""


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


def _classify(error: float, bound: float) -> str:
    if not math.isfinite(error):
        raise AssertionError("a finished run returned a non-finite field: a divergence the "
                             "guard did not see")
    return STABLE if error <= bound else INACCURATE


# --------------------------------------------------------------------------- conduction
_SPAN = (293.0, 3000.0)


def conduction_run(dx: float, ratio: float, t_end: float = 1.5e-3, height: float = 0.5e-3,
                   n_cols: int = 6) -> dict:
    """The conduction problem of the module docstring at ``dt = ratio x limit`` (or the
    step that divides ``t_end`` evenly just below it). Returns T (K, every particle),
    dt, limit (s), steps, and ``message`` (the plant's divergence message, or "")."""
    from .thermal import block

    material = MaterialConfig()
    t0, t_wall = _SPAN
    parts, mat = block(n_cols, int(round(height / dx)), dx, 1.3, t0, t_wall, material)
    limit = diffusion_dt_limit(parts.max_row_sum_over_mass(), material, t0)
    n = max(1, math.ceil(t_end / (ratio * limit)))
    dt = t_end / n
    energy = np.zeros(3)
    trace = np.zeros((1, 5))
    status, bad, step, _ = advance_set(parts, mat, dt, n, 0.0, 0.0, 0.0, 0.0, 40e-6, 1e9, 0.0,
                                       0.0, t0, 0, 0, trace, 0, t0 - 50.0, T_CAP, 4, energy)
    message = ""
    if status != OK:
        what = {NONFINITE: "a non-finite temperature (K)",
                TOO_COLD: "temperature (K) below the coldest boundary minus 50 K",
                TOO_HOT: f"temperature (K) above the model's cap {T_CAP} K"}[status]
        message = divergence_message(step, step * dt, dt, limit, bad, parts.x[bad], parts.z[bad],
                                     float(parts.T[bad]), what)
    update_properties(parts.H, parts.kind, mat, parts.T, parts.k)
    return {"T": parts.T.copy(), "dt": dt, "limit": limit, "steps": int(step),
            "message": message}


def conduction_cell(dx: float, ratio: float, reference: dict | None = None) -> Cell:
    """A cell of the conduction map (``reference``: :func:`conduction_run` at the
    reference ratio, computed when not given)."""
    ref = reference or conduction_run(dx, REFERENCE_RATIO)
    run = conduction_run(dx, ratio)
    if run["message"]:
        return Cell("conduction", dx, ratio, run["dt"], run["limit"], "conduction", DIVERGED,
                    math.inf, CONDUCTION_BOUND, run["steps"], run["message"])
    err = float(np.max(np.abs(run["T"] - ref["T"])) / (_SPAN[1] - _SPAN[0]))
    return Cell("conduction", dx, ratio, run["dt"], run["limit"], "conduction",
                _classify(err, CONDUCTION_BOUND), err, CONDUCTION_BOUND, run["steps"])


# --------------------------------------------------------------------------- flow
def flow_run(dx: float, ratio: float, t_end: float = 10e-6) -> dict:
    """The flow problem of the module docstring at ``dt = ratio x`` the binding limit of
    the initial state. Returns the liquid's x, z (m), dt, limit (s), the limit's name,
    steps, peak speed (m/s) and ``message`` (the divergence message, or "")."""
    from ..flow import run
    from .fluid import molten_grain

    st = molten_grain(FluidConfig().surface_model, dx, wall_half=int(round(175e-6 / dx)))
    f = st.fields()
    fl = st.fluid
    st.a_max = float(np.sqrt(np.max(f["au"][fl] ** 2 + f["aw"][fl] ** 2)))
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
    if 40e-6 < 3.5 * dx:
        return Cell("flow", dx, ratio, math.nan, math.nan, "acoustic", FAILED, math.nan,
                    FLOW_BOUND, 0, f"a 40 um grain is {40e-6 / dx:.2f} dx across, under the "
                    "3.5 dx the thermo-fluid plant accepts")
    ref = reference or flow_run(dx, REFERENCE_RATIO)
    run = flow_run(dx, ratio)
    extra = {"v_max": run["v_max"]}
    if run["message"]:
        return Cell("flow", dx, ratio, run["dt"], run["limit"], run["limit_name"], DIVERGED,
                    math.inf, FLOW_BOUND, run["steps"], run["message"], extra)
    err = float(np.sqrt(np.mean((run["x"] - ref["x"]) ** 2 + (run["z"] - ref["z"]) ** 2)) / dx)
    return Cell("flow", dx, ratio, run["dt"], run["limit"], run["limit_name"],
                _classify(err, FLOW_BOUND), err, FLOW_BOUND, run["steps"], "", extra)


# --------------------------------------------------------------------------- contact
IMPACT_SPEED = 0.5
"""m/s, the contact problem's impact speed (a grain falling about 13 mm; the bed's
grains fall less, and the restitution of the damped Hertz law does not depend on it)."""


def contact_limit(dx: float, cfg: PowderConfig | None = None) -> tuple[float, float]:
    """(Verlet limit, Hertz contact time), s, of the contact problem at ``dx``."""
    from ..dem import effective_modulus, hertz_contact_time, verlet_dt_limit

    cfg = cfg or PowderConfig()
    m = MaterialConfig().density * math.pi * cfg.grain_diameter ** 3 / 6.0
    reff = 0.25 * dx  # rim and surface particles of radius dx / 2
    estar = effective_modulus(cfg)
    return (verlet_dt_limit(m, reff, estar, IMPACT_SPEED),
            hertz_contact_time(m, reff, estar, IMPACT_SPEED))


def contact_run(dx: float, ratio: float) -> dict:
    """The contact problem at ``dt = ratio x`` :func:`contact_limit`. Returns restitution
    (-), dt, limit (s), steps and ``message`` ("" or why the run could not be measured)."""
    from ..dem import normal_impact

    cfg = PowderConfig()
    limit, tc = contact_limit(dx, cfg)
    dt = ratio * limit
    try:
        res = normal_impact(cfg, MaterialConfig().density, IMPACT_SPEED,
                            surface_radius=0.5 * dx, dt=dt)
    except RuntimeError as exc:
        return {"restitution": math.nan, "dt": dt, "limit": limit, "contact_time": tc,
                "steps": 0, "message": str(exc)}
    return {"restitution": float(res["restitution"]), "dt": dt, "limit": limit,
            "contact_time": tc, "steps": max(4, math.ceil(4.0 * tc / dt)), "message": ""}


def contact_cell(dx: float, ratio: float, reference: dict | None = None) -> Cell:
    """A cell of the contact map (``reference``: :func:`contact_run` at the reference
    ratio)."""
    ref = reference or contact_run(dx, REFERENCE_RATIO)
    run = contact_run(dx, ratio)
    extra = {"restitution": run["restitution"], "restitution_reference": ref["restitution"],
             "dt_over_contact_time": run["dt"] / run["contact_time"]}
    if ref["message"] or not 0.0 < ref["restitution"] <= 1.0:
        from ..grains import rim_particles

        rim = rim_particles(20e-6, dx)
        why = f"; {ref['message']}" if ref["message"] else ""
        return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet", FAILED, math.nan,
                    CONTACT_BOUND, run["steps"],
                    f"the head-on impact is not posed: the 40 um grain's rim has "
                    f"{rim.shape[0]} particles at this dx and none on its axis, so it lands "
                    f"astride the surface particle and slips off it (restitution at the "
                    f"small step {ref['restitution']:.3g}{why})", extra)
    e = run["restitution"]
    if run["message"] or not math.isfinite(e) or e > 1.0 or e < 0.0:
        what = (f"restitution {e:.4g} > 1, the damped contact gave energy" if e > 1.0 else
                "the grain did not rebound: it passed into the surface")
        return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet", DIVERGED, math.inf,
                    CONTACT_BOUND, run["steps"],
                    f"contact diverged: {what}; time step dt = {run['dt']:.4e} s against the "
                    f"Verlet limit {run['limit']:.4e} s (ratio {ratio:.2f})", extra)
    err = abs(e - ref["restitution"]) / ref["restitution"]
    return Cell("contact", dx, ratio, run["dt"], run["limit"], "verlet",
                _classify(err, CONTACT_BOUND), err, CONTACT_BOUND, run["steps"], "", extra)


# --------------------------------------------------------------------------- maps
_RUN = {"conduction": conduction_run, "flow": flow_run, "contact": contact_run}
_CELL = {"conduction": conduction_cell, "flow": flow_cell, "contact": contact_cell}


RATIOS = {"conduction": (0.25, 0.5, 0.9, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0),
          "flow": (0.25, 0.5, 0.9, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0),
          "contact": (0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0)}
"""The map's ratios dt / limit (-) per integrator (the plant's contact step is 0.10 of its
limit, so that grid starts lower)."""

DXS = (14e-6, 10e-6, 7e-6, 5e-6, 3.5e-6)
"""The map's particle spacings (m): the ladder's, and the reference's 3.5 um."""


def plant_ratio(integrator: str, dx: float = 7e-6) -> float:
    """dt over the computed limit (-) that the plant's step rule gives ``integrator``."""
    if integrator == "contact":
        limit, tc = contact_limit(dx)
        return tc / PowderConfig().contact_steps / limit
    return PLANT_RATIO[integrator]


def column(integrator: str, dx: float, ratios) -> list[Cell]:
    """The cells of ``integrator`` at ``dx`` (m) for every ratio, on one reference run."""
    if integrator not in _CELL:
        raise ValueError(f"integrator={integrator!r}: one of {INTEGRATORS}")
    if integrator == "flow" and 40e-6 < 3.5 * dx:
        return [flow_cell(dx, float(r)) for r in ratios]
    ref = _RUN[integrator](dx, REFERENCE_RATIO)
    return [_CELL[integrator](dx, float(r), ref) for r in ratios]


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
