"""
The tracking controller: odometry and reference in, wheel torques out.

In lockstep it answers each (odom, reference) pair with the same stamp exactly once. The
controller has its own model of the cart (mass, inertia, ...), which may differ from the
plant's. The reference acceleration for feed-forward is derived from successive reference
twists, so any Odometry source can be the reference (exact for constant twists).
"""

from dataclasses import dataclass
import math

from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray

from .control import LAWS, saturate, world_velocity
from .messages import CONTROL_QOS, planar_from_odometry
from .node_runtime import (
    CART_PARAMETERS, cart_parameters, ConfiguredNode, Parameter, run, StartGate,
    WAIT_FOR_RECORDER)
from .trajectory import ReferenceSample

PARAMETERS = [
    Parameter('law', 'paper', 'Tracking law', choices=tuple(LAWS)),
    Parameter('k0', 1000.0, 'Position gain k0 of the outer loop (1/s^2)', 0.0, 1e9),
    Parameter('k1', 100.0, 'Velocity gain k1 of the outer loop (1/s)', 0.0, 1e6),
    Parameter('feedforward', False, 'Add the reference acceleration to the outer loop'),
    Parameter('max_torque', 0.0, 'Saturation of each wheel torque command (N m); 0: none',
              0.0, 1e9),
] + CART_PARAMETERS + [WAIT_FOR_RECORDER]


@dataclass(frozen=True)
class ControllerConfiguration:
    """The law the controller runs, built from its parameters."""

    law: object
    max_torque: float

    @staticmethod
    def build(values):
        """Build and validate from parameter values."""
        law_class = LAWS[values['law']]
        return ControllerConfiguration(
            law_class(cart_parameters(values), values['k0'], values['k1'], values['feedforward']),
            values['max_torque'])


def reference_acceleration(pose, twist, previous, dt):
    """
    World-frame q_ddot of a reference from its twist and the twist ``dt`` seconds earlier.

    For a body twist (v_x, v_y, w) with rates (a_x, a_y, alpha):
    q_ddot = R(theta) (a_x - w v_y, a_y + w v_x), theta_ddot = alpha.
    """
    if previous is None or dt <= 0.0:
        rates = (0.0, 0.0, 0.0)
    else:
        rates = tuple((now - before) / dt for now, before in zip(twist, previous))
    a_x, a_y = rates[0] - twist[2] * twist[1], rates[1] + twist[2] * twist[0]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return (a_x * c - a_y * s, a_x * s + a_y * c, rates[2])


class ControllerNode(ConfiguredNode):
    """The two-loop tracking controller as a node."""

    KEPT_REFERENCES = 64

    def __init__(self, **kwargs):
        super().__init__('controller', PARAMETERS, ControllerConfiguration.build, **kwargs)
        self.on_configuration(self.configuration)
        self._odometry = None    # (stamp_ns, pose, twist)
        # References by stamp, newest last: a reference may run a step ahead of the odometry.
        self._references = {}
        self._latest_reference = None  # (stamp_ns, ReferenceSample)
        self._answered_ns = None
        self._command = Float64MultiArray(data=[0.0, 0.0])
        self._publisher = self.create_publisher(Float64MultiArray, 'wheel_torques', CONTROL_QOS)
        recorder = 1 if self.get_parameter('wait_for_recorder').value else 0
        StartGate(self, [(self._publisher, 1 + recorder)], self._subscribe)

    def on_configuration(self, configuration):
        """Warn once if the model the law assumes is not a physical cart."""
        self.warn_once_if_not_physical(configuration.law.params)

    def _subscribe(self):
        self.create_subscription(Odometry, 'odom', self._on_odometry, CONTROL_QOS)
        self.create_subscription(Odometry, 'reference', self._on_reference, CONTROL_QOS)

    def _on_odometry(self, msg):
        try:
            self._odometry = planar_from_odometry(msg)
        except ValueError as error:
            self.get_logger().warning(f'dropped odom: {error}', throttle_duration_sec=1.0)
            return
        self._answer()

    def _on_reference(self, msg):
        try:
            stamp, pose, twist = planar_from_odometry(msg)
        except ValueError as error:
            self.get_logger().warning(f'dropped reference: {error}', throttle_duration_sec=1.0)
            return
        previous_stamp, previous = self._latest_reference or (stamp, None)
        acceleration = reference_acceleration(
            pose, twist, previous and previous.twist, (stamp - previous_stamp) * 1e-9)
        sample = ReferenceSample(pose, twist, acceleration)
        self._latest_reference = (stamp, sample)
        self._references[stamp] = sample
        if len(self._references) > self.KEPT_REFERENCES:
            del self._references[next(iter(self._references))]
        self._answer()

    def _answer(self):
        """Publish the torque for the odometry once the reference of its stamp is there."""
        if self._odometry is None:
            return
        stamp, pose, twist = self._odometry
        reference = self._references.get(stamp)
        if reference is None or stamp == self._answered_ns:
            return
        self._answered_ns = stamp
        # What is older than the answered stamp will not be asked for again.
        for old in [key for key in self._references if key < stamp]:
            del self._references[old]
        configuration = self.configuration
        torque = saturate(configuration.law.torque(pose, world_velocity(pose, twist), reference),
                          configuration.max_torque)
        if not all(map(math.isfinite, torque)):
            self.get_logger().error('the law gave a non-finite torque; sending zero',
                                    throttle_duration_sec=1.0)
            torque = (0.0, 0.0)
        self._command.data = [torque[0], torque[1]]
        self._publisher.publish(self._command)


def main(args=None):
    """Run the controller node."""
    return run(ControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
