"""The layer-to-layer LPBF environment: one step prints one layer."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .budget import WorkLimits, resolve_limits
from .budget import check as check_work
from .config import ControlWeights, PlantConfig, make_config
from .geometry import Geometry, make_geometry
from .sph.fidelity import DRIVERS, make_plant
from .sph.stability import T_CAP
from .sph.thermal_plant import LayerResult, real_array
from .versions import plant_version


def cost_terms(depth: np.ndarray, power: np.ndarray, mask: np.ndarray, target_depth: float,
               power_min: float, power_max: float,
               weights: ControlWeights) -> tuple[float, float]:
    """Sums over one layer of the tracking and the smoothness cost (dimensionless).

    ``tracking = sum_i q ((d_i - d_ref) / d_ref)^2`` and
    ``smoothness = sum_i r ((u_i - u_{i-1}) / (u_max - u_min))^2`` with
    u_{-1} = u_min, over the instants that ``weights.laser_off_cost`` charges:
    every instant (``"paper"``), or only the lit ones (``"lit"``), where the rate
    term of the first segment of each lit run is taken against u_min instead of
    the 0 W of the off segment before it.

    :param depth: d_i at the end of each segment, m, (N,).
    :param power: applied u_i, W, (N,), 0 where the laser is off.
    :param mask: laser-on set, bool (N,).
    """
    depth = np.asarray(depth, dtype=float)
    power = np.asarray(power, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    err = (depth - target_depth) / target_depth
    prev = np.concatenate([[power_min], power[:-1]])
    if weights.laser_off_cost == "lit":
        starts = mask & ~np.concatenate([[False], mask[:-1]])
        prev = np.where(starts, power_min, prev)
        charged = mask
    else:
        charged = np.ones_like(mask)
    du = (power - prev) / (power_max - power_min)
    return (float(weights.q * np.sum(err[charged] ** 2)),
            float(weights.r * np.sum(du[charged] ** 2)))


class Timings(Mapping):
    """Wall seconds per phase of a layer (read-only mapping of str -> float).

    Wall-clock times are measurements of the machine, not of the process, so two
    ``Timings`` always compare equal: a determinism check on ``info`` (such as
    Gymnasium's ``check_env``) compares the physics and not the machine load.
    """

    def __init__(self, values: dict[str, float]):
        self._values = dict(values)

    def __getitem__(self, key: str) -> float:
        return self._values[key]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Timings)

    __hash__ = None

    def __repr__(self) -> str:
        return f"Timings({self._values})"


class LPBFLayerEnv(gym.Env):
    """Layer-to-layer control of a 2D laser powder bed fusion print.

    ## Description

    A part is printed on a 2 mm x 0.15 mm 304L substrate, one layer per step:
    a powder layer is spread, the laser scans the 2 mm track at 1.5 m/s
    (1.33 ms) with the power profile given as the action, the part cools for
    1.5 x the scan time, and the melt pool and surface temperature are measured.
    Behind the env is a Numba SPH plant: ``fidelity="thermal"`` (default,
    :class:`lpbf_env.sph.thermal_plant.ThermalPlant`: fixed particles, conduction with latent
    heat, laser, losses) or ``fidelity="thermofluid"`` with ``powder="rainfall"``
    (:class:`lpbf_env.sph.thermofluid_plant.ThermoFluidPlant`, the paper's plant: the same
    kernels plus the melt's flow, on powder grains from a rainfall DEM);
    heat builds up from layer to layer, so a constant power gives a melt pool that
    deepens as the print goes on. This is the setting of Liao-McPherson et al.,
    "Layer-to-Layer Melt Pool Control in Laser Powder Bed Fusion".

    ## Action space

    ``Box(power_min, power_max, (N,), float32)``, N = 40: the laser power in W
    over each of the N equal segments of the scan (default bounds 100-150 W).
    Finite values outside the bounds are clipped (count in ``info["n_clipped"]``);
    on segments where the geometry has the laser off the power is forced to 0
    (count of non-zero requests there in ``info["n_forced_off"]``). A wrong shape
    or a non-finite value raises ``ValueError``, an action that is not real numbers
    (strings, complex numbers, booleans, objects) ``TypeError``; either leaves the plant
    untouched. Integer arrays are powers in W like floats.

    ## Observation space

    ``Box(0, 6000, (1,), float32)``: theta, the mean temperature (K) of the part's
    top surface at the start of the layer to be printed next, i.e. after the
    previous layer has cooled and before powder is spread. Exactly: for every
    lattice column under the laser-on segments of the layer just printed (all
    columns before the first layer), the top-most particle that is not loose
    powder. This is the scheduling parameter of the paper's LPV model.

    ## Reward

    Minus the sum over the charged control instants, divided by N, of the
    dimensionless cost

        q ((d_i - d_ref) / d_ref)^2 + r ((u_i - u_{i-1}) / (u_max - u_min))^2,

    d_i the melt pool depth (m) at the end of segment i, d_ref the target depth
    (default 30 um), u_i the applied power (W) with u_{-1} = u_min (:func:`cost_terms`).
    Which instants are charged is ``ControlWeights.laser_off_cost``: ``"lit"``
    (default) charges lit segments only, each lit run starting from u_min, so the
    0 W of laser-off segments and the jumps at their edges cost nothing;
    ``"paper"`` charges every instant (the paper's literal form). On a fully lit
    layer both are the same. The default weights q = 1, r = 0.05
    (:class:`lpbf_env.config.ControlWeights`) are the ones the LPV-MPC agent
    uses. A perfect print at constant power scores 0.

    ## Starting state

    The substrate and the base plate at the ambient temperature (293 K); the
    powder packing of every layer is drawn from the env's ``np_random``, so the
    same seed and actions give the same trajectory.

    ## Episode end

    ``terminated`` is True after the last layer (``n_layers``, default 10). The
    env ends itself, so the registered envs carry no ``max_episode_steps``:
    ``gym.make("LPBF-Brick-v0", n_layers=15)`` prints 15 layers.

    ## Info (a stable contract, SI units)

    ``depth``, ``length``, ``peak_temperature``: float64 (N,), m, m, K, sampled at
    the end of each segment of the layer just printed; ``depth``/``length`` are the
    measure chosen by ``melt_pool_measure`` (default ``"liquidus"``), and both
    measures are always there: ``depth_liquidus``, ``length_liquidus`` (liquidus
    crossing interpolated between particles, continuous) and ``depth_box``,
    ``length_box`` (the paper's bounding box of the fully molten particles, in
    steps of dx), see :mod:`lpbf_env.sph.melt_pool`; what the layer fused
    (:mod:`lpbf_env.sph.fusion`): ``remelt_depth``, float64 (N,), m, how far below
    the previous layer's top the metal fully melted in each segment (mean over its
    columns; negative where the pool stayed in the new powder, 0 where the laser was
    off), ``unmelted_fraction``, the share (-) of the part below its top that was never
    fully molten, and ``porosity``, its void share (-) estimated from the loose powder
    it holds; ``theta``: K, the
    observation that preceded the step; ``power``: (N,) W actually applied;
    ``layer``: index of the layer just printed; ``next_layer``; ``next_mask``:
    bool (N,), laser-on set of the layer to print next (also in ``reset``'s
    info; all False after the last layer); ``surface_temperature_end_of_scan``:
    K; ``timings``: wall seconds per phase (powder, scan, cool, measure, total; and
    within scan and cooling: conduction, flow, rebinning, segment_measures) and the
    Numba ``threads`` used, a :class:`Timings` mapping (always equal to another, being
    measurements of the machine);
    ``fidelity="surrogate"`` leaves out what it does not model
    (:data:`lpbf_env.surrogate.UNMODELLED`: the box measure, peak temperature, fusion,
    end-of-scan temperature, energy balance and trace);
    ``plant_version``: the version of the plant that computed the layer
    (:mod:`lpbf_env.versions`; also in ``reset``'s info); ``energy_balance``: J/m
    (laser_input, laser_expected, beam_off_part, surface_losses, base_plate,
    powder_added, internal_change, residual, relative_residual = |residual| /
    laser_input);
    ``n_clipped``, ``n_forced_off``: counts; ``trace``: (n, 5) fine trace
    (t s, depth m, length m, peak temperature K, beam x m); ``reward_terms``.

    ## Arguments

    ``gym.make("LPBF-Brick-v0", **overrides)``: any field of
    :class:`lpbf_env.config.PlantConfig` and its sections by name, e.g.
    ``dx=10e-6``, ``n_layers=5``, ``geometry="overhang"`` or a bool
    (n_layers, N) mask, ``target_depth=25e-6``, ``absorptivity=0.3``,
    ``powder={"coverage": 0.8}``, ``fidelity="thermal"``; or ``config=PlantConfig(...)``.
    ``limits={"max_thermal_steps": 10**7, ...}`` (or a
    :class:`lpbf_env.budget.WorkLimits`): raise the caps on the work of a layer (a
    configuration past one is refused with a ``ValueError`` naming the fields, see
    :mod:`lpbf_env.budget`); a degenerate scene warns with
    :class:`lpbf_env.budget.DegenerateSceneWarning`.
    ``fidelity="surrogate"``: no particles, the fitted layer model of
    :mod:`lpbf_env.surrogate` (microseconds a layer, for training; no checkpoints, VTK
    or rendering; the quantities it does not model are left out of the info).
    ``threads="auto"`` (default) or a count: the Numba threads of the plant's kernels;
    ``"auto"`` measures the cores other processes keep busy and uses the free ones
    (one thread in a vector env's or sweep's worker process), see
    :mod:`lpbf_env.threads`. The results do not depend on it.
    ``render_mode="rgb_array"``: the temperature field with the melt pool outline
    (a plant with moving particles: the particles coloured by fraction of fluid,
    with the melt's velocity).
    ``vtk_dir=DIR``: write the particle fields for ParaView after ``reset`` and after
    each layer (``DIR/episode_000.pvd`` and its ``.vtu`` files, see :mod:`lpbf_env.vtk`);
    with ``vtk_every=k`` also after every k-th control segment of the scan.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, render_mode: str | None = None, config: PlantConfig | None = None,
                 vtk_dir: str | None = None, vtk_every: int | None = None,
                 limits: WorkLimits | dict | None = None, threads: int | str = "auto",
                 **overrides: Any):
        self._vtk_setup(vtk_dir, vtk_every)
        geom = overrides.get("geometry")
        if geom is not None and not isinstance(geom, str) and "n_layers" not in overrides:
            shape = geom.masks.shape if isinstance(geom, Geometry) else np.shape(geom)
            overrides["n_layers"] = int(shape[0])
        self.cfg = make_config(config, **overrides)
        p = self.cfg.process
        # the work a layer implies is bounded (lpbf_env.budget) before the geometry's
        # masks or any particle are built
        self.limits = resolve_limits(limits)
        if not DRIVERS[self.cfg.fidelity].has_particles:
            self.metadata = {**self.metadata, "render_modes": []}  # nothing to draw
            if vtk_dir is not None or render_mode is not None:
                raise ValueError(f"fidelity={self.cfg.fidelity!r} has no particles: vtk_dir "
                                 "and render_mode need a particle plant ('thermal', "
                                 "'thermofluid')")
        self._threads = threads
        self._build(self.cfg)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; supported: "
                             f"{self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.action_space = spaces.Box(p.power_min, p.power_max, (p.n_controls,), np.float32)
        self.observation_space = spaces.Box(0.0, T_CAP, (1,), np.float32)
        self.plant_version = plant_version(self.cfg.fidelity)
        """The version of the plant behind this env (:mod:`lpbf_env.versions`)."""

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        plant_seed = np.random.SeedSequence(int(self.np_random.integers(0, 2**63 - 1)))
        theta = self.plant.reset(plant_seed)
        self.last_result = None
        self._prev_power = float(self.cfg.process.power_min)
        info = {"next_mask": self.plant.next_mask(), "next_layer": 0, "theta": theta,
                "plant_version": self.plant_version}
        self._vtk_snapshot(new_episode=True)
        return self._obs(theta), info

    def step(self, action):
        if not self.plant.ready:
            raise RuntimeError("call reset() before step()")
        if self.plant.done:
            raise RuntimeError("the part is finished (terminated); call reset()")
        p = self.cfg.process
        u = real_array(action, "action")  # strings, complex, bools, objects: TypeError
        if u.shape != (p.n_controls,):
            raise ValueError(f"action must have shape ({p.n_controls},) in W, got {u.shape}")
        if not np.all(np.isfinite(u)):
            bad = np.flatnonzero(~np.isfinite(u))
            raise ValueError(f"action has non-finite values at segments {bad.tolist()}")
        mask = self.plant.next_mask()
        clipped = np.clip(u, p.power_min, p.power_max)
        n_clipped = int(np.count_nonzero(clipped[mask] != u[mask]))
        n_forced_off = int(np.count_nonzero(u[~mask] != 0.0))
        applied = np.where(mask, clipped, 0.0)
        result = self.plant.print_layer(applied)
        self.last_result = result
        self._vtk_snapshot()

        tracking, smooth = cost_terms(result.depth, applied, mask, p.target_depth, p.power_min,
                                      p.power_max, self.cfg.weights)
        tracking /= p.n_controls
        smooth /= p.n_controls
        reward = -(tracking + smooth)
        terminated = self.plant.done
        info = {
            "depth": result.depth.copy(),
            "length": result.length.copy(),
            "depth_box": result.depth_box.copy(),
            "length_box": result.length_box.copy(),
            "depth_liquidus": result.depth_liquidus.copy(),
            "length_liquidus": result.length_liquidus.copy(),
            "peak_temperature": result.peak_temperature.copy(),
            "remelt_depth": result.remelt_depth.copy(),
            "unmelted_fraction": float(result.unmelted_fraction),
            "porosity": float(result.porosity),
            "theta": float(result.theta),
            "power": applied,
            "layer": result.layer,
            "next_layer": self.plant.layer,
            "next_mask": self.plant.next_mask(),
            "surface_temperature_end_of_scan": float(result.surface_temperature_end_of_scan),
            "timings": Timings(result.timings),
            "energy_balance": dict(result.energy_balance),
            "n_clipped": n_clipped,
            "n_forced_off": n_forced_off,
            "trace": result.trace,
            "reward_terms": {"tracking": tracking, "smoothness": smooth},
            "plant_version": self.plant_version,
        }
        for key in self.plant.unmodelled:  # what this fidelity does not compute
            del info[key]
        return self._obs(result.theta_next), reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import field_image, fluid_image

        title = f"layer {self.plant.layer} printed" if self.plant.layer else "substrate"
        field = self.plant.field()
        draw = fluid_image if "u" in field else field_image
        return draw(field, self.cfg.resolution.dx, title=title)

    # -------------------------------------------------------------- helpers
    def _obs(self, theta: float) -> np.ndarray:
        if not np.isfinite(theta):
            raise RuntimeError("plant returned a non-finite surface temperature")
        return np.array([np.clip(theta, 0.0, T_CAP)], dtype=np.float32)

    def reconfigure(self, **overrides: Any) -> None:
        """Rebuild the plant with fields of the configuration changed (the keywords of
        ``gym.make``, e.g. ``absorptivity=0.3``, ``layer_thickness=20e-6``, ``geometry=``
        a name or a bool (n_layers, N) mask); call ``reset`` next. The fidelity, N and
        the power bounds (the spaces) stay; a change of them raises ``ValueError``.
        Used by :class:`agents.rl.wrappers.DomainRandomization`."""
        for key in ("fidelity", "n_controls", "power_min", "power_max", "n_layers"):
            if key in overrides and overrides[key] != getattr(
                    self.cfg if key == "fidelity" else self.cfg.process, key):
                raise ValueError(f"reconfigure: {key} cannot change (make a new env)")
        geom = overrides.get("geometry")
        if geom is not None and not isinstance(geom, str):
            shape = geom.masks.shape if isinstance(geom, Geometry) else np.shape(geom)
            if int(shape[0]) != self.cfg.process.n_layers:
                raise ValueError(f"reconfigure: geometry has {shape[0]} layers, the env "
                                 f"prints {self.cfg.process.n_layers}")
        self._build(make_config(self.cfg, **overrides))

    def _build(self, cfg: PlantConfig) -> None:
        """The geometry and plant of ``cfg``, its work bounded first (lpbf_env.budget)."""
        if DRIVERS[cfg.fidelity].has_particles:  # the surrogate does no particle work
            check_work(cfg, self.limits, warn=False)
        p = cfg.process
        geometry = make_geometry(p.geometry, p.n_layers, p.n_controls)
        self.plant = make_plant(cfg, geometry, self.limits, self._threads)
        self.cfg, self.geometry = cfg, geometry
        self.last_result: LayerResult | None = None

    # ---------------------------------------------------------- checkpoints
    def save_checkpoint(self, path) -> None:
        """Write the state of the print (after ``reset`` or any layer) to ``path``.

        One ``.npz`` (no pickle) holding every array of the plant, its scalar state
        (JSON, including the random generators' states), the env's configuration
        and provenance, written atomically (a failure leaves an older file whole).
        See :mod:`lpbf_env.checkpoint`.
        """
        from . import checkpoint

        self._check_checkpointable()
        arrays, plant_state = self.plant.get_state()
        try:  # what is written must load: the same checks as a restore
            checkpoint.validate_plant_state(arrays, plant_state, self.cfg)
        except ValueError as exc:
            raise RuntimeError(f"the plant's state does not fit the checkpoint schema "
                               f"({exc}); {path} not written") from exc
        env_state = {"np_random": checkpoint.generator_state(self.np_random),
                     "prev_power": float(self._prev_power)}
        checkpoint.save(path, arrays, {"plant": plant_state, "env": env_state}, self.cfg,
                        {"layer": self.plant.layer, "fidelity": self.cfg.fidelity,
                         "n_particles": self.plant.particles.n,
                         "plant_version": self.plant_version})

    def load_checkpoint(self, path) -> None:
        """Continue the print saved in ``path``, on an env made with the same
        configuration (another one: ``ValueError`` naming the first differing field).

        Call it after ``reset()`` when the env is wrapped (``gym.make``): Gymnasium's
        order-enforcing wrapper refuses ``step`` before a reset. A truncated, corrupt
        or foreign file, or one holding anything but the state
        :data:`lpbf_env.checkpoint.STATE_SCHEMA` describes (unknown or missing entries,
        another dtype or shape, values out of range, another fidelity's state), raises
        ``ValueError`` naming the file and the entry and leaves the env as it was.
        Stepping on gives what the uninterrupted run gave, bit for bit. A checkpoint
        of another plant version (:mod:`lpbf_env.versions`) loads with a warning
        naming both versions.
        """
        from . import checkpoint

        self._check_checkpointable()
        arrays, meta = checkpoint.load(path)
        checkpoint.check_config(meta["config"], self.cfg, path)
        try:  # every entry checked against the schema before anything changes
            rng, prev_power = checkpoint.validate(arrays, meta, self.cfg)
            self.plant.set_state(arrays, meta["state"]["plant"])
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc
        self.np_random = rng
        self._prev_power = prev_power
        self.last_result = None
        if meta["plant_version"] != self.plant_version:
            # the state is still valid physics; what follows is the new plant's
            warnings.warn(f"{path}: saved by plant version {meta['plant_version']!r}, this "
                          f"env runs {self.plant_version!r}; the print continues on the "
                          "current plant", UserWarning, stacklevel=2)

    def _check_checkpointable(self) -> None:
        if not self.plant.has_particles:
            # its whole state is (seed, layer): replaying a print takes milliseconds
            raise ValueError(f"fidelity={self.cfg.fidelity!r} keeps no checkpoints: replay "
                             "the print from its seed and actions (a layer takes microseconds)")

    # ----------------------------------------------------------- VTK export
    def _vtk_setup(self, vtk_dir, vtk_every) -> None:
        if vtk_every is not None and (isinstance(vtk_every, bool) or not isinstance(
                vtk_every, int | np.integer) or vtk_every < 1):
            raise ValueError(f"vtk_every={vtk_every!r} must be a positive number of segments")
        if vtk_every is not None and vtk_dir is None:
            raise ValueError("vtk_every needs vtk_dir")
        self.vtk_dir, self.vtk_every = vtk_dir, vtk_every
        self._vtk = None
        self._vtk_episode = -1
        #: the ``.pvd`` of the current episode's series, and of every series this env
        #: wrote (names are claimed in the directory, see :mod:`lpbf_env.vtk`)
        self.vtk_pvd = None
        self.vtk_series = []

    def _vtk_snapshot(self, new_episode: bool = False, segment: int | None = None) -> None:
        """Write the particle fields (after reset, a layer, or a scan segment)."""
        if self.vtk_dir is None:
            return
        from .vtk import VTKSeries, particle_velocity

        if new_episode:
            # the next series number free in the directory (other envs, sub-envs or
            # processes may write there too), claimed by creating its .pvd exclusively
            self._vtk = VTKSeries(self.vtk_dir, "episode", start=self._vtk_episode + 1)
            self._vtk_episode = self._vtk.number
            self.vtk_pvd = self._vtk.pvd_path
            self.vtk_series.append(self.vtk_pvd)
            if self.vtk_every is not None:
                self.plant.segment_callback = self._vtk_segment
        time = self.plant.time
        if segment is not None:
            time += (segment + 1) * self.cfg.process.segment_time
        parts = self.plant.particles
        self._vtk.write(self.plant.field(), time, *particle_velocity(parts), parts.layer)

    def _vtk_segment(self, i: int) -> None:
        if (i + 1) % self.vtk_every == 0:
            self._vtk_snapshot(segment=i)
