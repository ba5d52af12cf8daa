"""Flow equations of the thermo-fluid fidelity against analytic solutions and
conservation laws (errors are printed: pytest -s)."""

import math

import numba
import numpy as np
import pytest

from lpbf_env.sph.cells import VerletList
from lpbf_env.sph.flow import E_SURFACE_WORK, PARALLEL_MIN, FlowState, run
from lpbf_env.sph.fluid import (
    FLUID,
    WALL,
    FluidParams,
    elastic_energy,
    pressure_of,
    rates,
    volumes_and_pressure,
    wall_state,
)
from lpbf_env.sph.kernels import SUPPORT, wendland_dwdr, wendland_w
from lpbf_env.sph.neighbors import build_csr
from lpbf_env.sph.stability import (
    StabilityError,
    binding_limit,
    check_sound_speed,
    flow_dt_limits,
)
from lpbf_env.sph.surface import (
    colour_gradient,
    corrected_gradient,
    curvature,
    pair_kernel,
    pair_kernel_constants,
    unit_normals,
)
from lpbf_env.sph.verification import fluid as fv


def _ring_disc(radius_cells: float, dx: float = 1.0):
    """A disc of radius R = radius_cells dx packed in rings of spacing dx (a smooth
    surface, unlike the staircase of a lattice disc); the outer ring at R - dx / 2."""
    xs, zs = [np.zeros(1)], [np.zeros(1)]
    r = radius_cells * dx - 0.5 * dx
    while r > 0.75 * dx:
        m = int(round(2 * np.pi * r / dx))
        a = 2 * np.pi * np.arange(m) / m
        xs.append(r * np.cos(a))
        zs.append(r * np.sin(a))
        r -= dx
    return np.concatenate(xs), np.concatenate(zs)


def test_verlet_list_holds_every_pair_after_moves():
    rng = np.random.default_rng(3)
    h = 1.3
    x = rng.uniform(0, 30, 900)
    z = rng.uniform(0, 30, 900)
    vl = VerletList(x, z, h)
    for _ in range(20):
        x += rng.normal(0, 0.05, x.size)
        z += rng.normal(0, 0.05, z.size)
        vl.update(x, z)
        ip, ind = build_csr(x, z, SUPPORT * h)  # brute truth at the current positions
        for i in range(0, x.size, 37):
            true = set(ind[ip[i]:ip[i + 1]])
            listed = set(vl.indices[vl.indptr[i]:vl.indptr[i + 1]])
            assert true <= listed
    assert 1 < vl.n_builds < 21  # rebuilt on displacement, not every step


def test_disc_normals_and_curvature():
    radius = 12.0
    x, z = _ring_disc(radius)
    r_out = radius - 0.5  # the curvature of the outer ring
    h = 1.3
    ip, ind = build_csr(x, z, SUPPORT * h)
    n = x.size
    vol = np.ones(n)
    c, gx, gz, nx, nz, kappa = (np.zeros(n) for _ in range(6))
    rel = np.zeros(n, dtype=np.int8)
    colour_gradient(x, z, vol, ip, ind, h, c, gx, gz)
    unit_normals(gx, gz, h, 0.1, nx, nz, rel)
    curvature(x, z, vol, nx, nz, rel, np.ones(n, dtype=np.int8), ip, ind, h, kappa)
    # the two outer rings (the ring packing leaves a gap near the centre, flagged as surface)
    r = rel.astype(bool) & (np.hypot(x, z) > radius - 2.0)
    assert r.sum() == np.sum(np.hypot(x, z) > radius - 1.0)  # the whole outer ring
    radial = (nx[r] * x[r] + nz[r] * z[r]) / np.hypot(x[r], z[r])
    k_mean = kappa[r].mean() * r_out
    print(f"disc R = {radius} dx: {r.sum()} surface particles, min cos(normal, radial) "
          f"{radial.min():.3f}, mean kappa R = {k_mean:.3f}, spread {kappa[r].std() * r_out:.3f}")
    assert radial.min() > 0.95
    assert abs(k_mean - 1.0) < 0.02
    assert kappa[r].std() * r_out < 0.05


