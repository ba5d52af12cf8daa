"""Closed-loop evaluation on a coarse, CI-sized thermal configuration (dx = 10 um).

A model is identified from the plant at that resolution (the paper's protocol,
fewer prints), then the LPV-MPC prints the brick against open loop at 125 W:
once as the paper's controller (no estimator) and once as the default agent (the
Kalman filter on the depth bias, :mod:`agents.estimation`, with the generic noise
figures of a model that carries none and no update from the first layer).

On this plant the layer-mean depth alternates from layer to layer (25 um layers on
a 10 um lattice). The retired fixed-gain estimate (L = 0.5) followed that pattern
one layer late and lost to open loop here (mean |error| after layer 1: 2.97 um
against 2.58 um, seed 1); the filter, whose gain falls as it averages layers,
does not. One seed is a regression check; the paired 10-seed comparison is the
evaluation of docs/control.md.
"""

import numpy as np
import pytest

from agents.evaluate import compare
from agents.lpv import LPVModel
from agents.lpv.identification import generate_dataset
from agents.metrics import tracking_metrics
from agents.mpc import LPVMPCAgent
from agents.open_loop import OpenLoopAgent

COARSE = {"dx": 10e-6, "n_layers": 10}



@pytest.fixture(scope="module")
def coarse_model():
    data = generate_dataset(8, seed=0, env_kwargs=COARSE, processes=1, progress=False)
    return LPVModel.fit_joint(data, n_knots=6, smoothness=1e-2)


@pytest.fixture(scope="module")
def brick_runs(coarse_model):
    agents = {"mpc": LPVMPCAgent(model=coarse_model, estimator="off"),
              "default": LPVMPCAgent(model=coarse_model),
              "open": OpenLoopAgent(125.0)}
    recs = compare(agents, geometry="brick", seed=1, progress=False, **COARSE)
    return agents, {k: tracking_metrics(r, 30e-6) for k, r in recs.items()}


def test_closed_loop_tracks_target_after_first_layer(brick_runs):
    _, m = brick_runs
    print("MPC layer-mean depth (um):", m["mpc"]["layer_mean_depth_um"])
    print("open-loop layer-mean depth (um):", m["open"]["layer_mean_depth_um"])
    print(f"mean |error| after layer 1: MPC {m['mpc']['mean_abs_error_after_skip_um']:.2f} um, "
          f"open loop {m['open']['mean_abs_error_after_skip_um']:.2f} um")
    assert m["mpc"]["mean_abs_error_after_skip_um"] <= 3.0
    assert m["mpc"]["mean_abs_error_after_skip_um"] < m["open"]["mean_abs_error_after_skip_um"]
    assert m["mpc"]["power_within_bounds"]


def test_default_offset_free_agent_beats_open_loop_on_the_nominal_plant(brick_runs):
    _, m = brick_runs
    print(f"mean |error| after layer 1: default {m['default']['mean_abs_error_after_skip_um']:.2f}"
          f" um, paper form {m['mpc']['mean_abs_error_after_skip_um']:.2f} um, open loop "
          f"{m['open']['mean_abs_error_after_skip_um']:.2f} um")
    assert (m["default"]["mean_abs_error_after_skip_um"]
            < m["open"]["mean_abs_error_after_skip_um"])


def test_controller_lowers_power_as_heat_builds(brick_runs):
    agents, m = brick_runs
    power = np.array(m["mpc"]["layer_mean_power_W"])
    assert power[-3:].mean() < power[:3].mean()
    assert all(h["fallback"] is None for h in agents["mpc"].history)
