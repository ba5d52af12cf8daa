"""The thermo-fluid fidelity (lpbf_env.sph.thermofluid_plant) on a small print.

The flow equations are verified in tests/test_fluid.py. Here: what the plant
adds. The energy balance of a layer closes to round-off with the flow's heat as
a source, mass is conserved exactly, the flow runs only while there is liquid,
the molten powder consolidates (the part's top rises by about a layer per layer)
and the depth grows with the heat, the same seed gives the same particles bit for
bit, a checkpoint between layers continues the print exactly, the env passes
check_env; and the surface-tension models: a molten grain on a wall stays on it
with the mean-field cohesion (the plant's) and lifts off with the continuum surface
force; the retired model choices are unknown configuration keys.
"""

import copy

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from lpbf_env.config import FluidConfig, make_config
from lpbf_env.sph.fluid import FLUID, FluidParams
from lpbf_env.sph.moving_particles import MovingParticleSet
from lpbf_env.sph.stability import StabilityError
from lpbf_env.sph.thermal import laser_deposit
from lpbf_env.sph.thermofluid_plant import ThermoFluidPlant
from lpbf_env.sph.verification.fluid import grain_on_wall

WALL_HALF = 25  # the molten grain's wall, -WALL_HALF dx to WALL_HALF dx: wider than the puddle

# 1 mm track at dx = 10 um (grains of 4 dx): about 1,300 particles, a layer in a few seconds
SMALL = dict(dx=10e-6, n_layers=2, track_length=1e-3, substrate_height=0.07e-3,
             powder="rainfall", fidelity="thermofluid")


def _print(seed=0, layers=1, **kw):
    plant = ThermoFluidPlant(make_config(**{**SMALL, **kw}))
    plant.reset(seed=seed)
    results = [plant.print_layer(np.full(40, 125.0)) for _ in range(layers)]
    return plant, results


@pytest.fixture(scope="module")
def printed():
    return _print(layers=2)


def test_needs_rainfall_powder():
    with pytest.raises(ValueError, match="rainfall"):
        make_config(dx=14e-6, powder="packing", fidelity="thermofluid")
    with pytest.raises(ValueError, match="rainfall"):
        ThermoFluidPlant(make_config(dx=14e-6, powder="packing"))


def test_metal_heights_of_a_lattice_are_its_heights():
    # on lattice columns the metal height of every particle is its z (the laser
    # then deposits exactly what the thermal fidelity deposits)
    parts = MovingParticleSet(dx=10e-6, h=13e-6, z0=-50e-6)
    parts.add(np.repeat(np.arange(6), 5), np.tile(np.arange(5), 6), 0, -1, 0.0, 7900.0)
    parts.rebuild()
    np.testing.assert_allclose(parts.zm, parts.z, rtol=0, atol=1e-18)


def test_beer_lambert_depth_skips_gaps_between_grains():
    """A layer above a 3-cell gap: the laser deposits into the moving set exactly what
    it deposits into the same metal without the gap (the k-th particle from the top
    of a column gets the same heat), and the beam reaches the metal under the gap."""
    dx, beta, ncol = 7e-6, 1.0 / 6.5e-6, 40

    def moving(rows_top_gap):
        parts = MovingParticleSet(dx=dx, h=1.3 * dx, z0=0.0)
        parts.add(np.repeat(np.arange(ncol), 10), np.tile(np.arange(10), ncol), 1, 0, 0.0,
                  7900.0)
        top_z = (np.arange(4) + 10 + rows_top_gap + 0.5) * dx
        xs = np.repeat((np.arange(ncol) + 0.5) * dx, 4)
        parts.add_points(xs, np.tile(top_z, ncol), 1, 0, 0.0, np.full(xs.size, 7900 * dx * dx),
                         7900.0)
        parts.rebuild()
        heat = np.zeros(parts.n)
        p = laser_deposit(0.14e-3, 4e5, 40e-6, beta, dx, parts.col_x, parts.col_ptr, parts.zm,
                          parts.kind, parts.mass, 1e-6, heat)
        return parts, p, heat

    gap, p_gap, h_gap = moving(3)
    compact, p_compact, h_compact = moving(0)
    assert p_gap == pytest.approx(p_compact, rel=1e-14)
    np.testing.assert_allclose(h_gap, h_compact, rtol=1e-12, atol=1e-300)  # same order
    assert h_gap[gap.z < 10 * dx].sum() > 0.0