def test_hydrostatic_column_pressure_within_two_percent():
    res = fv.hydrostatic_column(n_x=10, n_z=20, t_end_periods=15.0)
    print(f"hydrostatic column ({res['n_fluid']} fluid particles, H = 20 dx, "
          f"{res['steps']} steps): max |p - rho g (H - z)| / (rho g H) = {res['error']:.3%}, "
          f"bottom {res['p_bottom']:.1f} Pa vs {res['p_bottom_exact']:.1f} Pa, "
          f"max speed {res['speed']:.1e} sqrt(gH)")
    assert res["error"] < 0.02
    assert abs(res["p_bottom"] / res["p_bottom_exact"] - 1) < 0.005
    assert res["speed"] < 2e-3  # at rest


def test_square_patch_relaxes_to_laplace_disc():
    res = fv.laplace_square()
    print(f"square -> disc ({res['n']} particles, R = {res['radius']:.3f} m): pressure jump "
          f"{res['dp']:.4f} Pa vs sigma/R = {res['dp_exact']:.4f} Pa, error {res['error']:.2%}, "
          f"circularity {res['circularity']:.3f}")
    assert res["error"] < 0.05
    assert res["circularity"] < 0.03


def test_square_patch_relaxes_to_laplace_disc_meanfield():
    """The mean-field pair force (:mod:`lpbf_env.sph.mean_field`, the plant's surface model,
    on the plant's kernels H = 3 dx, B = 1.5 dx): the square becomes a disc and its
    mechanical pressure (the equation of state's plus the pair force's virial) is the
    Laplace value within the 10 % bound (measured 5.6 % high, 1.872 against 1.772 Pa;
    outline spread 1.0 %, farthest particle 1.044 R; from a 0.2 dx jittered start 10.6 %
    high, over the bound, not asserted here). Without the virial the inner pressure reads
    0.552 Pa: the relaxed disc is packed closer than its density field says (inner kernel
    sum 1.18, docs/thermofluid.md "Packing"), and that packing is the virial's +1.32 Pa."""
    res = fv.laplace_square(surface_model="meanfield")
    print(f"mean-field square: pressure {res['dp']:.3f} Pa vs sigma/R = {res['dp_exact']:.3f} Pa, "
          f"error {res['error']:.2%}, circularity {res['circularity']:.3f}, "
          f"farthest {res['corner']:.3f} R")
    assert res["error"] < 0.10
    assert res["circularity"] < 0.03
    assert res["corner"] < 1.05  # the square's corners start at 1.25 R


@pytest.mark.parametrize("model", [
    pytest.param("csf", id="csf"),
    pytest.param("meanfield", id="meanfield", marks=pytest.mark.xfail(strict=True, reason=(
        "the mean-field pair force's square packs its disc closer than its density field "
        "says: inner kernel sum 1.179 against continuity density 1.0003 rho0 after two "
        "viscous times (the density diffusion smooths the compression out of the field; "
        "1.010 without it)"))),
])
def test_relaxed_drop_is_packed_as_its_density_says(model):
    """The particles' packing and their density field agree: on the relaxed Laplace square
    the inner particles' kernel sum (their packing, the volume they fill) is within 2 % of
    their continuity density over rho0 (the CSF: 1.0097 against 1.0011). A packing the
    density field does not see is a compression the equation of state does not resist."""
    st, radius, t_visc = fv.square_patch(20, 1.0, 1.0, 1.0, 0.25, 1.3, model, 0.0, 0)
    run(st, 2.0 * t_visc)
    f = st.fields()
    inner = np.hypot(st.x - st.x.mean(), st.z - st.z.mean()) < 0.5 * radius
    packing, density = float(f["c"][inner].mean()), float(st.rho[inner].mean())
    print(f"{model}: inner kernel sum {packing:.4f}, continuity density {density:.5f} rho0")
    assert abs(packing - density) < 0.02


