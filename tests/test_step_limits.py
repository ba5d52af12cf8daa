"""Where the explicit integrators fail: the plant's steps are stable, steps far past the
limit are stopped and named, and the guards catch what a perturbed physics does.

The whole map (every ratio, every dx) is ``scripts/studies/stability_map.py``; these
tests pin its two ends at one dx per integrator.
"""

import math

import numpy as np
import pytest

from lpbf_env.config import MaterialConfig, PowderConfig
from lpbf_env.sph import dem
from lpbf_env.sph.integrator import OK, advance_set
from lpbf_env.sph.stability import T_CAP, StabilityError, diffusion_dt_limit
from lpbf_env.sph.verification import step_limits as sl

RHO = MaterialConfig().density


# ------------------------------------------------------------------ conduction
def test_conduction_at_the_plants_step_is_stable():
    cell = sl.conduction_cell(7e-6, sl.plant_ratio("conduction"))
    print(f"conduction, dx = 7 um, ratio {cell.ratio}: {cell.status}, error {cell.error:.2e}")
    assert cell.status == sl.STABLE
    assert cell.error < 0.1 * sl.CONDUCTION_BOUND


def test_conduction_far_past_the_limit_is_stopped_and_named():
    cell = sl.conduction_cell(7e-6, 10.0)
    print(cell.message)
    assert cell.status == sl.DIVERGED
    assert "diverged" in cell.message and "stability limit" in cell.message
    assert "ratio 10" in cell.message or "ratio 9." in cell.message


def test_a_step_past_the_edge_that_stays_bounded_breaks_the_maximum_principle():
    # at 2x the limit (dx = 5 um) the highest mode grows without tripping the guard by
    # 15 ms; the temperatures leave the boundaries' range, which the map reports
    cell = sl.conduction_cell(5e-6, 2.0)
    print(cell.status, cell.message)
    assert cell.status == sl.INACCURATE and "maximum principle" in cell.message
    assert cell.extra["t_max"] > 3000.0 + sl.OVERSHOOT


def test_a_call_shorter_than_the_check_interval_is_checked_on_return():
    # 3 steps at 10x the limit, checks every 16 steps: only the check of the state a call
    # returns can see the divergence (before it, the call returned OK with T far out)
    from lpbf_env.sph.verification.thermal import block

    material = MaterialConfig()
    parts, mat = block(6, 40, 7e-6, 1.3, 293.0, 3000.0, material)
    dt = 10.0 * diffusion_dt_limit(parts.max_row_sum_over_mass(), material, 293.0)
    status, bad, _, _ = advance_set(parts, mat, dt, 3, 0.0, 0.0, 0.0, 0.0, 40e-6, 1e9, 0.0,
                                    0.0, 293.0, 0, 0, np.zeros((1, 5)), 0, 243.0, T_CAP, 16,
                                    np.zeros(3))
    print(f"status {status}, particle {bad}, T {parts.T[bad]:.4g} K")
    assert status != OK and bad >= 0


# ------------------------------------------------------------------ flow
def test_flow_at_the_plants_step_is_stable():
    cell = sl.flow_cell(10e-6, sl.plant_ratio("flow"))
    print(f"flow, dx = 10 um, ratio 1: {cell.status}, RMS {cell.error:.2e} dx, "
          f"binding {cell.limit_name}")
    assert cell.status == sl.STABLE
    assert cell.limit_name == "acoustic"


def test_flow_far_past_the_limit_is_stopped_and_named():
    cell = sl.flow_cell(10e-6, 6.0)
    print(cell.message)
    assert cell.status == sl.DIVERGED
    assert "flow diverged" in cell.message and "acoustic limit" in cell.message


def test_flow_column_too_coarse_for_the_grain_is_named():
    cell = sl.flow_cell(14e-6, 1.0)
    assert cell.status == sl.FAILED and "3.5 dx" in cell.message


