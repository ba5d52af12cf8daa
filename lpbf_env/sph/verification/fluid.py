"""Verification problems of the flow equations (analytic solutions, conservation).

Each function builds a small particle set, runs the flow integrator of the
plant (:func:`lpbf_env.sph.flow.run`) and returns the measured and analytic values with the
error; ``tests/test_fluid.py`` bounds them. The problems are posed in
laboratory units (metres, ~1000 kg/m^3, seconds) where the analytic regime
(hydrostatic, capillary, creeping thermocapillary flow) is reached in a few
thousand steps; the equations are scale-free, so this verifies the kernels
that the plant runs at micrometre scale.

* :func:`hydrostatic_column` - a liquid column in a box of walls under
  gravity: p = rho0 g (H - z), particles at rest.
* :func:`laplace_square` - a square liquid patch, no gravity, relaxes to a
  disc; pressure jump sigma / R (2D Laplace).
* :func:`thermocapillary_film` - a film of depth d on a no-slip wall in a
  closed box, imposed dT/dx = G in its central part: return flow, surface
  speed tau d / (4 mu), tau = dsigma/dT G; u(z) = tau d / mu (3/4 (z/d)^2 - 1/2 z/d).
* :func:`dam_break_energy` - a column collapsing in a closed box: kinetic +
  potential + compression + heat conserved (viscous heating).
* :func:`sloshing_box` - a full closed box without gravity, set sloshing: kinetic +
  compression + heat conserved with no wall term, which only energy-consistent
  walls (the mirror walls of :mod:`lpbf_env.sph.fluid`) achieve.

Every problem takes the plant's flow parameters (:func:`lab_params`) except those it
names: its fluid's properties, its sound speed and, where it is not the plant's, its
surface model (most run the CSF, the textbook reference).
"""

from __future__ import annotations

import math

import numpy as np

from ...config import FluidConfig, MaterialConfig
from ..flow import E_DAMPING, E_SURFACE_WORK, E_VISCOUS, E_WALL_WORK, FlowState, run
from ..fluid import FLUID, WALL, FluidParams
from ..lattice import H_OVER_DX
from ..surface import SURFACE_THRESHOLD

WALL_ROWS = 3
"""Rows of wall particles (2h = 2.6 dx of support needs three)."""


def lab_params(**values) -> FluidParams:
    """:class:`lpbf_env.sph.fluid.FluidParams` of the plant's default configuration
    (:meth:`lpbf_env.sph.fluid.FluidParams.from_config` of ``FluidConfig()`` and
    ``MaterialConfig()``)
    with the fields in ``values`` replaced: a verification problem names every value it
    changes."""
    return FluidParams.from_config(FluidConfig(), MaterialConfig(), **values)