def test_meanfield_cohesion_is_conservative():
    """The pair force derives from its potential E = -2 a sum_pairs m_i m_j (W_H - W_B)
    (:func:`lpbf_env.sph.mean_field.cohesion_energy`, a k-d tree apart from the flow's
    kernels): over a stretch of the relaxation the work the flow books for it (the surface
    work of the ledger) is minus the change of E to the integrator's error, which falls
    with the time step (measured 4.0e-5, 5.3e-6 and 7.6e-7 of the work at safety 1, 1/2
    and 1/4: a force that did not derive from E would leave a residual that does not),
    and the pairs leave the drop's momentum at zero (round-off)."""
    from lpbf_env.sph.fluid import FP_MFA, FP_MFB, FP_MFH
    from lpbf_env.sph.mean_field import cohesion_energy

    residuals = []
    for safety in (1.0, 0.5):
        # a free 14 x 14 square from positions jittered by 0.1 dx
        st, _, _ = fv.square_patch(n=14, surface_model="meanfield", jitter=0.1, seed=3)
        fp = st.fp

        def energy(st=st, fp=fp):
            return cohesion_energy(st.x, st.z, st.mass, st.fluid, fp[FP_MFA], fp[FP_MFH],
                                   fp[FP_MFB])

        e0 = energy()
        run(st, 0.2, safety=safety)  # 0.2 s: the corners still move in at 0.6 capillary speeds
        work = st.energy[E_SURFACE_WORK]
        print(f"safety {safety}: cohesion energy change {energy() - e0:.6e} J/m, surface work "
              f"{work:.6e} J/m")
        assert work > 0.0
        residuals.append(abs(energy() - e0 + work) / work)
        momentum = np.hypot(np.sum(st.mass * st.u), np.sum(st.mass * st.w))
        assert momentum < 1e-12 * np.sum(st.mass * np.hypot(st.u, st.w))
    assert residuals[0] < 1e-4
    assert residuals[1] < residuals[0] / 4.0


def test_flow_parameters_come_from_the_configuration_only():
    """FluidParams.from_config takes every plant value from the configuration, field by
    field, and FluidParams has no defaults of its own for them (a second set could
    drift from the plant's); an override replaces one; unknown models are refused."""
    from lpbf_env.config import FluidConfig, MaterialConfig

    fc = FluidConfig(sound_speed=80.0, viscosity=5e-3, surface_tension=1.5, dsigma_dT=-1e-4,
                     carman_kozeny=2e9, density_diffusion=0.05, surface_model="csf")
    mc = MaterialConfig(density=7000.0, liquidus=1750.0)
    p = FluidParams.from_config(fc, mc)
    assert (p.density, p.sound_speed, p.viscosity, p.surface_tension, p.dsigma_dT,
            p.surface_tension_temperature, p.delta, p.carman_kozeny, p.surface_model) == (
        7000.0, 80.0, 5e-3, 1.5, -1e-4, 1750.0, 0.05, 2e9, "csf")
    assert FluidParams.from_config(fc, mc, sound_speed=20.0).sound_speed == 20.0
    with pytest.raises(TypeError):
        FluidParams(density=7900.0)
    with pytest.raises(TypeError):
        FluidParams.from_config(fc, mc, wall_model="mirror")
    with pytest.raises(ValueError, match="surface_model"):
        FluidParams.from_config(fc, mc, surface_model="pairwise").array(1e-6, 1.3e-6)


def test_meanfield_rejects_kernels_out_of_order():
    """0 < B < H: with B >= H the pair force would repel at long range and pull at short."""
    with pytest.raises(ValueError, match="cohesion_range"):
        fv.lab_params(surface_model="meanfield", cohesion_range=1.3).array(1e-6, 1.3e-6)
    with pytest.raises(ValueError, match="background_range"):
        fv.lab_params(surface_model="meanfield", background_range=3.0).array(1e-6, 1.3e-6)
    fv.lab_params(surface_model="meanfield", background_range=1.0).array(1e-6, 1.3e-6)


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_thermocapillary_film_surface_speed_and_direction(sign):
    res = fv.thermocapillary_film(sign=sign, t_end_visc=6.0)
    print(f"thermocapillary film sign {sign:+.0f} ({res['steps']} steps): top-row speed "
          f"{res['u_top']:.3e} vs profile {res['u_top_exact']:.3e} m/s ({res['error']:.1%}); "
          f"fitted surface speed {res['u_surface']:.3e} vs tau d/(4 mu) = "
          f"{res['u_surface_exact']:.3e} m/s ({res['surface_error']:.1%}); "
          f"net flux {res['net_flux']:+.3f} u_s d; profile error {res['profile_error']:.1%}")
    # the surface runs towards higher surface tension: -x when dsigma/dT < 0 (T rises with x)
    assert np.sign(res["u_top"]) == np.sign(res["tau"]) == sign
    assert res["error"] < 0.15
    assert res["surface_error"] < 0.15
    assert abs(res["net_flux"]) < 0.05


