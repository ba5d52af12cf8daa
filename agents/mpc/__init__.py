"""Layer-to-layer model predictive control on the LPV melt pool model.

Lit-segment form (default, ``ControlWeights.laser_off_cost = "lit"``):

    min_u  sum_{i lit} Q (d^{i+1} - d_ref)^2 + sum_{i lit} R (u^i - u^{i-1})^2
    s.t.   x^{i+1} = A(theta) x^i + B(theta) u^i + c(theta) + [delta, 0],
           x^i = 0 and u^{i-1} = u_min at the first segment i of every lit run,
           u_min <= u^i <= u_max where the laser is on,  u^i = 0 where it is off.

Off segments carry no cost and do not enter the model (an affine model fitted on
100-150 W says nothing about 0 W), and no rate penalty spans an on/off edge.

Paper form (``"paper"``): the literal OCP of the paper, every instant charged,
the model run through the off segments at 0 W, x^0 = 0, u^{-1} = u_min,

    min_u  sum_{i=0}^{N} Q (d^i - d_ref)^2 + sum_{i=0}^{N-1} R (u^i - u^{i-1})^2.

Q = q / d_ref^2 and R = r / (u_max - u_min)^2 (:class:`lpbf_env.config.ControlWeights`);
both forms are the env's reward definition (:func:`lpbf_env.env.cost_terms`).

Both solvers work in scaled variables, which makes the problem O(1) in every
entry whatever the SI magnitudes (depths ~3e-5 m, powers ~1e2 W):

    v = (u - u_min) / (u_max - u_min)      (0 at u_min, 1 at u_max, -u_min/du where off)
    z = x / D                              (D: the target depth at construction)

Two solvers, same problem:

* ``solver="fast"`` (default, :mod:`agents.mpc.qp`): the problem condensed to the N
  power variables, a dense strictly convex box-constrained QP, solved by a Numba
  projected-Newton method (Bertsekas 1982) warm started from the previous layer's plan.
* ``solver="daqp"``: the same condensed QP handed to DAQP, a maintained dual
  active-set solver (the ``control`` extra).
* ``solver="cvxpy"`` (:mod:`agents.mpc.cvxpy_form`): the sparse state-space form in
  CVXPY, one DPP problem per distinct laser-on set, solved by OSQP with warm starts.
  Needs the ``control`` extra.

The agent and its fallback chain: :mod:`agents.mpc.agent`; its bias estimate:
:mod:`agents.estimation`.
"""

from agents.model_agent import DEFAULT_MODEL_PATH
from agents.mpc.agent import SOLVERS, LPVMPCAgent, load_default_model
from agents.mpc.qp import FAST_STATUS, plan_layer, solve_condensed

__all__ = ["DEFAULT_MODEL_PATH", "FAST_STATUS", "SOLVERS", "LPVMPCAgent", "load_default_model",
           "plan_layer", "solve_condensed"]