def box(n_x: int, n_z: int, dx: float, *, side_walls: bool = True, wall_height: int | None = None,
        fluid_cols: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lattice fluid block of ``fluid_cols`` (default ``n_x``) x ``n_z`` cells (centres at
    ((i + 1/2) dx, (k + 1/2) dx)) in a box of inner width ``n_x`` cells, with three rows
    of walls below and, if ``side_walls``, at both sides up to ``wall_height`` cells.
    The wall planes are z = 0 and x = 0, n_x dx. Returns (x, z, phase)."""
    fluid_cols = n_x if fluid_cols is None else fluid_cols
    wall_height = n_z + 2 if wall_height is None else wall_height
    fi, fk = np.meshgrid(np.arange(fluid_cols), np.arange(n_z), indexing="ij")
    pts = [(fi.ravel(), fk.ravel(), FLUID)]
    lo = -WALL_ROWS if side_walls else 0
    hi = n_x + WALL_ROWS if side_walls else n_x
    bi, bk = np.meshgrid(np.arange(lo, hi), np.arange(-WALL_ROWS, 0), indexing="ij")
    pts.append((bi.ravel(), bk.ravel(), WALL))
    if side_walls:
        for cols in (np.arange(-WALL_ROWS, 0), np.arange(n_x, n_x + WALL_ROWS)):
            si, sk = np.meshgrid(cols, np.arange(wall_height), indexing="ij")
            pts.append((si.ravel(), sk.ravel(), WALL))
    i = np.concatenate([p[0] for p in pts])
    k = np.concatenate([p[1] for p in pts])
    phase = np.concatenate([np.full(p[0].size, p[2], dtype=np.int8) for p in pts])
    return (i + 0.5) * dx, (k + 0.5) * dx, phase


def hydrostatic_column(n_x: int = 15, n_z: int = 30, height: float = 1.0, g: float = 9.81,
                       mach: float = 0.1, t_end_periods: float = 20.0,
                       h_factor: float = 1.3) -> dict:
    """Liquid column of height ``height`` (m) on ``n_z`` rows, width n_x dx, in a box.

    c0 = sqrt(g H) / ``mach`` (density variation about mach^2); the viscosity damps
    the acoustic modes within a few periods (kinematic nu = 0.05 c0 H / n_z). Starts
    at rest with rho0 everywhere and settles for ``t_end_periods`` acoustic periods
    4 H / c0. Error: max over fluid particles below the two top rows of
    |p - rho0 g (H - z)| / (rho0 g H); speed: max |v| / sqrt(g H).
    """
    dx = height / n_z
    h = h_factor * dx
    c0 = math.sqrt(g * height) / mach
    rho0 = 1000.0
    nu = 0.05 * c0 * dx
    params = lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0, viscosity=nu * rho0,
                        surface_tension=0.0, dsigma_dT=0.0, gravity=(0.0, -g),
                        carman_kozeny=0.0, surface_model="csf")
    x, z, phase = box(n_x, n_z, dx)
    st = FlowState(x=x, z=z, mass=np.full(x.size, rho0 * dx * dx), phase=phase, dx=dx, h=h,
                   params=params)
    run(st, t_end_periods * 4.0 * height / c0)
    f = st.fields()
    fl = st.fluid
    exact = rho0 * g * (height - st.z)
    inner = fl & (st.z < height - 2 * dx)
    err = np.abs(f["p"] - exact)[inner].max() / (rho0 * g * height)
    bottom = fl & (st.z < 2 * dx)
    p_bottom = float(f["p"][bottom].mean())
    speed = float(np.sqrt(st.u[fl] ** 2 + st.w[fl] ** 2).max() / math.sqrt(g * height))
    return {"dx": dx, "n_fluid": int(fl.sum()), "steps": st.steps, "error": float(err),
            "p_bottom": p_bottom, "p_bottom_exact": float(rho0 * g * (height - st.z[bottom])
                                                          .mean()),
            "speed": speed, "steps_by_limit": dict(st.steps_by_limit)}


def square_patch(n: int = 20, side: float = 1.0, sigma: float = 1.0, rho0: float = 1.0,
                 ohnesorge: float = 0.25, h_factor: float = 1.3, surface_model: str = "csf",
                 jitter: float = 0.0, seed: int = 0, **overrides
                 ) -> tuple[FlowState, float, float]:
    """The free square of liquid of :func:`laplace_square`, at rest: (its
    :class:`lpbf_env.sph.flow.FlowState`, the radius R = side / sqrt(pi) of the disc of the
    same area in m, the viscous time rho0 R^2 / mu in s)."""
    dx = side / n
    h = h_factor * dx
    radius = side / math.sqrt(math.pi)
    # the corners of the square run in at several capillary speeds at first
    c0 = 30.0 * math.sqrt(sigma / (rho0 * radius))
    mu = ohnesorge * math.sqrt(rho0 * sigma * radius)
    params = lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0, viscosity=mu,
                        surface_tension=sigma, dsigma_dT=0.0, gravity=(0.0, 0.0),
                        carman_kozeny=0.0, surface_model=surface_model, **overrides)
    i, k = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    x = (i.ravel() + 0.5) * dx
    z = (k.ravel() + 0.5) * dx
    if jitter:
        shift = np.random.default_rng(seed).uniform(-jitter, jitter, (2, x.size)) * dx
        x, z = x + shift[0], z + shift[1]
    st = FlowState(x=x, z=z, mass=np.full(x.size, rho0 * dx * dx),
                   phase=np.full(x.size, FLUID, dtype=np.int8), dx=dx, h=h, params=params)
    return st, radius, rho0 * radius ** 2 / mu


def laplace_square(n: int = 20, side: float = 1.0, sigma: float = 1.0, rho0: float = 1.0,
                   ohnesorge: float = 0.25, t_end: float | None = None,
                   h_factor: float = 1.3, surface_model: str = "csf", jitter: float = 0.0,
                   seed: int = 0, **overrides) -> dict:
    """A square patch (side ``side`` m on n x n particles) relaxing under surface tension.

    The patch conserves its area, so it ends a disc of R = side / sqrt(pi); the
    pressure jump is sigma / R (2D Laplace). Viscosity from the Ohnesorge number
    mu = Oh sqrt(rho0 sigma R); c0 = 30 x sqrt(sigma / (rho0 R)) (the corners of the
    square start at several times the capillary speed). Measured: mean mechanical
    pressure (``p_mech`` of :meth:`lpbf_env.sph.flow.FlowState.fields`) of the particles within
    R / 2 of the centre of mass; circularity as the relative spread of the outline,
    the distance from the centre of the outermost particle in each of 24 sectors (a
    sector spans about 3 dx of the outline), and, as ``surface_spread``, the relative
    spread of the distances of all particles with kernel sum c below
    :data:`lpbf_env.sph.surface.SURFACE_THRESHOLD` (0.9; which mixes
    the outline with the next row where the surface layer is rarefied, as under the
    mean-field cohesion). ``surface_model``: the normal part of surface tension
    (:data:`lpbf_env.config.SURFACE_MODELS`); ``jitter``: start positions displaced by up to
    +-``jitter`` dx in each direction (uniform, from ``seed``), a disordered start;
    ``overrides``: other fields of :class:`lpbf_env.sph.fluid.FluidParams` (e.g. ``shifting``).
    """
    st, radius, t_visc = square_patch(n, side, sigma, rho0, ohnesorge, h_factor, surface_model,
                                      jitter, seed, **overrides)
    dx = side / n
    dp_exact = sigma / radius
    run(st, t_end if t_end is not None else 2.0 * t_visc)
    f = st.fields()
    xc, zc = st.x.mean(), st.z.mean()
    r = np.hypot(st.x - xc, st.z - zc)
    p_in = float(f["p_mech"][r < 0.5 * radius].mean())
    surf = f["c"] < SURFACE_THRESHOLD
    r_s = r[surf]
    sector = ((np.arctan2(st.z - zc, st.x - xc) + np.pi) / (2.0 * np.pi) * 24).astype(int) % 24
    outline = np.array([r[sector == k].max() for k in range(24) if np.any(sector == k)])
    return {"dx": dx, "n": st.x.size, "steps": st.steps, "radius": radius, "dp": p_in,
            "x": st.x.copy(), "z": st.z.copy(), "p_mech": f["p_mech"].copy(),
            "dp_exact": dp_exact, "error": abs(p_in - dp_exact) / dp_exact,
            "circularity": float(outline.std() / outline.mean()),
            "surface_spread": float(r_s.std() / r_s.mean()),
            "corner": float(r.max() / radius),
            "speed": float(np.hypot(st.u, st.w).max()),
            "steps_by_limit": dict(st.steps_by_limit)}


def molten_grain(surface_model: str, dx: float = 7e-6, sound_speed: float | None = None,
                 wall_half: int = 25, wall_rows: int = 3, **overrides) -> FlowState:
    """The flow state of :func:`grain_on_wall`: a molten 40 um grain of 304L (the
    particles of :func:`lpbf_env.sph.grains.grain_particles` at spacing ``dx``, m) just
    touching a flat solid wall of ``2 wall_half + 1`` x ``wall_rows`` particles, 1800 K,
    no gravity, no Marangoni, otherwise the plant's liquid with ``surface_model``,
    c0 = ``sound_speed`` (m/s; None: the plant's) and ``overrides`` (fields of
    :class:`lpbf_env.sph.fluid.FluidParams`)."""
    from ..grains import grain_particles

    r = 20e-6
    off = grain_particles(r, dx)
    i, k = np.meshgrid(np.arange(-wall_half, wall_half + 1), np.arange(-wall_rows, 0),
                       indexing="ij")
    x = np.concatenate([off[:, 0], i.ravel() * dx])
    z = np.concatenate([off[:, 1] + r + 0.5 * dx, (k.ravel() + 0.5) * dx])
    n_d = off.shape[0]
    rho0 = MaterialConfig().density
    mass = np.concatenate([np.full(n_d, rho0 * np.pi * r * r / n_d),
                           np.full(i.size, rho0 * dx * dx)])
    phase = np.concatenate([np.full(n_d, FLUID), np.full(i.size, WALL)]).astype(np.int8)
    return FlowState(x=x, z=z, mass=mass, phase=phase, dx=dx, h=H_OVER_DX * dx,
                     params=lab_params(dsigma_dT=0.0, gravity=(0.0, 0.0),
                                       surface_model=surface_model,
                                       **({} if sound_speed is None
                                          else {"sound_speed": sound_speed}), **overrides),
                     T=np.full(x.size, 1800.0), fof=np.ones(x.size),
                     bounds=(-1e-3, 1e-3, -1e-3, 1e-3))


def grain_on_wall(surface_model: str, t_end: float = 30e-6, sound_speed: float | None = None,
                  wall_half: int = 25, wall_rows: int = 3, **overrides) -> dict:
    """A molten 40 um grain of 304L resting on a flat solid wall (dx = 7 um, 1800 K, no
    gravity, no Marangoni; otherwise the plant's liquid), run for ``t_end`` (s) under
    ``surface_model``: the powder bed's smallest problem (a grain that melts on the
    part). The wall spans +-``wall_half`` dx (350 um, wider than the puddle) and
    ``wall_rows`` rows; c0 = ``sound_speed`` (m/s; None: the plant's
    ``FluidConfig.sound_speed``); ``overrides``: other fields of
    :class:`lpbf_env.sph.fluid.FluidParams`. Returns the speed (m/s) and height (m) of the grain's
    centre of mass (it starts at 23.5 um), its lowest particle (m), the
    puddle's width (m) and the final positions (m)."""
    st = molten_grain(surface_model, 7e-6, sound_speed, wall_half, wall_rows, **overrides)
    run(st, t_end)
    fl = st.fluid
    u = np.average(st.u[fl], weights=st.mass[fl])
    w = np.average(st.w[fl], weights=st.mass[fl])
    return {"speed": float(np.hypot(u, w)),
            "z_centre": float(np.average(st.z[fl], weights=st.mass[fl])),
            "z_min": float(st.z[fl].min()), "width": float(np.ptp(st.x[fl])),
            "steps": st.steps, "x": st.x.copy(), "z": st.z.copy(), "fluid": fl.copy()}


def film_temperature(x: np.ndarray, length: float, depth: float, gradient: float) -> np.ndarray:
    """Imposed temperature (K, about 0 at the centre) of :func:`thermocapillary_film`:
    gradient ``gradient`` (K/m) over the central |x - L/2| < L/2 - 1.5 d, tapered to zero
    by a half cosine over the next d, flat over the last d/2 before each wall (no
    thermocapillary stress at the contact lines)."""
    xi = x - 0.5 * length
    a = 0.5 * length - 1.5 * depth
    b = depth
    s = np.abs(xi)
    ramp = a + 0.5 * (s - a) + b / (2.0 * np.pi) * np.sin(np.pi * (s - a) / b)
    t = np.where(s < a, s, np.where(s < a + b, ramp, a + 0.5 * b))
    return gradient * np.sign(xi) * t


def thermocapillary_film(n_x: int = 40, n_z: int = 10, depth: float = 1e-3, sign: float = -1.0,
                         gradient: float = 1e3, rho0: float = 1000.0, sound_speed: float = 1.0,
                         tilt: float = 0.1, sigma0: float = 0.02, t_end_visc: float = 10.0,
                         h_factor: float = 1.3, surface_model: str = "csf") -> dict:
    """Film of ``depth`` d (m, ``n_z`` rows) on a no-slip wall in a closed box of length
    L = n_x dx, side walls as high as the film; imposed T(x) of
    :func:`film_temperature` (re-imposed at the particles' positions every tenth of a
    viscous time), uniform gradient G = ``gradient`` over the
    central L - 3d; dsigma/dT of sign ``sign``, so tau = dsigma/dT G (Pa) there.

    Creeping-flow parameters: c0 = ``sound_speed``, gravity g = c0^2 / (100 d)
    (hydrostatic density variation 1 %), nu = 0.5 h c0 (the viscous step equals the
    acoustic one), |tau| such that the surface tilt that carries the return flow's
    pressure gradient dp/dx = 3 tau / (2 d) is ``tilt`` x d over the box. The film
    starts at rest with the surface of the steady state, depth d(x) = d + 3 dsigma/dT
    T(x) / (2 d rho g) (building it by Marangoni transport alone takes tens of
    viscous times), and runs for ``t_end_visc`` viscous times d^2 / nu. The profile
    has zero net flux only if the tilt is the one the flow needs, so the measured
    profile checks the pressure as well as the stress. Measured: the mean
    horizontal speed of the surface particles (kernel sum below
    :data:`lpbf_env.sph.surface.SURFACE_THRESHOLD`) within
    |x - L/2| < d / 2, against the analytic profile at their mean height
    (``error``) and against the surface value tau d / (4 mu) (``error_vs_surface``);
    the surface speed of the no-slip quadratic fitted through the window, against
    tau d / (4 mu) (``surface_error``); the mean profile by row and its net flux.
    ``surface_model`` sets the normal part of surface tension (the Marangoni stress is
    the CSF's tangential term under every model).
    """
    dx = depth / n_z
    h = h_factor * dx
    length = n_x * dx
    c0 = sound_speed
    g = c0 * c0 / (100.0 * depth)
    nu = 0.5 * h * c0
    mu = rho0 * nu
    tau = sign * tilt * depth * rho0 * g * depth / (1.5 * length)
    dsigma_dT = tau / gradient
    u_s = tau * depth / (4.0 * mu)
    params = lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0, viscosity=mu,
                        surface_tension=sigma0, dsigma_dT=dsigma_dT,
                        surface_tension_temperature=0.0, gravity=(0.0, -g), carman_kozeny=0.0,
                        surface_model=surface_model)
    x, z, phase = box(n_x, n_z, dx, wall_height=n_z)
    T = film_temperature(x, length, depth, gradient)
    # the fluid columns are stretched to the steady depth (particle mass rho0 dx d(x) / n_z)
    fl = phase == FLUID
    local = depth + 1.5 * dsigma_dT * T / (depth * rho0 * g)
    stretch = np.where(fl, local / depth, 1.0)
    z = np.where(fl, z * stretch, z)
    b = rho0 * c0 * c0 / 7.0
    rho = rho0 * (1.0 + rho0 * g * np.clip(local - z, 0, None) / b) ** (1.0 / 7.0)
    st = FlowState(x=x, z=z, mass=rho0 * dx * dx * stretch, phase=phase, dx=dx, h=h,
                   params=params, rho=np.where(fl, rho, rho0), T=T)
    # the temperature field is imposed in space: re-imposed on the moved particles every
    # tenth of a viscous time (the particles carry T; the surface travels about 0.1 dx
    # between updates)
    n_updates = max(1, int(round(10 * t_end_visc)))
    for _ in range(n_updates):
        run(st, t_end_visc * depth ** 2 / nu / n_updates)
        st.T[:] = film_temperature(st.x, length, depth, gradient)
    mid = st.fluid & (np.abs(st.x - 0.5 * length) < 0.5 * depth)
    f = st.fields()
    top = mid & (f["c"] < SURFACE_THRESHOLD)
    z_top = float(st.z[top].mean())
    s = z_top / depth
    u_at = tau * depth / mu * (0.75 * s * s - 0.5 * s)
    u_num = float(st.u[top].mean())
    rows = np.clip((st.z[mid] / (z_top + 0.5 * dx) * n_z).astype(int), 0, n_z - 1)
    prof = np.array([st.u[mid][rows == r].mean() if np.any(rows == r) else np.nan
                     for r in range(n_z)])
    zr = (np.arange(n_z) + 0.5) * dx / depth
    exact = tau * depth / mu * (0.75 * zr ** 2 - 0.5 * zr)
    # surface speed: the no-slip quadratic u = a z + b z^2 fitted to the particles of the
    # central window, evaluated at the surface (top particles + dx / 2)
    zm, um = st.z[mid], st.u[mid]
    coef = np.linalg.lstsq(np.column_stack([zm, zm ** 2]), um, rcond=None)[0]
    z_surf = z_top + 0.5 * dx
    u_fit = float(coef[0] * z_surf + coef[1] * z_surf ** 2)
    return {"dx": dx, "steps": st.steps, "tau": tau, "mu": mu, "u_surface_exact": u_s,
            "u_surface": u_fit, "surface_error": abs(u_fit - u_s) / abs(u_s),
            "u_top": u_num, "u_top_exact": u_at, "z_top": z_top,
            "error": abs(u_num - u_at) / abs(u_at),
            "error_vs_surface": abs(u_num - u_s) / abs(u_s),
            "profile": prof, "profile_exact": exact,
            "profile_error": float(np.nanmax(np.abs(prof - exact)) / abs(u_s)),
            "net_flux": float(np.nansum(prof) * dx / (abs(u_s) * depth)),
            "noise": float(np.abs(st.w[mid]).max() / abs(u_s)),
            "steps_by_limit": dict(st.steps_by_limit)}