def _meanfield_film(sign: float) -> dict:
    # sigma0 = 2e-3 N/m: the film's c0 of 1 m/s is too soft for the pair force's partial
    # pressure at the default 0.02 N/m (test below); the flat film's flow does not depend
    # on sigma0
    return fv.thermocapillary_film(sign=sign, t_end_visc=6.0, surface_model="meanfield",
                                   sigma0=2e-3)


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_thermocapillary_film_meanfield_surface_speed(sign):
    """The plant's combination: the normal part of surface tension from the mean-field
    pair force, the Marangoni stress from the CSF tangential term. The surface speed of
    the fitted no-slip quadratic is tau d / (4 mu) within 1.0 % (bound 2 %), and the
    direction flips with dsigma/dT (the profile and its net flux: below)."""
    res = _meanfield_film(sign)
    print(f"mean-field film {sign:+.0f}: fitted surface speed {res['surface_error']:.1%} off, "
          f"top row {res['error']:.1%} off, net flux {res['net_flux']:+.3f}, profile error "
          f"{res['profile_error']:.1%}")
    assert np.sign(res["u_surface"]) == np.sign(res["tau"]) == sign
    assert res["surface_error"] < 0.02


@pytest.mark.xfail(strict=True, reason="under the mean-field pair force the top row of the "
                   "film runs 42 % faster than the analytic profile at its height, the return "
                   "flow below is flattened (profile error 36 % of u_s; the CSF: 0.1 % and "
                   "7.4 %) and the rows' net flux is -16 % of u_s d (the retired model: 31 %, "
                   "30 %, 2.3 %)")
def test_thermocapillary_film_meanfield_profile():
    res = _meanfield_film(-1.0)
    assert res["error"] < 0.15
    assert res["profile_error"] < 0.15
    assert abs(res["net_flux"]) < 0.05


def test_meanfield_rejects_a_pair_force_the_liquid_cannot_bear():
    """Each part of the pair force is a mean-field pressure a rho0^2 that the equation of
    state carries at the surface; the film's c0 of 1 m/s with sigma0 = 0.02 N/m has
    a rho0^2 = 0.63 rho0 c0^2 (bound 0.25), and without the check it diverged in 5 steps."""
    with pytest.raises(ValueError, match="partial pressure"):
        fv.thermocapillary_film(t_end_visc=0.1, surface_model="meanfield")


def test_mass_conserved_exactly_and_energy_ledger_closes():
    res = fv.dam_break_energy(t_end=0.3)
    print(f"dam break: released {res['released']:.1f} J/m, kinetic {res['kinetic']:.1f}, heat "
          f"{res['heat']:.2f}, wall work {res['wall_work']:.2%} of released, ledger drift "
          f"{res['drift']:.1e}")
    assert res["mass"][0] == res["mass"][1]
    assert res["n_fluid"][0] == res["n_fluid"][1]
    assert abs(res["drift"]) < 1e-4
    assert res["heat"] > 0 and abs(res["wall_work"]) < 0.02
    assert res["ledger_heat"] == pytest.approx(res["heat"], rel=1e-9)


def test_mirror_walls_give_back_their_work():
    """A sloshing box without gravity: with mirror walls kinetic + compression + heat is
    conserved (residual measured -2.1e-4 of the initial energy at half the binding step,
    -2.3e-4 at a quarter: the floor of the diffusion and viscous bookings); walls whose
    pressure work has no partner in the continuity equation fail this by tens of %."""
    res = fv.sloshing_box()
    print(f"sloshing box, mirror walls ({res['steps']} steps): residual "
          f"{res['residual']:+.2e}, booked wall work {res['wall_work']:+.3f}, heat "
          f"{res['heat']:.3f} of the initial energy")
    assert res["heat"] > 0.5  # the viscosity took most of it
    assert abs(res["residual"]) < 1e-3


def test_energy_conserved_without_walls():
    """A free shear wave: kinetic + compression + heat (viscous and diffusion) is
    conserved to the integrator's O(dt^2) defect."""
    n, dx = 20, 0.05
    i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x, z = (i.ravel() + 0.5) * dx, (k.ravel() + 0.5) * dx
    params = fv.lab_params(density=1000.0, sound_speed=60.0, viscosity=5.0, surface_tension=0.0,
                           dsigma_dT=0.0, gravity=(0.0, 0.0), carman_kozeny=0.0,
                           surface_model="csf")
    st = FlowState(x=x, z=z, mass=np.full(x.size, 1000 * dx * dx),
                   phase=np.full(x.size, FLUID, dtype=np.int8), dx=dx, h=1.3 * dx,
                   params=params, u=2.0 * np.sin(np.pi * z))
    e0 = sum(st.mechanical_energy())
    run(st, 0.2)
    e1 = sum(st.mechanical_energy())
    heat = float(np.dot(st.mass, st.H))
    print(f"shear wave: kinetic lost {e0 - e1:.3f} J/m, heat {heat:.3f} J/m")
    assert heat > 0.01 * e0
    assert abs(e1 + heat - e0) < 1e-7 * e0