# ------------------------------------------------------------------ DEM contact
def test_contact_at_the_plants_step_is_stable_and_past_the_limit_the_guard_stops_it():
    ratio = sl.plant_ratio("contact", 7e-6)
    assert ratio == pytest.approx(0.1226, abs=1e-3)  # t_c / 20 over the damped Verlet limit
    col = sl.column("contact", 7e-6, [1.5])  # the column adds the plant's own ratio
    for c in col:
        print(f"contact, ratio {c.ratio:.4f}: {c.status}, error {c.error:.3g}; {c.message}")
    assert [c.ratio for c in col] == [round(ratio, 4), 1.5]
    assert col[0].status == sl.STABLE and col[0].error < sl.CONTACT_BOUND
    assert col[1].status == sl.DIVERGED and "kinetic energy exceeded" in col[1].message
    assert col[0].extra["reference_error"] < 0.1 * sl.CONTACT_BOUND


def test_a_grain_whose_rim_has_no_particle_on_its_axis_lands_astride():
    # dx = 14 um: four rim particles at +-45 degrees; the two lowest land astride the
    # surface particle, and the grain still rebounds with about the set restitution
    r = dem.normal_impact(PowderConfig(), RHO, 0.5, surface_radius=7e-6)
    print(f"dx = 14 um: restitution {r['restitution']:.4f}")
    assert r["restitution"] == pytest.approx(0.5, abs=0.03)


def test_an_impact_past_the_limit_is_stopped_by_the_energy_guard():
    tc = sl.contact_limit(7e-6)[1]
    with pytest.raises(StabilityError, match="kinetic energy exceeded"):
        dem.normal_impact(PowderConfig(), RHO, 0.5, surface_radius=3.5e-6, dt=0.6 * tc)


def test_verlet_limit_is_half_the_contact_time_less_the_damping():
    m, reff, estar, v = 1e-9, 2e-6, 1e9, 0.5
    ratio = dem.hertz_contact_time(m, reff, estar, v) / dem.verlet_dt_limit(m, reff, estar, v)
    assert ratio == pytest.approx(2.016, abs=2e-3)
    # independent of the scales (both are (m^2 / (R E^2 v))^(1/5) times a number)
    assert (dem.hertz_contact_time(8 * m, reff / 3, 5 * estar, 2 * v)
            / dem.verlet_dt_limit(8 * m, reff / 3, 5 * estar, 2 * v)) == pytest.approx(ratio)
    # the damping of e = 0.5 (zeta = 0.197) lowers it to 2 (sqrt(1 + zeta^2) - zeta)
    alpha = dem.restitution_damping(0.5)
    damped = dem.verlet_dt_limit(m, reff, estar, v, alpha) / dem.verlet_dt_limit(m, reff, estar, v)
    assert damped == pytest.approx(0.823, abs=2e-3)


def test_the_damped_limit_is_where_one_linear_step_leaves_the_unit_circle():
    # the scheme on x'' = -w^2 x - 2 zeta w x' with the damping at the half-step velocity:
    # its step's spectral radius crosses 1 at w dt = 2 (sqrt(1 + zeta^2) - zeta)
    zeta = dem.restitution_damping(0.5) / (2.0 * np.sqrt(1.5))

    def step(state, h):  # the scheme of dem._run_chunk, in units of 1 / w; h = w dt
        x, v, f = state
        v_half = v + 0.5 * h * f
        x = x + h * v_half
        f = -x - 2.0 * zeta * v_half  # the damping reads the half-step velocity
        return np.array([x, v_half + 0.5 * h * f, f])

    def radius(h):
        m = np.column_stack([step(e, h) for e in np.eye(3)])
        return max(abs(np.linalg.eigvals(m)))

    edge = 2.0 * (np.sqrt(1.0 + zeta ** 2) - zeta)
    print(f"zeta {zeta:.3f}: radius {radius(0.98 * edge):.4f} at 0.98 edge, "
          f"{radius(1.02 * edge):.4f} at 1.02")
    assert radius(0.98 * edge) <= 1.0 + 1e-12 < radius(1.02 * edge)


