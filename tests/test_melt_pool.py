"""Melt pool measures: the liquidus-crossing depth against Rosenthal under refinement."""

import numpy as np

from lpbf_env.config import MaterialConfig
from lpbf_env.sph.melt_pool import melt_pool_liquidus, melt_pool_sample
from lpbf_env.sph.thermal import (
    MAT_CP0,
    MAT_CP1,
    MAT_HL,
    MAT_HS,
    MAT_K0,
    MAT_K1,
    MAT_LAT,
    MAT_PRATIO,
    MAT_TL,
    MAT_TREF,
    MAT_TS,
    N_MAT,
    SOLID,
    enthalpy,
    fraction_of_fluid,
    material_array,
)
from lpbf_env.sph.verification import thermal as v


def test_material_array_slots_are_named():
    """Every slot of the kernels' material array holds the quantity its name says, and
    the enthalpies bound the mushy interval (fraction of fluid 0 at H_s, 1 at H_l)."""
    cfg = MaterialConfig()
    mat = material_array(cfg, 293.0)
    assert mat.shape == (N_MAT,)
    assert (mat[MAT_K0], mat[MAT_K1], mat[MAT_CP0], mat[MAT_CP1], mat[MAT_TREF], mat[MAT_TS],
            mat[MAT_TL], mat[MAT_LAT], mat[MAT_PRATIO]) == (
        cfg.k0, cfg.k1, cfg.cp0, cfg.cp1, 293.0, cfg.solidus, cfg.liquidus, cfg.latent_heat,
        cfg.powder_conductivity_ratio)
    assert mat[MAT_HS] == enthalpy(cfg.solidus, mat)
    assert mat[MAT_HL] - mat[MAT_HS] > cfg.latent_heat
    assert fraction_of_fluid(mat[MAT_HS], mat) == 0.0
    assert fraction_of_fluid(mat[MAT_HL], mat) == 1.0


def test_liquidus_depth_converges_to_rosenthal_and_beats_the_box():
    res = {dx: v.rosenthal_melt_pool(dx=dx) for dx in (14e-6, 7e-6)}
    for dx, r in res.items():
        print(f"dx={dx * 1e6:.0f} um: exact {r['depth_exact'] * 1e6:.2f} um, liquidus "
              f"{r['depth_liquidus'] * 1e6:.2f} um ({r['error_liquidus']:.2%}), box "
              f"{r['depth_box'] * 1e6:.2f} um ({r['error_box']:.2%})")
        # measured: 0.38 % at 14 um, 0.16 % at 7 um; the box is 4-10 % off
        assert r["error_liquidus"] < 0.01
        assert r["error_liquidus"] < r["error_box"]
    assert res[7e-6]["error_liquidus"] < res[14e-6]["error_liquidus"]


def test_liquidus_crossing_on_a_linear_profile_is_exact():
    # a column whose temperature falls linearly with depth: the crossing of T_l
    # must come out where the line crosses it, between lattice points
    mat_cfg = MaterialConfig()
    mat = material_array(mat_cfg, 293.0)
    nz = 12
    iz = np.arange(nz)
    ix = np.zeros(nz, dtype=np.int64)
    t_top, slope = 2100.0, 55.0  # K at the top centre, K per cell downwards
    T = t_top - slope * (nz - 1 - iz)
    H = np.array([enthalpy(t, mat) for t in T])
    kind = np.full(nz, SOLID, dtype=np.int64)
    d_liq, _ = melt_pool_liquidus(H, mat, mat[MAT_HL], ix, iz.astype(np.int64), kind,
                                  iz + 0.5, 0.0, 1.0)
    d_box, _, _ = melt_pool_sample(H, mat, ix, iz.astype(np.int64), kind)
    # T_l is crossed (t_top - T_l) / slope cells below the top centre, + 0.5 to the surface
    expected = (t_top - mat_cfg.liquidus) / slope + 0.5
    # linear in T between particles except inside the 30 K mushy interval, where T(H) is
    # still linear: the crossing is exact
    assert abs(d_liq - expected) < 1e-9
    assert d_box == int(np.floor((t_top - mat_cfg.liquidus) / slope)) + 1


def test_liquidus_measure_with_two_particles_in_a_cell():
    """Moving particles can share a cell: a cooler particle listed after the liquid
    one in the same cell must not hide it (the measure once returned -1e300 cells
    when every inside cell was hidden so). The cell takes the hottest particle, so
    the column with an extra cold particle in its top cell measures as without it."""
    mat_cfg = MaterialConfig()
    mat = material_array(mat_cfg, 293.0)
    nz = 12
    iz = np.arange(nz, dtype=np.int64)
    ix = np.zeros(nz, dtype=np.int64)
    T = 2100.0 - 55.0 * (nz - 1 - iz)
    H = np.array([enthalpy(t, mat) for t in T])
    kind = np.full(nz, SOLID, dtype=np.int8)
    alone = melt_pool_liquidus(H, mat, mat[MAT_HL], ix, iz, kind, iz + 0.5, 0.0, 1.0)
    inside = np.flatnonzero(H >= mat[MAT_HL])
    assert inside.size >= 2
    # a cold particle in every inside cell, after the liquid one
    cold = np.full(inside.size, enthalpy(500.0, mat))
    shared = melt_pool_liquidus(np.concatenate([H, cold]), mat, mat[MAT_HL],
                                np.concatenate([ix, ix[inside]]),
                                np.concatenate([iz, iz[inside]]),
                                np.concatenate([kind, kind[inside]]),
                                np.concatenate([iz, iz[inside]]) + 0.5, 0.0, 1.0)
    assert shared == alone
    assert 0.0 < shared[0] < nz


def test_liquidus_top_edge_is_the_mean_face_of_the_pool_columns():
    """Three molten columns whose tops stand 0, 1 and 3 rows above the others' (a rough
    top of whole rows): the top edge is the mean of their top faces, not the highest,
    so the depth is the mean face minus the (common) liquidus crossing; a column that
    the region does not reach (cold) does not count, however high it stands."""
    mat_cfg = MaterialConfig()
    mat = material_array(mat_cfg, 293.0)
    slope = 55.0
    ix, iz, T = [], [], []
    for c, extra in enumerate((0, 1, 3)):
        n = 12 + extra
        ix += [c] * n
        iz += list(range(n))
        # the same temperature at the same height in every column: hot at and above row 11
        T += [2100.0 - slope * max(0, 11 - j) for j in range(n)]
    # a cold column five rows higher than the rest
    ix += [3] * 17
    iz += list(range(17))
    T += [500.0] * 17
    ix, iz = np.array(ix, dtype=np.int64), np.array(iz, dtype=np.int64)
    H = np.array([enthalpy(t, mat) for t in T])
    kind = np.full(ix.size, SOLID, dtype=np.int8)
    d_liq, _ = melt_pool_liquidus(H, mat, mat[MAT_HL], ix, iz, kind, 0.3 * (iz + 0.5),
                                  0.0, 0.3)
    # with row j centred at j: faces 11.5, 12.5 and 14.5; the liquidus is crossed
    # (2100 - T_l) / slope rows below row 11's centre
    crossing = 11.0 - (2100.0 - mat_cfg.liquidus) / slope
    assert abs(d_liq - ((11.5 + 12.5 + 14.5) / 3 - crossing)) < 1e-9