@pytest.mark.parametrize("gamma", [1.0, 7.0])
def test_compression_energy_is_the_integral_of_the_equation_of_state(gamma):
    """e(rho) = int_rho0^rho p / rho'^2 d rho' (J/kg), against a quadrature of p."""
    fp = fv.lab_params(density=1000.0, sound_speed=20.0, eos_gamma=gamma,
                       surface_model="csf").array(0.05, 0.065)
    for rho in (950.0, 1000.0, 1040.0):
        r = np.linspace(1000.0, rho, 20001)
        f = np.array([pressure_of(v, fp) for v in r]) / r ** 2
        quad = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)))
        assert elastic_energy(rho, fp) == pytest.approx(quad, rel=1e-6, abs=1e-12)


def test_mushy_damping_turns_kinetic_energy_into_heat():
    res = fv.dam_break_energy(t_end=0.2, mushy=0.3)
    free = fv.dam_break_energy(t_end=0.2)
    print(f"mushy column (f = 0.3): kinetic {res['kinetic']:.2e} vs {free['kinetic']:.1f} J/m "
          f"liquid, heat {res['heat']:.3f} J/m, ledger drift {res['drift'] * res['released']:.1e} "
          f"J/m")
    assert res["kinetic"] < 0.05 * free["kinetic"]
    # nearly all of the (small) released energy is damped into heat; the ledger closes
    assert abs(res["drift"] * res["released"]) < 1e-3 * res["heat"]


def _pool(n_x: int, n_z: int) -> FlowState:
    """A liquid layer on walls with gravity, surface tension and a Marangoni stress
    (the thermocapillary film's set-up), disturbed so that every term is non-zero."""
    depth = 1e-3
    dx = depth / n_z
    x, z, phase = fv.box(n_x, n_z, dx, wall_height=n_z)
    fl = phase == FLUID
    rng = np.random.default_rng(5)
    x = np.where(fl, x + rng.uniform(-0.02, 0.02, x.size) * dx, x)
    z = np.where(fl, z + rng.uniform(-0.02, 0.02, x.size) * dx, z)
    params = fv.lab_params(density=1000.0, sound_speed=1.0, viscosity=0.5 * 1.3 * dx * 1000.0,
                           surface_tension=0.02, dsigma_dT=-2e-6, surface_tension_temperature=0.0,
                           gravity=(0.0, -10.0), carman_kozeny=1e3, surface_model="csf")
    return FlowState(x=x, z=z, mass=np.full(x.size, 1000.0 * dx * dx), phase=phase, dx=dx,
                     h=1.3 * dx, params=params, u=np.where(fl, 1e-3 * np.sin(x / depth), 0.0),
                     w=np.where(fl, 1e-3 * np.cos(3 * x / depth), 0.0),
                     rho=np.where(fl, 1000.0 * (1 + 70.0 * np.clip(depth - z, 0, None)) ** (1 / 7),
                                  1000.0),
                     T=fv.film_temperature(x, n_x * dx, depth, 1e3), fof=np.full(x.size, 0.8))


def test_pair_kernel_is_the_wendland_kernel():
    h = 1.3e-5
    r = np.linspace(1e-3, 1.999, 500) * h
    inv_h, cw, cf = pair_kernel_constants(h)
    for ri in r:
        w, f = pair_kernel(ri * ri, inv_h, cw, cf)
        assert w == pytest.approx(float(wendland_w(ri, h)), rel=1e-12, abs=1e-14 / h ** 2)
        assert f == pytest.approx(float(wendland_dwdr(ri, h)) / ri, rel=1e-12,
                                  abs=1e-14 / h ** 4)