def _flat(length, dx=7e-6):
    col_x = (np.arange(int(round(length / dx))) + 0.5) * dx
    return dem.exposed_surface(col_x, np.full(col_x.size, -0.5 * dx), dx)


def test_settling_far_past_the_step_is_stopped_and_named():
    sx, sz, sr = _flat(0.3e-3)
    args = (np.random.default_rng(0), sx, sz, sr, 40e-6, 0.3e-3, PowderConfig(), RHO, 7e-6)
    bed = dem.settle_layer(*args)  # the plant's step settles
    tc = bed.stats["contact_time_s"]
    with pytest.raises(StabilityError, match="diverged") as info:
        dem.settle_layer(*args, dt=1.5 * tc)
    print(info.value)
    assert "contact time" in str(info.value)


def test_the_bed_energy_guard_sees_a_contact_that_gives_energy(monkeypatch):
    # the physics the guard protects: damped contacts only dissipate. Flip the damping's
    # sign (an energy source in every contact) at the plant's own step: it must trip.
    sx, sz, sr = _flat(0.3e-3)
    args = (np.random.default_rng(0), sx, sz, sr, 40e-6, 0.3e-3, PowderConfig(), RHO, 7e-6)
    alpha = dem.restitution_damping(PowderConfig().restitution)
    monkeypatch.setattr(dem, "restitution_damping", lambda e: -3.0 * alpha)
    with pytest.raises(StabilityError, match="kinetic energy"):
        dem.settle_layer(*args)


def test_a_bed_that_pours_its_energy_out_through_deleting_walls_is_stopped(monkeypatch):
    # with walls that delete, the grains leaving carry their kinetic energy out: the
    # guard counts it, and an emptied bed is not a settled one
    sx, sz, sr = _flat(0.3e-3)
    args = (np.random.default_rng(0), sx, sz, sr, 40e-6, 0.3e-3, PowderConfig(), RHO, 7e-6)
    alpha = dem.restitution_damping(PowderConfig().restitution)
    monkeypatch.setattr(dem, "restitution_damping", lambda e: -0.3 * alpha)
    with pytest.raises((StabilityError, dem.SettlingError)) as info:
        dem.settle_layer(*args, closed_box=False)
    print(info.value)


def test_forced_dt_is_validated():
    sx, sz, sr = _flat(0.3e-3)
    with pytest.raises(ValueError, match="dt="):
        dem.settle_layer(np.random.default_rng(0), sx, sz, sr, 40e-6, 0.3e-3, PowderConfig(),
                         RHO, 7e-6, dt=-1.0)
    with pytest.raises(ValueError, match="dt="):
        dem.settle_layer(np.random.default_rng(0), sx, sz, sr, 40e-6, 0.3e-3, PowderConfig(),
                         RHO, 7e-6, dt=math.nan)


# ------------------------------------------------------------------ the map's bookkeeping
def test_boundary_reads_the_columns():
    cells = [sl.Cell("flow", 7e-6, r, r, 1.0, "acoustic", s, 0.0, 0.05, 1)
             for r, s in ((0.5, sl.STABLE), (1.0, sl.STABLE), (2.0, sl.INACCURATE),
                          (3.0, sl.DIVERGED), (4.0, sl.DIVERGED))]
    b = sl.boundary(cells)[7e-6]
    assert b == {"stable_up_to": 1.0, "first_diverged": 3.0}
    d = cells[3].as_dict()
    assert d["status"] == sl.DIVERGED and d["error"] == 0.0
    inf = sl.Cell("flow", 7e-6, 3.0, 3.0, 1.0, "acoustic", sl.DIVERGED, math.inf, 0.05, 1)
    assert inf.as_dict()["error"] is None  # JSON has no infinity


def test_a_finished_run_with_a_non_finite_error_is_not_classified():
    with pytest.raises(AssertionError, match="did not see"):
        sl._classify(math.nan, 0.01)
