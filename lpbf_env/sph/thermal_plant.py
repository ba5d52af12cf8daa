"""The thermal fidelity's driver: powder -> scan -> cool -> measure, layer after layer.

:class:`ThermalPlant` knows nothing of Gymnasium: it takes a power profile
(W, one value per control segment) and returns a :class:`LayerResult` with the
melt pool traces, the scheduling parameter theta, the energy balance and the
wall time of each phase.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .. import budget
from ..config import PlantConfig
from ..geometry import Geometry, make_geometry
from ..threads import ThreadPolicy
from .dem import Bed
from .fusion import (
    BED_SOLID_FRACTION,
    close_layer,
    column_tops,
    part_region,
    porosity,
    remelt_depth,
    unmelted_fraction,
)
from .integrator import (
    E_BASE_PLATE,
    E_LASER,
    E_LOSSES,
    N_ENERGY,
    NONFINITE,
    OK,
    TOO_COLD,
    TOO_HOT,
    advance_set,
)
from .melt_pool import melt_pool_liquidus, melt_pool_sample, surface_temperature
from .particles import ParticleSet
from .powder import deposit, recoat_plane
from .stability import (
    T_CAP,
    StabilityError,
    diffusion_dt_limit,
    divergence_message,
    laser_dt_limit,
)
from .thermal import (
    FIXED,
    MAT_HL,
    POWDER,
    SOLID,
    enthalpy,
    fraction_of_fluid,
    material_array,
    update_properties,
)

# The guard's lower bound: by the maximum principle of a stable step no
# temperature falls below the coldest boundary; 50 K of slack covers round-off.
_COLD_SLACK = 50.0
_CHECK_EVERY = 4
# particle-neighbour updates per Numba call of a laser-off stretch (about 0.1-0.5 s): the
# Python loop between two calls lets Ctrl-C (KeyboardInterrupt) through
_CHUNK_WORK = 2e8


SUB_PHASES = ("conduction", "flow", "rebinning", "segment_measures")
"""What ``LayerResult.timings`` breaks the scan and cooling phases into (wall s):
the thermal kernels (conduction, source, losses, trace), the flow of the melt
(thermo-fluid: gathering the flow set, its steps, scattering back), re-binning the
moved particles (thermo-fluid) and the melt pool measures at each segment's end."""


@dataclass
class LayerResult:
    """What one printed layer produced. SI units throughout.

    ``depth``, ``length``, ``peak_temperature`` (shape (N,)) are sampled at the
    end of each control segment i (the LPV state x^{i+1}); ``trace`` holds the
    same quantities at the finer rate ``trace_every`` over scan and cooling,
    columns (t s from layer start, depth m, length m, peak temperature K, beam x m).
    ``depth`` and ``length`` are the measure selected by
    ``ProcessConfig.melt_pool_measure``; both measures are kept beside them:
    ``depth_box``/``length_box`` (bounding box of the fully molten particles, the
    paper's) and ``depth_liquidus``/``length_liquidus`` (liquidus crossing
    interpolated between particles), see :mod:`.melt_pool`. What the layer fused
    (:mod:`.fusion`): ``remelt_depth`` (N,), m, how far below the previous layer's top
    the metal fully melted, mean over each segment's columns (0 where the laser was
    off); ``unmelted_fraction`` (-), the share of the part below its top that was never
    fully molten (cumulative over the part); ``porosity`` (-), a lower bound of the part's
    void share, from the loose powder it holds. ``extras`` holds what
    a fidelity adds (the thermo-fluid one: flow steps by limit, peak speed, share
    of particles in the flow). ``timings``: wall seconds of the phases powder, scan,
    cool, measure and their ``total``; within scan and cooling, by what they did
    (:data:`SUB_PHASES`: conduction, flow, rebinning, segment_measures); and
    ``threads``, the Numba threads of the layer's last kernel call (a count, chosen by
    :mod:`lpbf_env.threads`).
    """

    layer: int
    mask: np.ndarray
    power: np.ndarray
    depth: np.ndarray
    length: np.ndarray
    peak_temperature: np.ndarray
    theta: float
    surface_temperature_end_of_scan: float
    theta_next: float
    trace: np.ndarray
    energy_balance: dict
    timings: dict
    n_particles: int
    n_steps: int
    dt: float
    depth_box: np.ndarray | None = None
    length_box: np.ndarray | None = None
    depth_liquidus: np.ndarray | None = None
    length_liquidus: np.ndarray | None = None
    remelt_depth: np.ndarray | None = None
    unmelted_fraction: float = float("nan")
    porosity: float = float("nan")
    extras: dict = field(default_factory=dict)

    @property
    def mean_depth(self) -> float:
        """Mean depth (m) over the laser-on segments (0 if the laser stayed off)."""
        return float(self.depth[self.mask].mean()) if self.mask.any() else 0.0

    @property
    def mean_length(self) -> float:
        """Mean length (m) over the laser-on segments."""
        return float(self.length[self.mask].mean()) if self.mask.any() else 0.0