@pytest.mark.parametrize("n_x, n_z", [(20, 10), (60, 16)])
def test_fused_evaluation_equals_the_separate_kernels(n_x, n_z):
    """One evaluation of the flow (two fused passes over the pair cache, threaded from
    PARALLEL_MIN particles) gives bit for bit what the separate kernels give in sequence:
    walls, colour field, normals, curvature (after every normal), grad T, rates."""
    st = _pool(n_x, n_z)
    assert (st.x.size >= PARALLEL_MIN) == (n_x == 60)  # the serial and the threaded path
    f = st.fields()
    n = st.x.size
    ip, ind, h, fp = st.indptr, st.indices, st.h, st.fp
    vol, p, ug, wg, c, gx, gz, nx, nz, kap, tx, tz = (np.zeros(n) for _ in range(12))
    rel = np.zeros(n, dtype=np.int8)
    member = (st.phase == FLUID).astype(np.int8)
    rho = st.rho.copy()
    volumes_and_pressure(rho, st.mass, st.phase, fp, vol, p)
    wall_state(st.x, st.z, st.u, st.w, rho, p, st.phase, ip, ind, fp, ug, wg)
    colour_gradient(st.x, st.z, vol, ip, ind, h, c, gx, gz)
    unit_normals(gx, gz, h, st.params.normal_threshold, nx, nz, rel)
    curvature(st.x, st.z, vol, nx, nz, rel, member, ip, ind, h, kap)
    corrected_gradient(st.x, st.z, vol, st.T, ip, ind, h, tx, tz)
    out = {k: np.zeros(n) for k in ("drho", "au", "aw", "sx", "sz", "q", "pw")}
    rates(st.x, st.z, st.u, st.w, rho, p, vol, st.mass, st.phase, ug, wg, st.T, gx, gz, nx, nz,
          rel, kap, tx, tz, ip, ind, fp, *out.values())
    ref = dict(vol=vol, p=p, rho=rho, ug=ug, wg=wg, c=c, gcx=gx, gcz=gz, nx=nx, nz=nz,
               kappa=kap, gtx=tx, gtz=tz, reliable=rel.astype(bool), **out)
    assert np.count_nonzero(kap) > 10 and np.abs(f["sx"]).max() > 0  # surface forces act
    for k, v in ref.items():
        assert np.array_equal(f[k], v), k


def test_walls_seeing_only_fluid_change_nothing():
    """The evaluations read each wall's row cut to its fluid neighbours
    (flow.walls_see_fluid): the walls' ghost velocities and pressures and every fluid
    rate are those of the full list, bit for bit (the mean-field cohesion included,
    whose fluid rows reach the walls)."""
    from lpbf_env.sph.flow import walls_see_fluid

    st = _pool(20, 10)
    st = FlowState(x=st.x, z=st.z, mass=st.mass, phase=st.phase, dx=st.dx, h=st.h,
                   params=fv.lab_params(density=1000.0, sound_speed=3.0,
                                        viscosity=0.5 * 1.3 * st.dx * 1000.0,
                                        surface_tension=0.02, dsigma_dT=-2e-6,
                                        surface_tension_temperature=0.0, gravity=(0.0, -10.0),
                                        carman_kozeny=1e3, surface_model="meanfield"),
                   u=st.u, w=st.w, rho=st.rho, T=st.T, fof=st.fof)
    lp, li = walls_see_fluid(st.indptr, st.indices, st.phase)
    fl = st.phase == FLUID
    n = st.x.size
    for i in range(n):  # the cut rows: a wall's fluid neighbours in order, fluid rows whole
        row = st.indices[st.indptr[i]:st.indptr[i + 1]]
        want = row if fl[i] else row[fl[row]]
        assert np.array_equal(li[lp[i]:lp[i + 1]], want)
    # the walls' rows were cut (to 0.83 of the entries: the rows reach the pair force's
    # 2H = 6 dx, so a wall row near the pool keeps many fluid entries)
    assert li.size < 0.9 * st.indices.size
    res = []
    for ip, ind in ((st.indptr, st.indices), (lp, li)):
        vol, p, ug, wg, c, gx, gz, nx, nz, kap, tx, tz = (np.zeros(n) for _ in range(12))
        rel = np.zeros(n, dtype=np.int8)
        member = fl.astype(np.int8)
        rho = st.rho.copy()
        volumes_and_pressure(rho, st.mass, st.phase, st.fp, vol, p)
        wall_state(st.x, st.z, st.u, st.w, rho, p, st.phase, ip, ind, st.fp, ug, wg)
        colour_gradient(st.x, st.z, vol, ip, ind, st.h, c, gx, gz)
        unit_normals(gx, gz, st.h, st.params.normal_threshold, nx, nz, rel)
        curvature(st.x, st.z, vol, nx, nz, rel, member, ip, ind, st.h, kap)
        corrected_gradient(st.x, st.z, vol, st.T, ip, ind, st.h, tx, tz)
        out = {k: np.zeros(n) for k in ("drho", "au", "aw", "sx", "sz", "q", "pw")}
        rates(st.x, st.z, st.u, st.w, rho, p, vol, st.mass, st.phase, ug, wg, st.T, gx, gz,
              nx, nz, rel, kap, tx, tz, ip, ind, st.fp, *out.values())
        res.append({"ug": ug, "wg": wg, "p": p, **{k: v[fl] for k, v in out.items()}})
    assert np.abs(res[0]["sx"]).max() > 0 and np.abs(res[0]["ug"]).max() > 0
    for k in res[0]:
        assert np.array_equal(res[0][k], res[1][k]), k


