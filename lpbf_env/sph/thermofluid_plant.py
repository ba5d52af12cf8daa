"""The thermo-fluid fidelity: the thermal plant's driver and kernels, plus the melt's flow.

What this fidelity adds to :class:`.thermal_plant.ThermalPlant` (and nothing else;
the layer loop, the thermal kernels, the melt pool measures and the ``info``
contract are the thermal fidelity's):

* **Particles at free positions** (:class:`.moving_particles.MovingParticleSet`):
  positions, velocities and densities are state; the Beer-Lambert depth is measured
  through metal (the particles' metal heights), the losses and theta come from the
  top particle of each column.
* **Real powder grains**: every layer's rainfall DEM bed (:func:`.dem.settle_layer`)
  is filled with particles at dx (:func:`.grains.grain_particles`, each grain's
  mass rho pi r^2 shared by its particles). Heat flow between touching grains
  and between grains and the part is the thermal fidelity's powder model: a
  pair of particles within the kernel support 2h conducts, and a pair with a
  loose-powder particle that is not molten conducts at
  ``MaterialConfig.powder_conductivity_ratio`` times the bulk; grains further
  apart than 2h exchange nothing (no gas phase). Inside a grain the particles
  are one piece of metal and conduct with the bulk values (each particle carries
  its grain's label, ``ParticleSet.grain``), so the low conductivity sits at the
  contacts: the settled bed then conducts at 0.010-0.022 of the bulk (dx = 4-10 um),
  inside the published 0.01-0.03 (:mod:`.verification.bed_conductivity`). A grain's particle melts
  once, becomes part of the solid and conducts with the bulk from then on.
* **Flow only where there is liquid**: after each thermal step (the
  conduction limit) the particles with a fraction of fluid above zero, and
  every particle within 2h plus a skin plus the distance the melt can travel in
  the step, are gathered into a :class:`.flow.FlowState` (fluid: FLUID; the
  others: WALL, static no-slip walls), advanced by :func:`.flow.run` over the
  thermal step at the flow's own binding limit with T and f held, and
  scattered back (positions, velocities, density, and the viscous and damping
  heat into H). A particle that solidifies stops; its kinetic energy goes into
  its H. When nothing is liquid the layer runs at the thermal step alone, in
  one Numba call per stretch of constant power.

Energy: conduction, laser and losses are the thermal kernels, with the pair
coefficients recomputed from the moved positions (symmetric, conservative);
the flow moves enthalpy with the particles and books every conversion of
kinetic energy into heat. The layer's thermal balance therefore closes to
round-off with the flow heat as a source, and the mechanical ledger (kinetic,
gravitational and compression energy against the work of surface tension and
walls) is reported beside it (``LayerResult.energy_balance``).
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.spatial import cKDTree

from ..config import PlantConfig
from ..geometry import Geometry
from .cells import DEFAULT_SKIN
from .dem import exposed_surface, settle_layer
from .flow import (
    E_DAMPING,
    E_SURFACE_WORK,
    E_VISCOUS,
    E_WALL_WORK,
    N_ENERGY,
    FlowState,
    mechanical_energy,
    run,
)
from .fluid import FLUID, WALL, FluidParams, elastic_energy
from .grains import bed_particles
from .moving_particles import MovingParticleSet
from .powder import recoat_plane
from .stability import StabilityError, check_sound_speed
from .thermal import (
    FIXED,
    MAT_HL,
    MAT_HS,
    POWDER,
    enthalpy,
    update_properties_at,
)
from .thermal_plant import ThermalPlant

# The layer's energy ledger (J/m): the flow's entries (.flow.E_VISCOUS ... E_WALL_WORK,
# summed over the layer's flow calls), the kinetic and compression energy of the particles
# that solidified (returned to their H), and the (kinetic, gravitational, compression)
# energy at the start of the layer
_L_SOLIDIFICATION = N_ENERGY
_L_MECHANICAL_START = slice(N_ENERGY + 1, N_ENERGY + 4)
_LEDGER_SIZE = N_ENERGY + 4

MIN_GRAIN_CELLS = 3.5
"""Smallest grain diameter, in dx, the thermo-fluid fidelity accepts. Measured at
125 W, 1 mm track, two layers, seeds 0-5: at dx = 14 um (2.9 dx per 40 um grain,
about 5 particles a grain) molten fragments left the domain in 2 of 6 seeds; at
dx = 10 um (4 dx) none did."""


class ThermoFluidPlant(ThermalPlant):
    """The paper's plant: thermal kernels plus weakly compressible SPH flow of the melt,
    on powder grains from the rainfall DEM. Same interface as
    :class:`.thermal_plant.ThermalPlant`.

    ``LayerResult.extras`` of every layer holds the flow statistics: flow steps and
    the steps taken at each binding limit (acoustic, viscous, capillary, force), the
    particle-steps of the flow set (``flow_particle_steps``) and of its liquid alone
    (``liquid_particle_steps``, the work that matters: the set's walls cost little),
    thermal steps that ran flow, the peak melt speed (m/s) against c0 / 10, the
    largest and mean share of particles in the flow set, and the flow wall time.
    """

    particle_class = MovingParticleSet
    # rebuilt from the configuration, or per-layer scratch reset by _begin_layer
    _CONFIG_STATE = ThermalPlant._CONFIG_STATE + ("params", "_fp", "_stats")

    def __init__(self, cfg: PlantConfig, geometry: Geometry | None = None, limits=None,
                 threads: int | str = "auto"):
        if cfg.powder.model != "rainfall":
            raise ValueError("the thermo-fluid fidelity melts real powder grains: it needs "
                             f"powder='rainfall', got powder model {cfg.powder.model!r}")
        if cfg.powder.grain_diameter < MIN_GRAIN_CELLS * cfg.resolution.dx:
            raise ValueError(
                f"grain_diameter={cfg.powder.grain_diameter} m is under {MIN_GRAIN_CELLS} dx "
                f"(dx={cfg.resolution.dx} m): the thermo-fluid fidelity needs grains of at "
                "least that many particles across (lower dx)")
        super().__init__(cfg, geometry, limits, threads)
        self.params = FluidParams.from_config(cfg.fluid, cfg.material)
        self._fp = self.params.array(cfg.resolution.dx, cfg.resolution.h)
        self._stats: dict = {}
        self._ledger = np.zeros(_LEDGER_SIZE)

    # ------------------------------------------------------------------ setup
    def reset(self, seed=None) -> float:
        self._n_grains = 0
        theta = super().reset(seed)
        self.particles.rho0 = self.cfg.material.density
        self.particles.rho[:] = self.cfg.material.density
        return theta

    def _deposit_powder(self) -> float:
        """Rain and settle the layer's grains (DEM) and fill them with particles at dx."""
        cfg, p, parts = self.cfg, self.cfg.process, self.particles
        level = recoat_plane(self.recoat_level, self.layer, p.layer_thickness, cfg.powder)
        sx, sz, sr = exposed_surface(parts.col_x, parts.z[parts.top_idx], parts.dx)
        bed = settle_layer(self._rng, sx, sz, sr, level, p.track_length, cfg.powder,
                           cfg.material.density, parts.dx, layer=self.layer,
                           closed_box=cfg.powder.side_walls == "hold",
                           max_steps=self.limits.max_dem_steps)
        self.recoat_level = level
        self.beds.append(bed)
        rho = cfg.material.density
        x, z, grain = bed_particles(bed, parts.dx)
        # each grain's mass rho pi r^2, shared by its particles
        per_grain = rho * np.pi * bed.radius * bed.radius / np.bincount(grain, minlength=bed.n)
        mass = per_grain[grain]
        # labels no other grain of any layer has (the particles of one grain conduct as one
        # piece of metal)
        label = grain + self._n_grains
        self._n_grains += bed.n
        h_powder = float(enthalpy(p.ambient_temperature, self.mat))
        if x.size:
            parts.add_points(x, z, POWDER, self.layer, h_powder, mass, rho, label)
        parts.rebuild()
        return h_powder * float(mass.sum())

    def _laser_heights(self) -> np.ndarray:
        return self.particles.zm

    # --------------------------------------------------------------- per layer
    def _begin_layer(self) -> None:
        self._ledger = np.zeros(_LEDGER_SIZE)
        self._ledger[_L_MECHANICAL_START] = self._mechanical()
        self._stats = {"flow_steps": 0, "thermal_steps_with_flow": 0, "steps_by_limit": {},
                       "v_peak_m_s": 0.0, "flow_share_max": 0.0, "flow_share_sum": 0.0,
                       "flow_particles_max": 0, "flow_wall_s": 0.0, "rebuild_wall_s": 0.0,
                       "thermal_substeps": 0, "list_rebuilds": 0, "flow_particle_steps": 0,
                       "liquid_particle_steps": 0,
                       "density_deviation_max": 0.0}

    def _mechanical(self) -> np.ndarray:
        """(kinetic, gravitational, compression) energy, J/m. The gravitational energy
        is summed over every free particle, not only the fluid, so that a particle
        joining or leaving the flow does not change it."""
        parts = self.particles
        ke, _, el = mechanical_energy(parts.x, parts.z, parts.u, parts.w, parts.rho,
                                      parts.mass, parts.phase, self._fp)
        gx, gz = self.params.gravity
        free = parts.kind != FIXED
        pe = -float(np.dot(parts.mass[free], gx * parts.x[free] + gz * parts.z[free]))
        return np.array([ke, pe, el])

    def _extra_balance(self) -> dict:
        led = self._ledger
        heat = float(led[E_VISCOUS] + led[E_DAMPING] + led[_L_SOLIDIFICATION])
        mech_end = self._mechanical()
        d_mech = mech_end - led[_L_MECHANICAL_START]
        # mechanical ledger: what surface tension and walls did = change of kinetic,
        # gravitational and compression energy + what became heat
        work = float(led[E_SURFACE_WORK] + led[E_WALL_WORK])
        mech_residual = float(d_mech.sum() + heat - work)
        return {"heat_sources": heat, "flow_viscous_heat": float(led[E_VISCOUS]),
                "flow_damping_heat": float(led[E_DAMPING]),
                "solidification_heat": float(led[_L_SOLIDIFICATION]),
                "surface_tension_work": float(led[E_SURFACE_WORK]),
                "wall_work": float(led[E_WALL_WORK]),
                "kinetic_energy_end": float(mech_end[0]),
                "mechanical_change": float(d_mech.sum()), "mechanical_residual": mech_residual}

    def _layer_extras(self) -> dict:
        st = dict(self._stats)
        parts = self.particles
        st["part_top_m"] = float(np.median(parts.z[parts.top_idx]))
        st["flow_share_mean"] = (st.pop("flow_share_sum")
                                 / max(1, st["thermal_steps_with_flow"]))
        st["sound_speed_m_s"] = self.params.sound_speed
        st["binding_limit"] = (max(st["steps_by_limit"], key=st["steps_by_limit"].get)
                               if st["steps_by_limit"] else "conduction")
        pc = st.get("peak_call")  # absent in a layer without flow
        detail = (f"The fastest flow call (thermal step {pc['thermal_step']}, "
                  f"{pc['liquid_particles']} liquid particles) took {pc['wall_work_J_m']:.3e} "
                  f"J/m of wall-pressure work and {pc['surface_work_J_m']:.3e} J/m of "
                  "surface-force work") if pc else ""
        check_sound_speed(self.params.sound_speed, st["v_peak_m_s"],
                          where=f"layer {self.layer}: ", detail=detail)
        return st

    # ------------------------------------------------------------ integration
    def _liquid(self) -> bool:
        parts = self.particles
        return bool(np.any((parts.H > self.mat[MAT_HS]) & (parts.kind != FIXED)))

    def _advance(self, n_steps, t0, x0, line_power, step, trace, tpos, energy):
        """Thermal steps of the base plant, one at a time while there is liquid (or the
        laser may create some), each followed by the flow over that step."""
        done = 0
        speed = self.cfg.process.scan_speed
        # after a flow call the properties are those of H (it updates the ones it changed)
        fresh = False
        while done < n_steps:
            t_done, x_done = t0 + done * self.dt, x0 + done * self.dt * speed
            liquid = self._liquid()
            if not liquid and line_power <= 0.0:
                # without liquid and without a source nothing can melt (maximum
                # principle): the rest of the stretch is pure conduction in one call
                return super()._advance(n_steps - done, t_done, x_done, line_power, step,
                                        trace, tpos, energy, fresh)
            # moved particles can lower the conduction limit below the layer's step:
            # the step is then split so that each part stays under the limit
            k = max(1, math.ceil(self.dt / (self.cfg.resolution.dt_safety
                                            * self._conduction_limit)))
            dt = self.dt
            self.dt = dt / k
            try:
                tpos, step = super()._advance(k, t_done, x_done, line_power, step, trace,
                                              tpos, energy, fresh)
            finally:
                self.dt = dt
            self._stats["thermal_substeps"] += k - 1
            done += 1
            if liquid or self._liquid():
                self._flow(step)
            fresh = True
        return tpos, step

    def _flow(self, step: int) -> None:
        t_wall = time.perf_counter()
        parts, mat, dt = self.particles, self.mat, self.dt
        fof = np.clip((parts.H - mat[MAT_HS]) / (mat[MAT_HL] - mat[MAT_HS]), 0.0, 1.0)
        fof[parts.kind == FIXED] = 0.0
        liquid = fof > 0.0
        # a particle that solidified stops: its kinetic energy becomes heat
        stopped = (parts.phase == FLUID) & ~liquid
        # a stopped particle's volume returns to m / rho0: its rows and its
        # neighbours' change with it (their pair coefficients hold its volume)
        resized = np.zeros(0, dtype=np.int64)
        if stopped.any():
            s_idx = np.flatnonzero(stopped)
            resized = np.concatenate([s_idx] + [parts.indices[parts.indptr[i]:parts.indptr[i + 1]]
                                                for i in s_idx])
            # ... and so does its compression energy (it returns to rest density)
            e = 0.5 * (parts.u[stopped] ** 2 + parts.w[stopped] ** 2) + np.array(
                [elastic_energy(r, self._fp) for r in parts.rho[stopped]])
            parts.H[stopped] += e
            # T and k are those of the thermal step's final H (the integrator leaves them
            # so), except here
            update_properties_at(s_idx, parts.H, parts.kind, mat, parts.T, parts.k)
            self._ledger[_L_SOLIDIFICATION] += float(np.dot(parts.mass[stopped], e))
            parts.u[stopped] = 0.0
            parts.w[stopped] = 0.0
            parts.rho[stopped] = self.params.density
        joined = liquid & (parts.phase != FLUID)
        parts.rho[joined] = self.params.density
        parts.phase[:] = np.where(liquid, FLUID, WALL)
        if not liquid.any():
            if resized.size:  # the last liquid froze: its volumes still change
                self._rebin(resized)
            return
        # the flow set: the liquid and everything it can reach within the step
        h = parts.h
        skin = DEFAULT_SKIN * h
        v_prev = float(np.sqrt(np.max(parts.u[liquid] ** 2 + parts.w[liquid] ** 2)))
        reach = self.params.list_radius(h, parts.dx) + skin + 2.0 * v_prev * dt
        xl, zl = parts.x[liquid], parts.z[liquid]
        box = ((parts.x > xl.min() - reach) & (parts.x < xl.max() + reach)
               & (parts.z > zl.min() - reach) & (parts.z < zl.max() + reach))
        cand = np.flatnonzero(box)
        d, _ = cKDTree(np.column_stack([xl, zl])).query(
            np.column_stack([parts.x[cand], parts.z[cand]]), distance_upper_bound=reach)
        idx = cand[d <= reach]
        p = self.cfg.process
        pad = 20.0 * parts.dx
        st = FlowState(
            x=parts.x[idx], z=parts.z[idx], mass=parts.mass[idx], phase=parts.phase[idx],
            dx=parts.dx, h=h, params=self.params, u=parts.u[idx], w=parts.w[idx],
            rho=parts.rho[idx], T=parts.T[idx], fof=fof[idx], H=parts.H[idx], skin=skin,
            bounds=(-pad, p.track_length + pad, parts.z0 - pad,
                    self.recoat_level + 10.0 * p.layer_thickness))
        try:
            run(st, dt, safety=self.cfg.fluid.flow_safety,
                rho_tol=self.cfg.fluid.density_tolerance)
        except StabilityError as exc:
            raise StabilityError(f"layer {self.layer}, thermal step {step}: {exc}") from exc
        parts.x[idx], parts.z[idx] = st.x, st.z
        parts.u[idx], parts.w[idx], parts.rho[idx] = st.u, st.w, st.rho
        parts.H[idx] = st.H
        # the next thermal step reads T, k and kind of the new H (the others are current)
        update_properties_at(idx, parts.H, parts.kind, mat, parts.T, parts.k)
        self._ledger[:N_ENERGY] += st.energy
        s = self._stats
        s["flow_steps"] += st.steps
        s["flow_particle_steps"] += st.steps * int(idx.size)
        s["thermal_steps_with_flow"] += 1
        for name, n in st.steps_by_limit.items():
            s["steps_by_limit"][name] = s["steps_by_limit"].get(name, 0) + n
        fl = st.fluid
        s["liquid_particle_steps"] += st.steps * int(fl.sum())
        if st.v_max > s["v_peak_m_s"]:
            # what drove the layer's fastest flow call: the work of the surface forces and
            # of the wall pressures over it (J/m), and how much liquid it had
            s["peak_call"] = {"thermal_step": int(step), "v_max_m_s": float(st.v_max),
                              "liquid_particles": int(fl.sum()),
                              "surface_work_J_m": float(st.energy[E_SURFACE_WORK]),
                              "wall_work_J_m": float(st.energy[E_WALL_WORK])}
        s["v_peak_m_s"] = max(s["v_peak_m_s"], st.v_max)
        s["density_deviation_max"] = max(s["density_deviation_max"], float(
            np.max(np.abs(st.rho[fl] / self.params.density - 1.0))) if fl.any() else 0.0)
        share = idx.size / parts.n
        s["flow_share_max"] = max(s["flow_share_max"], share)
        s["flow_share_sum"] += share
        s["flow_particles_max"] = max(s["flow_particles_max"], int(idx.size))
        elapsed = time.perf_counter() - t_wall
        s["flow_wall_s"] += elapsed
        self._clock["flow"] += elapsed
        self._rebin(np.union1d(idx, resized))

    def _rebin(self, dirty: np.ndarray) -> None:
        """Re-bin after the particles ``dirty`` moved or changed volume, and renew the
        conduction limit that the moved particles set."""
        t0 = time.perf_counter()
        self._stats["list_rebuilds"] += int(self.particles.refresh(dirty))
        self._conduction_limit = self._stability_limit()
        elapsed = time.perf_counter() - t0
        self._stats["rebuild_wall_s"] += elapsed
        self._clock["rebinning"] += elapsed

    def _update_dt(self) -> None:
        super()._update_dt()
        self._conduction_limit = self._dt_limit

    # ------------------------------------------------------------------- views
    def field(self) -> dict:
        """:meth:`.thermal_plant.ThermalPlant.field` plus velocity u, w (m/s) and phase."""
        out = super().field()
        parts = self.particles
        out.update(u=parts.u.copy(), w=parts.w.copy(), phase=parts.phase.copy())
        return out


__all__ = ["ThermoFluidPlant"]