def dam_break_energy(n_x: int = 40, n_col: int = 15, n_z: int = 20, height: float = 1.0,
                     g: float = 9.81, mach: float = 0.1, t_end: float = 1.0,
                     h_factor: float = 1.3, mu: float = 5.0, mushy: float | None = None,
                     sigma: float = 0.0) -> dict:
    """A column (n_col x n_z cells) collapsing in a box n_x cells wide.

    Energy ledger (J/m): kinetic + gravitational + compression of the fluid plus
    the heat sum m H (viscous, diffusion and damping heat; H starts at 0), minus
    the work of the wall pressures. Returns the drift of that total relative to
    the potential energy released (initial minus final gravitational energy),
    the wall work on the same scale, the heat, and the mass and particle count
    before and after. ``mushy`` sets a uniform fraction of fluid (-) with a
    Carman-Kozeny damping of C = 1e6 kg/(m^3 s) (none without it).
    """
    dx = height / n_z
    h = h_factor * dx
    rho0 = 1000.0
    c0 = math.sqrt(g * height) / mach * 2.0
    params = lab_params(density=rho0, sound_speed=c0, eos_gamma=7.0, viscosity=mu,
                        surface_tension=sigma, dsigma_dT=0.0, gravity=(0.0, -g),
                        carman_kozeny=0.0 if mushy is None else 1e6, surface_model="csf")
    x, z, phase = box(n_x, n_z, dx, fluid_cols=n_col, wall_height=n_z + 4)
    st = FlowState(x=x, z=z, mass=np.full(x.size, rho0 * dx * dx), phase=phase, dx=dx, h=h,
                   params=params, fof=np.full(x.size, 1.0 if mushy is None else mushy))
    mass0 = float(st.mass[st.fluid].sum())
    n0 = int(st.fluid.sum())
    ke0, pe0, el0 = st.mechanical_energy()
    run(st, t_end)
    ke1, pe1, el1 = st.mechanical_energy()
    heat = float(np.dot(st.mass[st.fluid], st.H[st.fluid]))
    released = pe0 - pe1
    total0 = ke0 + pe0 + el0
    total1 = ke1 + pe1 + el1 + heat
    wall_work = float(st.energy[E_WALL_WORK])
    return {"dx": dx, "steps": st.steps, "released": released, "kinetic": ke1, "heat": heat,
            "compression": el1, "drift": (total1 - total0 - wall_work) / released,
            "wall_work": wall_work / released,
            "surface_work": float(st.energy[E_SURFACE_WORK]),
            "mass": (mass0, float(st.mass[st.fluid].sum())),
            "n_fluid": (n0, int(st.fluid.sum())),
            "ledger_heat": float(st.energy[E_VISCOUS] + st.energy[E_DAMPING]),
            "steps_by_limit": dict(st.steps_by_limit)}