def test_flow_is_bitwise_deterministic_across_thread_counts():
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs two Numba threads")
    out = []
    before = numba.get_num_threads()
    try:
        for threads in (1, 2, 2):
            numba.set_num_threads(threads)
            res = fv.laplace_square(n=12, t_end=0.3)  # serial path
            lap = fv.laplace_square(n=32, t_end=0.05)  # threaded path
            lapm = fv.laplace_square(n=32, t_end=0.05, surface_model="meanfield")
            st = _pool(60, 16)  # threaded, with walls, gravity, Marangoni and damping
            run(st, 60 * 0.25 * st.h / st.params.sound_speed)
            out.append((res["dp"], res["circularity"], res["speed"], lap["dp"], lap["speed"],
                        lapm["dp"], lapm["speed"],
                        st.x.tobytes(), st.u.tobytes(), st.rho.tobytes(), st.H.tobytes(),
                        st.energy.tobytes(), st.rebuilds))
    finally:
        numba.set_num_threads(before)
    assert lap["n"] >= PARALLEL_MIN and st.x.size >= PARALLEL_MIN
    assert out[0] == out[1] == out[2]


def test_step_limits_and_divergence_guard():
    lim = flow_dt_limits(h=9.1e-6, c0=20.0, v_max=1.0, nu=6.7e-3 / 7900, rho=7900.0,
                         sigma=1.8, a_max=1e5)
    name, value = binding_limit(lim)
    assert name == "acoustic" and value == pytest.approx(0.25 * 9.1e-6 / 21.0)
    assert lim["capillary"] == pytest.approx(0.25 * math.sqrt(7900 * 9.1e-6 ** 3
                                                              / (2 * math.pi * 1.8)))
    with pytest.raises(StabilityError, match="raise sound_speed"):
        check_sound_speed(20.0, 2.5)
    check_sound_speed(20.0, 1.5)
    # a forced step far above the acoustic limit diverges and is named, not NaN
    x, z, phase = fv.box(10, 10, 0.05)
    params = fv.lab_params(density=1000.0, sound_speed=10.0, viscosity=1.0, surface_tension=0.0,
                           dsigma_dT=0.0, gravity=(0.0, -9.81), carman_kozeny=0.0,
                           surface_model="csf")
    st = FlowState(x=x, z=z, mass=np.full(x.size, 1000 * 0.05 ** 2), phase=phase, dx=0.05,
                   h=0.065, params=params)
    with pytest.raises(StabilityError) as exc:
        run(st, 1.0, dt=20 * 0.25 * 0.065 / 10.0)
    msg = str(exc.value)
    assert "flow diverged at step" in msg and "acoustic limit" in msg and "particle" in msg


def test_rate_coupling_conserves_energy_on_a_moving_hot_spot():
    """The thermo-fluid plant's own coupled step (conduction, laser, flow) on a small
    block: the thermal balance closes to round-off with the flow heat as a source."""
    from lpbf_env.sph.verification.coupling import moving_hot_spot

    res = moving_hot_spot()
    print(f"moving hot spot: {res['thermal_steps']} thermal steps of {res['dt_thermal']:.2e} s, "
          f"{res['flow_steps_per_thermal']:.1f} flow steps each, {res['n_liquid_end']} "
          f"liquid particles at the end, peak {res['t_peak']:.0f} K, {res['v_peak']:.2f} m/s; "
          f"thermal balance residual {res['relative_residual']:.1e} of the input")
    assert res["n_liquid_end"] > 5 and res["v_peak"] > 0.1  # it melted and flowed
    # ... and the walls did not pump the small pool (1.01 m/s measured; 0.43 m/s under the
    # retired background-pressure cohesion; Adami's walls, which pumped it, 13.3 m/s)
    assert res["v_peak"] < 2.0
    assert res["flow_heat"] > 0
    assert res["relative_residual"] < 1e-12


