"""Process behaviour of the calibrated plant at the paper's resolution (dx = 7 um)."""

import numpy as np
import pytest

from lpbf_env.config import make_config
from lpbf_env.sph.thermal_plant import ThermalPlant


def _print(power: float, n_layers: int = 10, seed: int = 0):
    plant = ThermalPlant(make_config(n_layers=n_layers))
    plant.reset(seed)
    return [plant.print_layer(np.full(40, power)) for _ in range(n_layers)]


@pytest.fixture(scope="module")
def open_125():
    return _print(125.0)


def test_first_layer_depth_in_calibrated_window(open_125):
    d0 = open_125[0].mean_depth
    print(f"first layer at 125 W: mean depth {d0 * 1e6:.1f} um")
    assert 20e-6 <= d0 <= 40e-6


def test_heat_builds_up_at_125_W(open_125):
    depth = np.array([r.mean_depth for r in open_125])
    theta = np.array([r.theta for r in open_125])
    print("125 W layer-mean depth (um):", np.round(depth * 1e6, 1))
    print("125 W theta (K):", np.round(theta))
    slope = np.polyfit(np.arange(depth.size), depth, 1)[0]
    assert slope > 0
    assert depth[5:].mean() > depth[:5].mean()
    assert depth[0] == depth.min()
    assert np.all(np.diff(theta) > 0)  # the part stores heat from layer to layer


def test_melt_pool_forms_every_layer_at_100_W():
    layers = _print(100.0)
    depth = np.array([r.mean_depth for r in layers])
    print("100 W layer-mean depth (um):", np.round(depth * 1e6, 1))
    assert np.all(depth > 0)


@pytest.mark.slow
def test_no_layer_to_layer_pattern_at_dx_10_um():
    """The issue's target at dx = 10 um (2.5 rows per layer, where the lattice pattern was
    largest: 1.66 um, lag-1 -0.86 on thermal-1): open loop 125 W, seeds 0-9, the seed-mean
    layer-mean depth over layers 2-10 less a quadratic has RMS at most 0.3 um, and its
    period-2 component, seed by seed, has a bootstrap interval containing zero
    (docs/plant.md)."""
    from agents.protocol import alternation, detrend

    means = []
    for seed in range(10):
        plant = ThermalPlant(make_config(dx=10e-6, n_layers=10))
        plant.reset(seed)
        means.append([plant.print_layer(np.full(40, 125.0)).mean_depth for _ in range(10)])
    means = np.array(means)
    resid = detrend(means.mean(axis=0)[1:10])[0]
    assert np.sqrt(np.mean(resid**2)) <= 0.3e-6
    alt = alternation(means)
    assert alt["lo"] < 0.0 < alt["hi"]