def sloshing_box(n_x: int = 12, n_z: int = 8, dx: float = 0.05, t_end: float = 0.3,
                 safety: float = 0.5) -> dict:
    """A box of n_x x n_z fluid cells, closed by walls on every side but the top, no
    gravity, started with u = cos(pi x / L), w = -1/2 sin(pi z / H) (m/s) and run for
    ``t_end`` (s) at ``safety`` x the binding step.

    Without gravity no external force acts, so kinetic + compression energy + heat (J/m)
    is conserved by the semi-discrete equations if the walls give back the work they
    take (the mirror walls of :mod:`lpbf_env.sph.fluid` do). Returns the residual of that total,
    relative to the initial energy, and the work the integrator booked for the walls on
    the same scale.
    """
    x, z, phase = box(n_x, n_z, dx)
    fl = phase == FLUID
    params = lab_params(density=1000.0, sound_speed=20.0, viscosity=0.5, surface_tension=0.0,
                        dsigma_dT=0.0, gravity=(0.0, 0.0), carman_kozeny=0.0,
                        surface_model="csf")
    st = FlowState(x=x, z=z, mass=np.full(x.size, 1000.0 * dx * dx), phase=phase, dx=dx,
                   h=H_OVER_DX * dx, params=params,
                   u=np.where(fl, np.cos(np.pi * x / (n_x * dx)), 0.0),
                   w=np.where(fl, -0.5 * np.sin(np.pi * z / (n_z * dx)), 0.0))
    e0 = sum(st.mechanical_energy())
    run(st, t_end, safety=safety)
    e1 = sum(st.mechanical_energy())
    heat = float(st.energy[E_VISCOUS] + st.energy[E_DAMPING])
    return {"energy0": e0, "residual": (e1 + heat - e0) / e0,
            "wall_work": float(st.energy[E_WALL_WORK]) / e0, "heat": heat / e0, "steps": st.steps}