class ThermalPlant:
    """The thermal fidelity: fixed SPH particles, enthalpy conduction, laser, losses.

    Usage::

        plant = ThermalPlant(make_config(n_layers=3))
        theta = plant.reset(seed=0)
        result = plant.print_layer(np.full(40, 125.0))
    """

    #: the particle container this fidelity integrates (a fidelity with moving
    #: particles substitutes its own, see :mod:`.moving_particles`)
    particle_class = ParticleSet
    #: a particle plant: checkpoints, VTK and the field image exist (the surrogate
    #: fidelity has none)
    has_particles = True
    #: info entries of the env this fidelity does not compute (none)
    unmodelled: tuple[str, ...] = ()

    def __init__(self, cfg: PlantConfig, geometry: Geometry | None = None,
                 limits: budget.WorkLimits | dict | None = None, threads: int | str = "auto"):
        if not isinstance(cfg, PlantConfig):
            raise TypeError(f"cfg must be a PlantConfig, got {type(cfg).__name__}")
        # the work of a layer is bounded before anything is built (lpbf_env.budget)
        self.limits = budget.resolve_limits(limits)
        # Numba threads: measured free cores (lpbf_env.threads); results do not depend on it
        self.threads = ThreadPolicy(threads)
        self._neighbours = budget.check(cfg, self.limits).neighbours
        self.cfg = cfg
        p = cfg.process
        self.geometry = geometry or make_geometry(p.geometry, p.n_layers, p.n_controls)
        self.mat = material_array(cfg.material, p.ambient_temperature)
        self.particles: ParticleSet | None = None
        self.layer = 0
        self.theta = float("nan")
        self.time = 0.0
        self._rng = np.random.default_rng()
        self._dt_limit = float("nan")
        self._last_columns: np.ndarray | None = None
        self._clock = dict.fromkeys(SUB_PHASES, 0.0)

    # ------------------------------------------------------------------ setup
    def reset(self, seed: int | np.random.SeedSequence | None = None) -> float:
        """Lay the substrate and base plate; return theta of layer 0 (K)."""
        cfg, p, r = self.cfg, self.cfg.process, self.cfg.resolution
        self._rng = np.random.default_rng(seed)
        dx = r.dx
        ncol = int(round(p.track_length / dx))
        nsub = int(round(p.substrate_height / dx))
        parts = self.particle_class(dx=dx, h=r.h, z0=-nsub * dx)
        cols = np.arange(ncol)
        base_iz = np.arange(-r.base_rows, 0)
        sub_iz = np.arange(nsub)
        parts.add(np.repeat(cols, base_iz.size), np.tile(base_iz, ncol), FIXED, -1,
                  float(enthalpy(p.base_plate_temperature, self.mat)), cfg.material.density)
        parts.add(np.repeat(cols, nsub), np.tile(sub_iz, ncol), SOLID, -1,
                  float(enthalpy(p.ambient_temperature, self.mat)), cfg.material.density)
        parts.rebuild()
        self.particles = parts
        self.layer = 0
        self.time = 0.0
        self.recoat_level = 0.0  # z (m) of the recoater plane; the substrate top is z = 0
        self.beds = []  # the settled DEM beds of the layers printed (rainfall powder)
        self._update_dt()
        update_properties(parts.H, parts.kind, self.mat, parts.T, parts.k)
        self._last_columns = np.ones(ncol, dtype=bool)
        self.theta = surface_temperature(parts.T, parts.col_ptr, parts.kind, self._last_columns)
        return self.theta

    def _stability_limit(self) -> float:
        """Explicit step limit (s) of the current particles: conduction and laser."""
        cfg = self.cfg
        t_min = min(cfg.process.ambient_temperature, cfg.process.base_plate_temperature)
        return min(diffusion_dt_limit(self.particles.max_row_sum_over_mass(), cfg.material,
                                      t_min),
                   laser_dt_limit(cfg.laser.beam_radius, cfg.process.scan_speed))

    def _update_dt(self) -> None:
        cfg = self.cfg
        limit = self._stability_limit()
        self._dt_limit = limit
        seg = cfg.process.segment_time
        forced = cfg.resolution.dt
        if forced is not None:
            if forced <= 0 or not math.isfinite(forced):
                raise ValueError(f"forced dt={forced} s must be positive and finite")
            if cfg.resolution.check_stability and forced > limit:
                raise StabilityError(
                    f"forced time step dt = {forced:.4e} s exceeds the explicit stability "
                    f"limit {limit:.4e} s (ratio {forced / limit:.2f}); lower dt or set "
                    "check_stability=False to run anyway under the divergence guard"
                )
            n_seg = max(1, int(round(seg / forced)))
        else:
            n_seg = max(1, math.ceil(seg / (cfg.resolution.dt_safety * limit)))
        self.n_seg_steps = n_seg
        self.dt = seg / n_seg
        cool = cfg.process.cooling_time / self.dt
        stride = cfg.resolution.trace_every / self.dt
        # counts capped before int(): a float past 2**63 has no integer to round to
        cap = 1e18
        self.n_cool_steps = max(1, int(round(min(cool, cap))))
        self.trace_stride = max(1, int(round(min(stride, cap))))
        budget.check_thermal_steps(cfg, self.limits, self.n_seg_steps, self.n_cool_steps,
                                   self.trace_stride, self.particles.n, self._neighbours,
                                   self.dt, where=f"layer {self.layer}: ")

    @property
    def dt_limit(self) -> float:
        """Explicit stability limit (s) of the current particle set."""
        return self._dt_limit

    @property
    def n_layers(self) -> int:
        return self.geometry.n_layers

    @property
    def ready(self) -> bool:
        """True once :meth:`reset` has built the particles."""
        return self.particles is not None

    @property
    def done(self) -> bool:
        return self.layer >= self.n_layers

    def next_mask(self) -> np.ndarray:
        """Laser-on set of the layer to print next (all False once the part is done)."""
        if self.done:
            return np.zeros(self.cfg.process.n_controls, dtype=bool)
        return self.geometry.mask(self.layer).copy()

    def _deposit_powder(self) -> float:
        """Lay the powder of the current layer (consolidated-equivalent rows per
        lattice column); return the enthalpy it brings in (J/m)."""
        cfg, p, parts = self.cfg, self.cfg.process, self.particles
        level = recoat_plane(self.recoat_level, self.layer, p.layer_thickness, cfg.powder)
        top_iz = parts.iz[parts.top_idx]
        gap = level - (parts.z[parts.top_idx] + 0.5 * parts.dx)
        rows, bed = deposit(self._rng, parts, gap, level, self.layer, p.track_length,
                            cfg.powder, cfg.material.density, self.limits.max_dem_steps)
        self.recoat_level = level  # only once the layer's powder exists
        if bed is not None:
            self.beds.append(bed)
        new_ix = np.repeat(np.arange(rows.size), rows)
        new_iz = np.concatenate([top_iz[c] + 1 + np.arange(rows[c]) for c in range(rows.size)])
        h_powder = float(enthalpy(p.ambient_temperature, self.mat))
        parts.add(new_ix, new_iz, POWDER, self.layer, h_powder, cfg.material.density)
        parts.rebuild()
        return h_powder * cfg.material.density * parts.dx ** 2 * new_ix.size

    def _begin_layer(self) -> None:
        """Reset the per-layer bookkeeping of what a fidelity adds (none here)."""

    def _extra_balance(self) -> dict:
        """Energy (J/m) a fidelity moves into H beyond laser, losses and base plate
        during the layer, by name, with its total under ``"heat_sources"``; and
        anything else the balance should report. The thermal fidelity has none."""
        return {"heat_sources": 0.0}

    def _layer_extras(self) -> dict:
        """Per-layer statistics a fidelity adds to :attr:`LayerResult.extras`."""
        return {}

    # ---------------------------------------------------------------- one layer
    def print_layer(self, power: np.ndarray) -> LayerResult:
        """Deposit powder, scan with ``power`` (W, shape (N,)), cool, measure.

        Power where the laser is off is set to 0. Raises ``ValueError`` on a
        profile of the wrong shape or with non-finite values (state untouched)
        and :class:`StabilityError` if the run diverges.
        """
        if self.particles is None:
            raise RuntimeError("call reset() before print_layer()")
        if self.done:
            raise RuntimeError(f"all {self.n_layers} layers are printed; call reset()")
        cfg, p = self.cfg, self.cfg.process
        power = real_array(power, "power")
        if power.shape != (p.n_controls,):
            raise ValueError(f"power must have shape ({p.n_controls},), got {power.shape}")
        if not np.all(np.isfinite(power)):
            raise ValueError("power contains non-finite values")
        if np.any(power < 0):
            raise ValueError("power must be non-negative")
        mask = self.geometry.mask(self.layer)
        applied = np.where(mask, power, 0.0)
        theta = self.theta
        timings = {}
        # wall seconds inside the scan and cooling phases, by what they did
        self._clock = dict.fromkeys(SUB_PHASES, 0.0)

        # 1. powder
        t0 = time.perf_counter()
        parts = self.particles
        free = parts.kind != FIXED
        e_start = float(np.dot(parts.mass[free], parts.H[free]))
        # the part's top before the layer's powder, from which the remelt depth is measured
        z_prev = column_tops(parts.col_ptr, parts.z, parts.kind, parts.dx)
        self._begin_layer()
        e_powder = self._deposit_powder()
        parts = self.particles
        self._update_dt()
        timings["powder"] = time.perf_counter() - t0

        # 2. scan
        t0 = time.perf_counter()
        n_trace = (p.n_controls * self.n_seg_steps + self.n_cool_steps) // self.trace_stride + 2
        trace = np.zeros((n_trace, 5))
        tpos = 0
        energy = np.zeros(N_ENERGY)
        depth = np.zeros(p.n_controls)
        length = np.zeros(p.n_controls)
        depth_liq = np.zeros(p.n_controls)
        length_liq = np.zeros(p.n_controls)
        peak = np.zeros(p.n_controls)
        step = 0
        seg_t = p.segment_time
        for i in range(p.n_controls):
            q = cfg.laser.line_power(applied[i])
            tpos, step = self._advance(self.n_seg_steps, i * seg_t, i * seg_t * p.scan_speed, q,
                                       step, trace, tpos, energy)
            t_measure = time.perf_counter()
            d, l, tp = melt_pool_sample(parts.H, self.mat, parts.ix, parts.iz, parts.kind)
            depth[i], length[i], peak[i] = d * parts.dx, l * parts.dx, tp
            dl, ll = melt_pool_liquidus(parts.H, self.mat, self.mat[MAT_HL], parts.ix, parts.iz,
                                        parts.kind, parts.z, parts.z0, parts.dx)
            depth_liq[i], length_liq[i] = dl * parts.dx, ll * parts.dx
            self._clock["segment_measures"] += time.perf_counter() - t_measure
            if self.segment_callback is not None:
                self.segment_callback(i)
        update_properties(parts.H, parts.kind, self.mat, parts.T, parts.k)
        cols = parts.column_of_segment(p.track_length, p.n_controls)
        columns = mask[cols] if mask.any() else self._last_columns
        t_end_scan = surface_temperature(parts.T, parts.col_ptr, parts.kind, columns)
        timings["scan"] = time.perf_counter() - t0

        # 3. cool
        t0 = time.perf_counter()
        tpos, step = self._advance(self.n_cool_steps, p.scan_time, p.track_length, 0.0, step,
                                   trace, tpos, energy)
        timings["cool"] = time.perf_counter() - t0

        # 4. measure
        t0 = time.perf_counter()
        update_properties(parts.H, parts.kind, self.mat, parts.T, parts.k)
        self._last_columns = columns
        self.theta = surface_temperature(parts.T, parts.col_ptr, parts.kind, columns)
        free = parts.kind != FIXED
        e_end = float(np.dot(parts.mass[free], parts.H[free]))
        e_expected = float(np.sum([cfg.laser.line_power(u) for u in applied]) * seg_t)
        balance = {
            "laser_input": float(energy[E_LASER]),
            "laser_expected": e_expected,
            "surface_losses": float(energy[E_LOSSES]),
            "base_plate": float(energy[E_BASE_PLATE]),
            "powder_added": e_powder,
            "internal_change": e_end - e_start,
        }
        # the part of the beam beyond the ends of the track never enters the part
        balance["beam_off_part"] = e_expected - float(energy[E_LASER])
        residual = (balance["internal_change"] - e_powder) - (
            energy[E_LASER] - energy[E_LOSSES] - energy[E_BASE_PLATE])
        extra = self._extra_balance()
        balance.update(extra)
        residual -= extra["heat_sources"]
        balance["residual"] = float(residual)
        scale = energy[E_LASER] if energy[E_LASER] > 0 else max(abs(e_start), 1e-300)
        balance["relative_residual"] = float(abs(residual) / scale)
        trace = trace[:tpos].copy()
        trace[:, 1:3] *= parts.dx
        fused = self._fusion(z_prev, mask, cols)
        timings["measure"] = time.perf_counter() - t0
        timings["total"] = sum(timings.values())
        timings.update(self._clock)
        timings["threads"] = float(self.threads.current)
        liquidus = p.melt_pool_measure == "liquidus"
        result = LayerResult(
            layer=self.layer, mask=mask.copy(), power=applied,
            depth=(depth_liq if liquidus else depth).copy(),
            length=(length_liq if liquidus else length).copy(),
            depth_box=depth, length_box=length, depth_liquidus=depth_liq,
            length_liquidus=length_liq,
            peak_temperature=peak, theta=theta, surface_temperature_end_of_scan=t_end_scan,
            theta_next=self.theta, trace=trace, energy_balance=balance, timings=timings,
            n_particles=parts.n, n_steps=step, dt=self.dt, extras=self._layer_extras(),
            **fused,
        )
        self.layer += 1
        self.time += p.scan_time + p.cooling_time
        return result

    def _fusion(self, z_prev: np.ndarray, mask: np.ndarray, seg: np.ndarray) -> dict:
        """What the layer fused (:mod:`.fusion`), measured when it ends: the remelt depth
        per segment (m) from the columns' tops before the layer ``z_prev`` (m), ``seg``
        the control segment of each column; then the layer is closed (its fully molten
        particles record it in ``melted``), and the unmelted fraction and porosity of the
        part are taken."""
        parts = self.particles
        remelt, _ = remelt_depth(parts.col_ptr, parts.z, parts.kind, parts.dx, z_prev, seg,
                                 mask)
        close_layer(parts.kind, parts.melted, self.layer)
        lit = np.array([self.geometry.mask(k)[seg] for k in range(self.layer + 1)])
        region = part_region(parts.col_ptr, parts.z, parts.kind, parts.layer, parts.dx, lit)
        return {"remelt_depth": remelt,
                "unmelted_fraction": unmelted_fraction(parts.mass, parts.melted, region),
                "porosity": porosity(parts.mass, parts.kind, region, self.cfg.material.density,
                                     self._bed_solid_fraction())}

    def _bed_solid_fraction(self) -> float:
        """Solid fraction (-) of the loose powder, for the porosity estimate: the rainfall
        bed's random close packing, or the packing model's mean coverage pi / 4
        (:mod:`.powder`)."""
        pw = self.cfg.powder
        return BED_SOLID_FRACTION if pw.model == "rainfall" else pw.coverage * math.pi / 4.0

    def advance(self, n_steps: int, line_power: float, x0: float = 0.0) -> dict:
        """Advance the current particles ``n_steps`` steps of :attr:`dt` (s) under a beam of
        line power ``line_power`` (W/m) that starts at ``x0`` (m) and moves at the scan
        speed, through the fidelity's own step (the one :meth:`print_layer` scans and cools
        with: for the thermo-fluid fidelity, conduction and flow together), outside any
        layer (no powder, no trace kept, the layer counter unchanged).

        Returns the energy terms of the stretch (J/m): ``laser_input``,
        ``surface_losses``, ``base_plate``, ``internal_change`` (of the free particles) and
        the fidelity's entries of the layer balance (:meth:`_extra_balance`, its heat
        sources under ``heat_sources``), and ``residual``, the thermal balance
        internal change - (laser - losses - base plate) - heat sources.
        """
        if self.particles is None:
            raise RuntimeError("call reset() before advance()")
        if not (isinstance(n_steps, int | np.integer) and n_steps >= 1):
            raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
        if not (math.isfinite(line_power) and line_power >= 0.0):
            raise ValueError(f"line_power={line_power} W/m must be finite and >= 0")
        parts = self.particles
        free = parts.kind != FIXED
        e_start = float(np.dot(parts.mass[free], parts.H[free]))
        self._begin_layer()
        energy = np.zeros(N_ENERGY)
        trace = np.zeros((int(n_steps) // self.trace_stride + 2, 5))
        self._advance(int(n_steps), 0.0, float(x0), float(line_power), 0, trace, 0, energy)
        parts = self.particles
        free = parts.kind != FIXED
        out = {"laser_input": float(energy[E_LASER]), "surface_losses": float(energy[E_LOSSES]),
               "base_plate": float(energy[E_BASE_PLATE]),
               "internal_change": float(np.dot(parts.mass[free], parts.H[free])) - e_start}
        out.update(self._extra_balance())
        out["residual"] = (out["internal_change"]
                           - (out["laser_input"] - out["surface_losses"] - out["base_plate"])
                           - out["heat_sources"])
        return out

    def _laser_heights(self) -> np.ndarray | None:
        """Heights (m) the Beer-Lambert source measures depth from; None: particle z."""
        return None

    def _advance(self, n_steps, t0, x0, line_power, step, trace, tpos, energy, fresh=False):
        """``n_steps`` thermal steps of ``self.dt`` from time ``t0`` (s), beam at ``x0`` (m);
        ``fresh``: the particles' T, k and kind are those of their H already
        (:func:`.integrator.advance`).

        With the laser off the stretch runs in chunks of about ``_CHUNK_WORK``
        particle-neighbour updates, so that Ctrl-C is handled between two Numba calls;
        the physics is that of one call (the source deposits nothing), and the trace
        times and beam positions of each chunk are rewritten with the one-call
        expressions t0 + s dt + dt and x0 + v (s + 1) dt (s counted from the stretch's
        start), so the results are bit-identical."""
        per_call = max(1, int(_CHUNK_WORK / max(1.0, self.particles.n * self._neighbours)))
        if line_power > 0.0 or n_steps <= per_call:
            return self._advance_call(n_steps, t0, x0, line_power, step, trace, tpos, energy,
                                      fresh)
        speed, dt, stride = self.cfg.process.scan_speed, self.dt, self.trace_stride
        done = 0
        while done < n_steps:
            n = min(per_call, n_steps - done)
            row0 = tpos
            tpos, step_end = self._advance_call(n, t0 + done * dt, x0 + done * dt * speed,
                                                line_power, step, trace, tpos, energy,
                                                fresh or done > 0)
            if tpos > row0:  # the steps g with (g + 1) % stride == 0, in order
                g = np.arange(step, step + n)
                s = (g[(g + 1) % stride == 0][:tpos - row0] - (step - done)).astype(np.float64)
                trace[row0:tpos, 0] = (t0 + s * dt) + dt
                trace[row0:tpos, 4] = x0 + speed * (s + 1.0) * dt
            step = step_end
            done += n
        return tpos, step

    def _advance_call(self, n_steps, t0, x0, line_power, step, trace, tpos, energy,
                      fresh=False):
        parts, cfg = self.particles, self.cfg
        self.threads.apply()
        t_call = time.perf_counter()
        t_amb = cfg.process.ambient_temperature
        t_lo = min(t_amb, cfg.process.base_plate_temperature) - _COLD_SLACK
        status, bad, gstep, tpos = advance_set(
            parts, self.mat, self.dt, n_steps, t0, x0, cfg.process.scan_speed, line_power,
            cfg.laser.beam_radius, cfg.laser.extinction, cfg.material.emissivity,
            cfg.material.h_convection, t_amb, self.trace_stride, step, trace, tpos, t_lo, T_CAP,
            _CHECK_EVERY, energy, z_laser=self._laser_heights(), fresh=fresh)
        if status != OK:
            what = {NONFINITE: "a non-finite temperature (K)",
                    TOO_COLD: f"temperature (K) below the coldest boundary minus {_COLD_SLACK} K",
                    TOO_HOT: f"temperature (K) above the model's cap {T_CAP} K"}[status]
            msg = divergence_message(gstep, t0 + (gstep - step) * self.dt, self.dt,
                                     self._dt_limit, bad, parts.x[bad], parts.z[bad],
                                     float(parts.T[bad]), what)
            raise StabilityError(f"layer {self.layer}: {msg}")
        self._clock["conduction"] += time.perf_counter() - t_call
        return tpos, gstep

    # ------------------------------------------------------------------- views
    def field(self) -> dict:
        """Current field on the lattice: ix, iz (int), x, z (m), T (K), fof (-), kind."""
        parts = self.particles
        update_properties(parts.H, parts.kind, self.mat, parts.T, parts.k)
        fof = np.array([fraction_of_fluid(h, self.mat) for h in parts.H])
        return {"ix": parts.ix.copy(), "iz": parts.iz.copy(), "x": parts.x.copy(),
                "z": parts.z.copy(), "T": parts.T.copy(), "fof": fof, "kind": parts.kind.copy()}

    # -------------------------------------------------------------- checkpoints
    # attributes that the configuration rebuilds (an env made with the same
    # configuration has them already), hence not part of the saved state; and the
    # observer called after each scan segment (VTK export), which is not state
    _CONFIG_STATE = ("cfg", "geometry", "mat", "segment_callback", "limits", "_neighbours",
                     "threads", "_clock")
    segment_callback = None

    def get_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """The plant's whole state between two layers: (arrays, JSON-able scalars).

        What it holds is fixed by :data:`lpbf_env.checkpoint.STATE_SCHEMA` for the
        fidelity: the particle set's arrays (under ``particles/``) and scalars, the
        plant's arrays (under ``plant/``) and scalars, its numpy ``Generator`` s as their
        ``bit_generator.state``, and its lists of settled DEM :class:`~.dem.Bed` as their
        arrays (under ``beds/plant/<name>/<i>/``) and statistics. An attribute outside the
        schema and the configuration (``_CONFIG_STATE``) raises ``TypeError`` naming it,
        so a fidelity cannot add state that a checkpoint would miss.
        """
        from ..checkpoint import BED_ARRAYS, STATE_SCHEMA

        if self.particles is None:
            raise RuntimeError("call reset() before taking the plant's state")
        sch = STATE_SCHEMA[self.cfg.fidelity]
        arrays: dict[str, np.ndarray] = {}
        scalars: dict = {"particles": {}, "plant": {}, "generators": {}, "beds": {}}
        for prefix, holder, array_names, scalar_names, other in (
                ("particles", self.particles, sch.particle_arrays, sch.particle_scalars, ()),
                ("plant", self, sch.plant_arrays, sch.plant_scalars,
                 sch.generators + sch.bed_lists)):
            attrs = {name: value for name, value in vars(holder).items()
                     if holder is not self or name not in self._CONFIG_STATE + ("particles",)}
            known = set(array_names) | set(scalar_names) | set(other)
            for name in sorted(set(attrs) - known):
                raise TypeError(f"{prefix} attribute {name!r} of type "
                                f"{type(attrs[name]).__name__} has no checkpoint form (not in "
                                f"lpbf_env.checkpoint.STATE_SCHEMA[{self.cfg.fidelity!r}])")
            missing = sorted(known - set(attrs))
            if missing:
                raise RuntimeError(f"{prefix} lacks the state {missing}")
            for name in array_names:
                arrays[f"{prefix}/{name}"] = attrs[name]
            for name in scalar_names:
                value = attrs[name]
                scalars[prefix][name] = value.item() if isinstance(value, np.generic) else value
        for name in sch.generators:
            scalars["generators"][f"plant/{name}"] = getattr(self, name).bit_generator.state
        for name in sch.bed_lists:
            beds = getattr(self, name)
            scalars["beds"][f"plant/{name}"] = [b.stats for b in beds]
            for i, bed in enumerate(beds):
                for f in BED_ARRAYS:
                    arrays[f"beds/plant/{name}/{i}/{f}"] = getattr(bed, f)
        return arrays, scalars

    def set_state(self, arrays: dict[str, np.ndarray], scalars: dict) -> None:
        """Restore a state of :meth:`get_state` (taken from a plant of the same
        configuration). Everything is checked against
        :data:`lpbf_env.checkpoint.STATE_SCHEMA` before anything is changed (exactly its
        names; each array's dtype, shape and values; each scalar's type and range; the
        generators' form): on a ``ValueError`` (naming the entry) the plant is as it was.
        Only the attributes of the schema are set."""
        from ..checkpoint import (
            BED_ARRAYS,
            STATE_SCHEMA,
            generator_from_state,
            validate_plant_state,
        )

        validate_plant_state(arrays, scalars, self.cfg)
        sch = STATE_SCHEMA[self.cfg.fidelity]
        given = scalars["particles"]
        parts = self.particle_class(**{k: given[k] for k in ("dx", "h", "z0")})
        for name in sch.particle_scalars:
            setattr(parts, name, given[name])
        for name in sch.particle_arrays:
            setattr(parts, name, arrays[f"particles/{name}"])
        rngs = {name: generator_from_state(scalars["generators"][f"plant/{name}"],
                                           f"plant/{name}") for name in sch.generators}
        beds = {name: [Bed(**{f: arrays[f"beds/plant/{name}/{i}/{f}"] for f in BED_ARRAYS},
                           stats=dict(st))
                       for i, st in enumerate(scalars["beds"][f"plant/{name}"])]
                for name in sch.bed_lists}
        # validated: from here on the plant changes
        self.particles = parts
        for name in sch.plant_arrays:
            setattr(self, name, arrays[f"plant/{name}"])
        for name in sch.plant_scalars:
            setattr(self, name, scalars["plant"][name])
        for name, value in beds.items():
            setattr(self, name, value)
        for name, gen in rngs.items():
            setattr(self, name, gen)


def real_array(values, name: str) -> np.ndarray:
    """``values`` as a float64 array, or ``TypeError`` naming ``name`` when they are not
    real numbers: strings, bytes, complex numbers, booleans and arbitrary objects are
    refused (NumPy would parse a string ``"125"``, drop an imaginary part, or read
    True as 1 W)."""
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError) as exc:  # ragged nesting and the like
        raise TypeError(f"{name} must be an array of real numbers (W): {exc}") from exc
    if arr.dtype.kind not in "fiu":
        what = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes",
                "O": "Python objects", "M": "datetimes", "m": "timedeltas",
                "V": "structured records"}.get(arr.dtype.kind, f"dtype {arr.dtype}")
        raise TypeError(f"{name} must be real numbers (W), got {what} (dtype {arr.dtype})")
    return arr.astype(np.float64, copy=False)
