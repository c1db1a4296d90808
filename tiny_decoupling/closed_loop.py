"""
The closed loop without ROS: plant integration, reference and law stepped in one process.

The nodes run exactly this loop over topics; here it is for tests, comparisons and for
measuring the math alone. Time advances in control periods with the torque held (ZOH).
"""

from dataclasses import dataclass
import math

import numpy as np

from .control import world_velocity
from .model import CartIntegrator


@dataclass
class ClosedLoopResult:
    """Samples of a closed-loop run, one row per control period (the stamp of each row)."""

    time: np.ndarray         # (n,) s
    state: np.ndarray        # (n, 5) x, y, theta, v, w of the cart
    reference: np.ndarray    # (n, 3) x_r, y_r, theta_r
    torque: np.ndarray       # (n, 2) tau_r, tau_l applied over the following period
    diverged: bool

    @property
    def position_error(self):
        """Distance of the cart's point c from the reference's, m, per row."""
        return np.hypot(*(self.state[:, :2] - self.reference[:, :2]).T)


def run_closed_loop(plant_params, law, reference, initial_state, period, duration, substeps=1):
    """
    Run ``law`` on a cart with ``plant_params`` tracking ``reference`` for ``duration`` s.

    Returns a :class:`ClosedLoopResult`. Stops early, with ``diverged`` set, when the state
    or the torque stops being finite.
    """
    integrator = CartIntegrator(plant_params, substeps)
    steps = int(round(duration / period))
    times, states, refs, torques = [], [], [], []
    state = tuple(float(value) for value in initial_state)
    diverged = False
    for k in range(steps):
        t = k * period
        if not all(math.isfinite(value) for value in state):
            diverged = True
            break
        sample = reference.sample(t)
        q_dot = world_velocity(state[:3], (state[3], plant_params.com_offset * state[4], state[4]))
        torque = law.torque(state[:3], q_dot, sample)
        if not all(math.isfinite(value) for value in torque):
            diverged = True
            break
        times.append(t)
        states.append(state)
        refs.append(sample.pose)
        torques.append(torque)
        state = integrator.step(state, torque, period)
    return ClosedLoopResult(
        time=np.array(times), state=np.array(states).reshape(-1, 5),
        reference=np.array(refs).reshape(-1, 3), torque=np.array(torques).reshape(-1, 2),
        diverged=diverged)