def _graph(parts):
    """The conduction operator's pair coefficients as a sparse matrix, zeros (pairs
    listed beyond the kernel support) dropped."""
    g = sp.csr_matrix((parts.G, parts.indices, parts.indptr), shape=(parts.n, parts.n))
    g.eliminate_zeros()
    g.sort_indices()
    return g


def _assert_same_set(a, b):
    for name in ("x", "z", "ix", "iz", "vol", "zm", "col_ptr", "top_idx", "fixed_idx"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    ga, gb = _graph(a), _graph(b)
    np.testing.assert_array_equal(ga.indptr, gb.indptr)
    np.testing.assert_array_equal(ga.indices, gb.indices)
    np.testing.assert_array_equal(ga.data, gb.data)


def _moving_block(seed=0):
    """A 30 x 8 lattice block with a molten patch of 40 particles near its top."""
    parts = MovingParticleSet(dx=10e-6, h=13e-6, z0=-80e-6)
    parts.add(np.repeat(np.arange(30), 8), np.tile(np.arange(8), 30), 0, -1, 0.0, 7900.0)
    parts.rebuild()
    fluid = np.flatnonzero((parts.iz >= 5) & (parts.ix >= 10) & (parts.ix < 20))
    parts.phase[fluid] = FLUID
    parts.rebuild()
    return parts, np.flatnonzero(parts.phase == FLUID), np.random.default_rng(seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_partial_list_update_equals_a_full_build(seed):
    """Moving the molten patch (across columns and past neighbours in its column) and
    changing its density, then updating only the rows within reach of it, gives the
    particles, columns, metal heights and pair coefficients of a full rebuild, bit for
    bit (entries beyond 2h, whose coefficient is zero, aside)."""
    parts, fluid, rng = _moving_block(seed)
    step = 0.6 * parts.dx
    parts.x[fluid] += rng.uniform(-step, step, fluid.size)
    parts.z[fluid] += rng.uniform(-step, step, fluid.size)
    parts.rho[fluid] = 7900.0 * rng.uniform(0.98, 1.02, fluid.size)
    reach = parts._list_radius() + step * np.sqrt(2.0)
    tree = cKDTree(np.column_stack([parts.x[fluid], parts.z[fluid]]))
    d, _ = tree.query(np.column_stack([parts.x, parts.z]), distance_upper_bound=reach)
    dirty = np.flatnonzero(d <= reach)
    assert dirty.size < parts.n  # the update is partial
    full = copy.deepcopy(parts)
    full.rebuild()
    assert parts.refresh(dirty) is False  # no fallback: the dirty set held the reach
    _assert_same_set(parts, full)


def test_partial_list_update_falls_back_when_the_reach_is_short():
    """A molten particle that moved next to particles outside the dirty set makes the
    update rebuild everything (and still give the full build's lists)."""
    parts, fluid, _ = _moving_block()
    far = fluid[0]
    parts.x[far] = 2.5 * parts.dx  # far from the patch, among clean particles
    full = copy.deepcopy(parts)
    full.rebuild()
    assert parts.refresh(fluid) is True
    _assert_same_set(parts, full)


def test_printed_lists_equal_a_full_build(printed):
    """After two printed layers of partial updates the particle set is what a full
    rebuild of the same positions gives."""
    plant, _ = printed
    full = copy.deepcopy(plant.particles)
    full.rebuild()
    _assert_same_set(plant.particles, full)


def test_layer_balance_mass_and_flow(printed):
    plant, results = printed
    grains = sum(np.pi * float(np.sum(b.radius ** 2)) for b in plant.beds) * 7900.0
    sub = plant.particles.mass[plant.particles.layer < 0].sum()
    # every grain's mass is in its particles, and no particle was lost
    assert plant.particles.mass.sum() == pytest.approx(sub + grains, rel=1e-12)
    for r in results:
        eb, ex = r.energy_balance, r.extras
        # the thermal ledger with the flow's heat as a source closes to round-off
        assert eb["relative_residual"] < 1e-10
        assert ex["thermal_steps_with_flow"] > 0 and ex["flow_steps"] > 0
        # flow only while there is liquid: fewer thermal steps than the layer's
        assert ex["thermal_steps_with_flow"] < r.n_steps
        assert 10.0 * ex["v_peak_m_s"] < ex["sound_speed_m_s"]
        assert 0.0 < ex["flow_share_max"] < 0.5
        assert r.mean_depth > 0.0
        pc = ex["peak_call"]  # the fastest flow call of the layer and what drove it
        assert pc["v_max_m_s"] == ex["v_peak_m_s"] and pc["liquid_particles"] > 0
        assert pc["surface_work_J_m"] != 0.0 and pc["wall_work_J_m"] != 0.0


def test_sound_speed_check_names_the_fastest_flow_call(printed):
    """The per-layer check c0 >= 10 v_peak stops the print with the peak flow call's
    step, liquid and energy sources in the message (here with c0 set below 10 v_peak
    of the printed layer)."""
    from dataclasses import replace

    plant, results = printed
    v = results[-1].extras["v_peak_m_s"]
    plant.params = replace(plant.params, sound_speed=5.0 * v)
    try:
        with pytest.raises(StabilityError, match=r"^layer \d+: peak flow speed .* The fastest "
                           r"flow call \(thermal step \d+, \d+ liquid particles\) took .* J/m "
                           r"of wall-pressure work"):
            plant._layer_extras()
    finally:
        plant.params = replace(plant.params, sound_speed=results[-1].extras["sound_speed_m_s"])


def test_powder_consolidates_and_depth_grows(printed):
    """The part's top (median over the columns) rises by about one layer thickness in
    the second layer (25 um: the molten grains flow into a dense track), and the depth
    grows with the heat."""
    plant, results = printed
    rise = results[1].extras["part_top_m"] - results[0].extras["part_top_m"]
    assert rise == pytest.approx(25e-6, rel=0.3)
    assert results[1].mean_depth > results[0].mean_depth


@pytest.mark.xfail(strict=True, reason=(
    "the consolidated part is not fused: after two layers at 125 W (dx = 10 um, 1 mm track) "
    "about half of the metal laid was never fully molten and the remelt depth is negative "
    "in most lit segments (docs/thermofluid.md, what a layer fused)"))
def test_consolidated_part_is_fused(printed):
    """Consolidation is not fusion: the top rising by a layer per layer (above) holds
    while the powder stays unmelted. Bound: :data:`lpbf_env.sph.fusion.UNMELTED_BOUND` (5 %)
    of the part never molten, and a positive remelt depth in 90 % of the second layer's
    lit segments."""
    from lpbf_env.sph.fusion import UNMELTED_BOUND

    _, results = printed
    r = results[1]
    assert r.unmelted_fraction <= UNMELTED_BOUND
    assert np.mean(r.remelt_depth[r.mask] > 0.0) >= 0.9


@pytest.mark.slow
def test_ten_layers_consolidate_and_heat_up():
    """125 W open loop, 10 layers: every layer's rise of the part's top within 30 % of
    the layer thickness, and the depth of the last three layers above the first's."""
    _, results = _print(layers=10, n_layers=10)
    rises = np.diff([r.extras["part_top_m"] for r in results])
    np.testing.assert_allclose(rises, 25e-6, rtol=0.3)
    assert min(r.mean_depth for r in results[-3:]) > results[0].mean_depth
    assert max(r.energy_balance["relative_residual"] for r in results) < 1e-10


def test_same_seed_and_checkpoint_continue_exactly(printed):
    """The same seed gives the same print bit for bit, also when the print is saved
    after layer 1 and continued by a new plant (the state holds the moving particles,
    the DEM beds and the generator)."""
    plant, results = printed
    first, _ = _print(layers=1)
    arrays, scalars = first.get_state()
    resumed = ThermoFluidPlant(make_config(**SMALL))
    resumed.set_state({k: v.copy() for k, v in arrays.items()}, scalars)
    assert isinstance(resumed.particles, MovingParticleSet)
    r = resumed.print_layer(np.full(40, 125.0))
    np.testing.assert_array_equal(r.depth, results[1].depth)
    for name in ("x", "z", "u", "w", "H"):
        np.testing.assert_array_equal(getattr(resumed.particles, name),
                                      getattr(plant.particles, name))


def test_check_env_and_render():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import lpbf_env  # noqa: F401  (registers the envs)

    env = gym.make("LPBF-Brick-v0", render_mode="rgb_array", **SMALL)
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=1)
    env.step(np.full(40, 125.0, dtype=np.float32))
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


def _grain_on_wall(model: str, t_end: float = 30e-6) -> tuple[float, float, float]:
    """:func:`lpbf_env.sph.verification.fluid.grain_on_wall` (the CSF at c0 = 60 m/s, the
    mean-field pair force at the plant's): (speed of the centre of mass m/s, its height m,
    the lowest particle m)."""
    c0 = 60.0 if model == "csf" else None  # None: the plant's
    res = grain_on_wall(model, t_end, sound_speed=c0, wall_half=WALL_HALF)
    return res["speed"], res["z_centre"], res["z_min"]


def test_molten_grain_wets_wall_meanfield():
    """The mean-field pair force (the plant's surface model; walls attract and repel like
    liquid of their mass): the grain wets the wall and stays on it. Measured with mirror
    walls and c0 = 100 m/s: centre of mass at 3.8 and 4.1 um after 100 and 150 us (from
    23.5 um; 4.4 and 4.9 um under the retired cohesion), the puddle 259 and 247 um wide,
    no particle below 1.2 um above the wall's top. The pair force reaches 6 dx, deeper
    than the 3-row wall: a 7-row wall gives 3.1 um and 274 um at 100 us (the plant's
    solid is thicker than either)."""
    for t_end in (100e-6, 150e-6):
        _, zc, zmin = _grain_on_wall("meanfield", t_end)
        assert 0.0 < zc < 6e-6
        assert zmin > 0.0


@pytest.mark.xfail(strict=True, raises=AssertionError, reason="the continuum surface force "
                   "lets a molten grain lift off a wall (the wall pressure pushes the drop, "
                   "the colour-function force does not hold it at the contact); the plant "
                   "uses the mean-field cohesion")
def test_molten_grain_stays_on_wall_csf():
    speed, zc, _ = _grain_on_wall("csf", 60e-6)
    assert zc < 6e-6, f"centre of mass at {zc * 1e6:.1f} um, moving at {speed:.3f} m/s"


def test_slab_conductivity_measures_the_powder_conductivity():
    """The measurement itself: steady conduction through a lattice slab of powder
    particles that belong to no grain (every pair at the powder's conductivity) between
    two bulk plates gives the powder's conductivity (ratio x bulk) within 1 % (measured
    0.995, the plate contacts)."""
    from lpbf_env.sph.verification.bed_conductivity import slab_conductivity

    cfg = make_config(dx=7e-6, fidelity="thermofluid", powder="rainfall")
    k_bulk = cfg.material.k0 + cfg.material.k1 * 300.0
    k_powder = cfg.material.powder_conductivity_ratio * k_bulk
    dx, width, height = 7e-6, 0.3e-3, 0.14e-3
    i, k = np.meshgrid(np.arange(round(width / dx)), np.arange(round(height / dx)),
                       indexing="ij")
    k_slab = slab_conductivity((i.ravel() + 0.5) * dx, (k.ravel() + 0.5) * dx, cfg, width,
                               height)
    assert k_slab == pytest.approx(k_powder, rel=0.01)


def test_bed_conductivity_with_bulk_grains_is_in_the_published_range():
    """The plant's heat flow in a bed (bulk metal inside a grain, the powder's
    conductivity only across contacts): in a lattice slab that is one grain the thermal
    resistance grows with the height at the bulk's 1 / k within 1 % (measured 1.0072 / k between
    heights of 70, 140 and 280 um; the plate contacts add a constant); settled beds at
    dx = 7 and 10 um (measured 0.0199 and 0.0101 of the bulk, seed 0) lie inside the
    0.01-0.03 published for loose metal powder in an inert gas (Rombouts et al. 2005),
    where the powder's conductivity inside the grains too gave 0.0083 and 0.0059."""
    from lpbf_env.sph.verification.bed_conductivity import bed_conductivity, slab_conductivity

    cfg = make_config(dx=7e-6, fidelity="thermofluid", powder="rainfall")
    k_bulk = cfg.material.k0 + cfg.material.k1 * 300.0
    dx, width = 7e-6, 0.3e-3
    resistance = []  # height / k_eff, (m^2 K)/W
    for height in (0.07e-3, 0.14e-3, 0.28e-3):
        i, k = np.meshgrid(np.arange(round(width / dx)), np.arange(round(height / dx)),
                           indexing="ij")
        k_slab = slab_conductivity((i.ravel() + 0.5) * dx, (k.ravel() + 0.5) * dx, cfg,
                                   width, height, np.zeros(i.size, dtype=int))
        resistance.append((height, height / k_slab))
    for (h1, r1), (h2, r2) in zip(resistance, resistance[1:], strict=False):
        assert (r2 - r1) / (h2 - h1) * k_bulk == pytest.approx(1.0, abs=0.01)
    for dx in (7e-6, 10e-6):
        bed = bed_conductivity(make_config(dx=dx, fidelity="thermofluid", powder="rainfall"),
                               0)
        assert 0.01 <= bed["ratio_to_bulk"] <= 0.03


def test_retired_model_choices_are_unknown_keys():
    """The walls (mirror) and the heat flow inside grains (bulk) have no alternative
    left: their former keys are unknown configuration keys, and a surface model outside
    SURFACE_MODELS is refused by name."""
    from lpbf_env.config import SURFACE_MODELS, PowderConfig

    assert SURFACE_MODELS == ("meanfield", "csf")
    assert FluidConfig().surface_model == "meanfield"
    with pytest.raises(TypeError, match="wall_model"):
        make_config(wall_model="mirror")
    with pytest.raises(TypeError, match="contact_model"):
        make_config(powder={"model": "rainfall", "contact_model": "grain"})
    with pytest.raises(TypeError, match="contact_model"):
        PowderConfig(model="rainfall", contact_model="grain")
    with pytest.raises(ValueError, match="surface_model"):
        make_config(surface_model="pairwise")
    assert make_config(surface_model="csf").fluid.surface_model == "csf"
    # the plant's flow takes its configuration's values
    plant = ThermoFluidPlant(make_config(**SMALL, sound_speed=80.0, carman_kozeny=2e9))
    assert plant.params == FluidParams.from_config(plant.cfg.fluid, plant.cfg.material)
    assert (plant.params.sound_speed, plant.params.carman_kozeny) == (80.0, 2e9)


def test_skipping_the_properties_pass_after_a_flow_call_changes_nothing(monkeypatch):
    """After a flow call the plant updates the properties of the particles whose H it
    changed and the next thermal call skips its pass over every particle (``fresh``);
    forcing that pass back gives the same print bit for bit."""
    from lpbf_env.sph.thermal_plant import ThermalPlant

    fast, fast_results = _print(layers=2)
    calls = {"fresh": 0}
    original = ThermalPlant._advance_call

    def full_pass(self, *args, **kw):
        calls["fresh"] += int(bool(args[8] if len(args) > 8 else kw.get("fresh", False)))
        return original(self, *args[:8], fresh=False)

    monkeypatch.setattr(ThermalPlant, "_advance_call", full_pass)
    slow, slow_results = _print(layers=2)
    assert calls["fresh"] > 100  # the skipped passes were the common case
    for name in ("H", "T", "k", "kind", "x", "z", "u", "w", "rho"):
        assert np.array_equal(getattr(fast.particles, name), getattr(slow.particles, name)), name
    for a, b in zip(fast_results, slow_results, strict=True):
        assert np.array_equal(a.depth, b.depth) and a.theta_next == b.theta_next