@pytest.mark.slow
def test_hydrostatic_column_finer():
    res = fv.hydrostatic_column(n_x=15, n_z=30, t_end_periods=20.0)
    print(f"hydrostatic column H = 30 dx: error {res['error']:.3%}, speed {res['speed']:.1e}")
    assert res["error"] < 0.02 and res["speed"] < 2e-3


def test_near_rows_keep_every_pair_within_the_radius_in_order():
    """The rows the 2h passes read are the Verlet rows cut to the radius, in their order
    (so their sums are those of the whole rows bit for bit)."""
    from lpbf_env.sph.flow import near_rows

    rng = np.random.default_rng(3)
    x, z = rng.uniform(0.0, 1.0, 400), rng.uniform(0.0, 1.0, 400)
    indptr, indices = build_csr(x, z, 0.2)
    ptr, idx = near_rows(indptr, indices, x, z, 0.08)
    assert ptr[-1] < indptr[-1]  # something was cut
    for i in range(x.size):
        row = indices[indptr[i]:indptr[i + 1]]
        keep = row[np.hypot(x[i] - x[row], z[i] - z[row]) < 0.08]
        assert np.array_equal(idx[ptr[i]:ptr[i + 1]], keep)


def test_prime_takes_the_accelerations_without_the_virial():
    """The force limit's first acceleration comes from the same evaluation whether or not
    the diagnostic mechanical pressure (the virial, summed in Python) is computed."""
    st = fv.square_patch(n=12, surface_model="meanfield")[0]
    full = st.fields()
    quick = st.fields(mechanical_pressure=False)
    assert "p_mech" in full and "p_mech" not in quick
    for key in ("au", "aw", "p", "c"):
        assert np.array_equal(full[key], quick[key]), key
    st.prime()
    assert st.a_max == float(np.sqrt(np.max(full["au"] ** 2 + full["aw"] ** 2)))


def test_cut_rows_hold_the_pairs_the_predictor_reaches():
    """A fluid particle running at a wall, its pair just outside 2h now and inside at the
    predictor's half step: a step gives the same result whether the list was built here or
    (still valid by the skin test) a skin's length behind, as the whole rows give."""
    from lpbf_env.config import FluidConfig, MaterialConfig
    from lpbf_env.sph.cells import DEFAULT_SKIN, rebuild_if_needed
    from lpbf_env.sph.flow import advance

    dx = 10e-6
    h = 1.3 * dx
    par = FluidParams.from_config(FluidConfig(), MaterialConfig())
    fp = par.array(dx, h)
    reach, skin = par.list_radius(h, dx), DEFAULT_SKIN * h
    u0, dt = 5.0, 1e-8
    eps = 0.125 * dt * u0
    r_now = 2.0 * h + 2.0 * eps  # outside 2h now, inside at x + dt / 2 u0
    xw = np.tile([-dx, -2 * dx, -3 * dx], 3)
    x = np.concatenate([[0.0, r_now], xw])
    z = np.concatenate([[0.0, 0.0], np.repeat([-dx, 0.0, dx], 3)])
    phase = np.array([FLUID] + [WALL] * (x.size - 1), dtype=np.int8)
    n = x.size
    mass = np.full(n, par.density * dx * dx)

    def step(x_built):
        xx, zz, u = x.copy(), z.copy(), np.zeros(n)
        u[0] = u0
        w, rho, H = np.zeros(n), np.full(n, par.density), np.zeros(n)
        xr, zr = x_built.copy(), z.copy()
        ptr, idx, _ = rebuild_if_needed(xr.copy(), zr.copy(), xr, zr, reach, skin,
                                        np.zeros(n + 1, np.int64), np.zeros(0, np.int64), True)
        advance(xx, zz, u, w, rho, H, mass, phase, np.full(n, 1700.0), np.ones(n), fp, dt, 1,
                skin, xr, zr, ptr, idx, par.sound_speed, 0.5, np.array([-1.0, 1.0, -1.0, 1.0]),
                np.zeros(4), reach)
        return xx, u, rho, H

    behind = x.copy()
    behind[0] -= skin - eps  # the pair lay beyond 2h + skin when this list was built
    for a, b in zip(step(x), step(behind), strict=True):
        assert np.array_equal(a, b)
