"""
The reference cart: publishes the target's pose and twist for every tick of /clock.

In lockstep the plant publishes /clock once a step; the reference answers each tick with the
target one step later, stamped with that time, so the controller already holds the reference
of a step when the odometry of that step comes, and a step costs the loop two hops (plant to
controller and back), not three. The step is the spacing of the last two ticks; a tick that
was not foreseen (the first two, or after an irregular one) is answered for itself too.
The whole path is published once, latched, on ``reference_path`` for RViz and Foxglove.
With ``shape: chase`` the reference is another cart: each message on ``target_topic`` is
passed on as the reference, stamp and all.

Two shapes are driven from the ROS world (:mod:`tiny_decoupling.core.commanded`,
:mod:`tiny_decoupling.core.path_following`), on the reference's own time (sim time in
lockstep, the time since the start in realtime):

- ``twist``: the reference cart drives as commanded on ``cmd_vel`` (geometry_msgs/Twist)
  and ``cmd_vel_stamped`` (geometry_msgs/TwistStamped), within the velocity and
  acceleration limits, and comes to rest ``cmd_vel_timeout`` after the newest command;
- ``path``: it drives along the newest nav_msgs/Path on ``path`` (heard from latched and
  volatile publishers alike), or along ``path_waypoints`` from the start.

For both, ``reference_path`` shows the motion planned from the newest input to rest.

``excitation`` (:mod:`tiny_decoupling.core.excitation`) drives a multisine motion that excites
the cart's dynamics for identification, within the four limits and ``excitation_radius`` of
its start, forward (or back and forth with ``excitation_reverse``); ``reference_path``
shows the next ``path_duration`` s of it (if 0, 10 s or one period if shorter), drawn again
every second of the reference's time. What it is made of cannot change while it runs (the
motion would jump): such a change is refused at run time.
"""

from collections import deque
from dataclasses import dataclass
from functools import lru_cache
import math
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry, Path
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from tiny_decoupling.bags.cdr import MAX_STAMP_NS, OdometryWriter, read_stamp
from tiny_decoupling.bags.path_cdr import read_path
from tiny_decoupling.core.commanded import axle_at_rest, MotionLimits, TwistReference
from tiny_decoupling.core.excitation import Excitation, MAX_COMPONENTS
from tiny_decoupling.core.guards import InputGuard
from tiny_decoupling.core.path_curve import MAX_POINTS
from tiny_decoupling.core.path_following import PathReference, waypoints_from_parameter
from tiny_decoupling.core.trajectory import make_reference, SHAPES
from tiny_decoupling.nodes.messages import (
    check_stamp, deserialized, PlanarReader, time_from_ns)
from tiny_decoupling.nodes.qos import LATCHED_QOS
from tiny_decoupling.nodes.runtime import (
    check_topic_name, ConfigurationError, ConfiguredNode, Diagnostics, LOOP_PARAMETERS,
    Parameter)
from tiny_decoupling.nodes.session import run

DRIVEN_SHAPES = ('twist', 'path')
LIMIT_NAMES = ('max_linear_velocity', 'max_angular_velocity', 'max_linear_acceleration',
               'max_angular_acceleration')
# s of an excitation drawn ahead when path_duration is 0 (or one period, if shorter).
EXCITATION_AHEAD = 10.0
# What an excitation is made of: fixed while it runs.
EXCITATION_NAMES = LIMIT_NAMES + ('excitation_radius', 'excitation_band',
                                  'excitation_components', 'excitation_seed',
                                  'excitation_reverse', 'initial_pose', 'com_offset')
# What a motion given as a function of time is made of, by shape: fixed while it runs (a
# circle of another speed is elsewhere at the same time).
FIXED_WHILE_RUNNING = dict({shape: ('linear_velocity', 'angular_velocity', 'size', 'period',
                                    'amplitude', 'initial_pose', 'com_offset')
                            for shape in SHAPES}, excitation=EXCITATION_NAMES)

PARAMETERS = [
    Parameter('shape', 'circle', 'Reference motion; chase follows target_topic, twist drives '
              'as cmd_vel commands, path along the newest path, excitation excites the '
              "cart's dynamics for identification",
              choices=SHAPES + ('chase',) + DRIVEN_SHAPES + ('excitation',), read_only=True),
    Parameter('linear_velocity', 2.5,
              'Forward speed v_r of the circle, line or sinusoid (m/s)', -100.0, 100.0),
    Parameter('angular_velocity', 1.0, 'Yaw rate w_r of the circle (rad/s)', -100.0, 100.0),
    Parameter('size', 2.0, 'Half-width of the figure eight (m)', 0.0, 1e4),
    Parameter('period', 20.0, 'Period of the figure eight or sinusoid (s)', 0.0, 1e6),
    Parameter('amplitude', 0.5, 'Amplitude of the sinusoid (m)', 0.0, 1e4),
    Parameter('initial_pose', [0.0, 0.0, 0.0],
              "Start of the reference cart's point c and the shape's heading "
              '[x (m), y (m), theta (rad)]'),
    Parameter('com_offset', 1.0, "Distance d of the reference's point c ahead of its axle (m)",
              0.0, 1e3),
    Parameter('target_topic', 'target/odom', 'Odometry of the cart to chase (shape chase)',
              read_only=True),
    Parameter('path_duration', 0.0,
              'Time span drawn on reference_path (s); 0 draws one period (10 s if none; '
              'an excitation: the next 10 s, or one period if shorter)',
              0.0, 1e5),
    Parameter('max_linear_velocity', 1.0,
              'Twist, path and excitation: largest |v| of the axle (m/s)', 0.0, 1e3),
    Parameter('max_angular_velocity', 1.0, 'Twist, path and excitation: largest |w| (rad/s)',
              0.0, 1e3),
    Parameter('max_linear_acceleration', 1.0,
              'Twist, path and excitation: largest |dv/dt| (m/s^2)', 0.0, 1e4),
    Parameter('max_angular_acceleration', 2.0,
              'Twist, path and excitation: largest |dw/dt| (rad/s^2)', 0.0, 1e4),
    Parameter('cmd_vel_timeout', 0.5, 'Twist: come to rest when no command came for this '
              "long, on the reference's time (s)", 0.0, 1e4),
    Parameter('path_smoothing', 0.1, 'Path: standard deviation of the Gaussian that smooths '
              'each path along its length (m); 0 does not smooth', 0.0, 100.0),
    Parameter('path_waypoints', [], 'Path: a path driven from the start, [x0, y0, x1, y1, '
              '...] (m), as if received then', read_only=True),
    Parameter('excitation_radius', 2.0, 'Excitation: the axle never leaves this distance of '
              'its start (m)', 0.0, 1e4),
    Parameter('excitation_band', [0.1, 2.0], 'Excitation: frequencies [low, high] (Hz) of '
              'its sines, harmonics of low; the motion repeats every 1 / low s'),
    Parameter('excitation_components', 6, 'Excitation: sines in each of v and w',
              1, MAX_COMPONENTS),
    Parameter('excitation_seed', 0, "Excitation: seed of the sines' phases", 0, 2 ** 31 - 1),
    Parameter('excitation_reverse', False, 'Excitation: drive back and forth (v of zero mean) '
              'instead of forward (v >= 0, turning on average)'),
    Parameter('mode', 'lockstep', 'lockstep: answer each /clock tick; realtime: publish on '
              'wall time at publish_rate', choices=('lockstep', 'realtime'), read_only=True),
    Parameter('publish_rate', 100.0, 'Realtime: rate of the reference (Hz)', 1e-3, 1e6,
              read_only=True),
    Parameter('reference_subscribers', 1, 'Subscribers of reference to wait for before the '
              'first message (the controllers of a fleet)', 0, 1000, read_only=True),
    Parameter('frame_id', 'odom', 'Frame of the published pose', read_only=True),
    Parameter('child_frame_id', 'reference', 'Frame of the reference cart', read_only=True),
] + LOOP_PARAMETERS

# Declared by the node itself: a list of doubles with an empty default (see _declare_waypoints).
_WAYPOINTS = next(spec for spec in PARAMETERS if spec.name == 'path_waypoints')
_TABLE = [spec for spec in PARAMETERS if spec is not _WAYPOINTS]
# The transient-local subscription of paths, as Nav2's planner server publishes them.
_LATCHED_PATH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
_VOLATILE_PATH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)


@dataclass(frozen=True)
class ReferenceConfiguration:
    """The reference motion (None when chasing or driven) and how much of it to draw."""

    trajectory: Any  # a trajectory of tiny_decoupling.core.trajectory, with sample(t)
    path_duration: float
    shape: str = 'circle'
    limits: MotionLimits = MotionLimits()
    cmd_vel_timeout: float = 0.5
    path_smoothing: float = 0.1

    @staticmethod
    def build(values: Dict[str, Any]) -> 'ReferenceConfiguration':
        """Build and validate from parameter values (ValueError names a bad one)."""
        shape = values['shape']
        limits = MotionLimits(**{name: values[name] for name in LIMIT_NAMES})
        if not values['cmd_vel_timeout'] > 0.0:
            raise ValueError(f'cmd_vel_timeout must be > 0, got {values["cmd_vel_timeout"]!r}')
        driven = {'shape': shape, 'limits': limits, 'cmd_vel_timeout': values['cmd_vel_timeout'],
                  'path_smoothing': values['path_smoothing']}
        if shape in DRIVEN_SHAPES:
            axle_at_rest(values['initial_pose'], values['com_offset'])  # refuses a bad pose
        check_topic_name('target_topic', values['target_topic'])
        if shape == 'chase' or shape in DRIVEN_SHAPES:
            return ReferenceConfiguration(None, 0.0, **driven)
        if shape == 'excitation':
            trajectory = _excitation(
                limits, values['excitation_radius'], tuple(values['excitation_band']),
                values['excitation_components'], values['excitation_seed'],
                values['excitation_reverse'], tuple(values['initial_pose']), values['com_offset'])
            span = values['path_duration'] or min(trajectory.period, EXCITATION_AHEAD)
            return ReferenceConfiguration(trajectory, span, **driven)
        values = dict(values, initial_pose=tuple(values['initial_pose']))
        trajectory = make_reference(shape, **values)
        span = values['path_duration']
        if span == 0.0:
            w = abs(values['angular_velocity'])
            span = {'circle': 2.0 * math.pi / w if w > 1e-9 else 10.0,
                    'figure_eight': values['period'], 'sinusoid': values['period']}.get(
                        shape, 10.0)
        return ReferenceConfiguration(trajectory, span, **driven)


# The same values, the same excitation: built once (its design takes 0.05 to 0.3 s), not at
# every parameter change the node validates and applies.
_excitation = lru_cache(maxsize=4)(Excitation)


def velocity_command(twist: Twist) -> Tuple[float, float]:
    """Return (v, w) = (linear.x, angular.z) of a Twist, or raise ValueError if not finite."""
    linear, angular = twist.linear, twist.angular
    values = (linear.x, linear.y, linear.z, angular.x, angular.y, angular.z)
    if not all(map(math.isfinite, values)):
        raise ValueError('velocity command has a non-finite field')
    return linear.x, angular.z


def stamped_twist(message: TwistStamped) -> Twist:
    """Return the twist of a TwistStamped, or raise ValueError if its stamp is no time."""
    check_stamp(message.header.stamp, 'velocity command')
    return message.twist


class PathReader:
    """Read serialized nav_msgs/Path into points; refuse a frame other than the reference's."""

    MAX_POSES = MAX_POINTS

    def __init__(self, frame_id: str):
        self.frame_id = frame_id

    def __call__(self, data: bytes) -> np.ndarray:
        """Return the (x, y) of the path's poses, (n, 2), or raise ValueError saying why not."""
        fields = read_path(data, self.MAX_POSES)  # from the bytes: rclpy takes 40 us a pose
        if fields.frame_id not in ('', self.frame_id):
            raise ValueError(f"path is in frame '{fields.frame_id}', the reference in "
                             f"'{self.frame_id}' (no transform here: set frame_id to the "
                             "path's frame)")
        return fields.points


class ReferenceNode(ConfiguredNode):
    """The target cart: /clock in; reference and reference_path out."""

    PATH_POINTS = 400
    DRAW_PERIOD = 0.2    # s of the reference's time between drawings of a twist plan
    ROLLING_PERIOD = 1.0  # s of the reference's time between drawings of an excitation
    ROLLING_POINTS = 100  # poses of each: a drawing costs ~40 us a pose, in the loop
    SEEN_PATHS = 8       # paths of each subscription kept to know the other's copy of

    def __init__(self, **kwargs: Any):
        super().__init__('reference', _TABLE, ReferenceConfiguration.build, **kwargs)
        get = self.get_parameter
        self._frames = (get('frame_id').value, get('child_frame_id').value)
        self._message = OdometryWriter(*self._frames)
        self._read_target = PlanarReader().read
        # The chased cart's stamps are passed on as they are: judged by what they say only.
        self._target_guard = InputGuard('target odometry', ordered=False)
        self._last_tick = None       # ns of the previous /clock tick
        self._published_ahead = None  # ns of the reference published a step ahead
        self._started_ns = None
        self._motion = self._driven_motion(self._declare_waypoints())
        self._draw_pending, self._drawn_at = False, -math.inf
        # An excitation is drawn ahead of the newest time published, again and again.
        self._rolling, self._newest = self.configuration.shape == 'excitation', 0.0
        if self.configuration.shape in FIXED_WHILE_RUNNING:
            self.add_on_set_parameters_callback(self._keep_motion)
        # The messages each path subscription heard that the other has not (yet).
        self._unmatched_paths = {durability: deque(maxlen=self.SEEN_PATHS)
                                 for durability in ('latched', 'volatile')}
        self.duplicate_paths = 0  # second copies of a path: heard on both subscriptions, or resent
        self._path_points = None  # of the path followed
        self._read_path = PathReader(self._frames[0])
        self._publisher = self.create_control_publisher(Odometry, 'reference')
        self._path_publisher = self.create_publisher(Path, 'reference_path', LATCHED_QOS)
        self.diagnostics = Diagnostics(self)
        self._take_tick = self.diagnostics.taker('/clock', read_stamp)
        self._publish_path()
        self.start_when_matched([(self._publisher, get('reference_subscribers').value)],
                                self._subscribe)

    @property
    def motion(self) -> Optional[Any]:
        """Return the driven reference (TwistReference or PathReference), or None."""
        return self._motion

    def _declare_waypoints(self) -> Any:
        """
        Declare path_waypoints and return its points (None if empty).

        Declared here, not from the table: a table's empty list is a string array, and this is
        a list of numbers (integers taken as doubles), possibly empty.
        """
        descriptor = _WAYPOINTS.descriptor()
        descriptor.dynamic_typing = True
        try:
            value = self.declare_parameter(_WAYPOINTS.name, None, descriptor).value
            return waypoints_from_parameter(value if value is not None else [])
        except (ParameterException, ValueError, TypeError) as error:
            self.destroy_node()
            raise ConfigurationError(str(error)) from None

    def _driven_motion(self, waypoints: Any) -> Optional[Any]:
        """Return the reference driven from the ROS world, for shape twist or path."""
        config = self.configuration
        pose = tuple(self.parameter_value('initial_pose'))
        d = self.parameter_value('com_offset')
        try:
            if config.shape == 'twist':
                return TwistReference(config.limits, config.cmd_vel_timeout, pose, d)
            if config.shape == 'path':
                return PathReference(config.limits, config.path_smoothing, pose, d, waypoints)
        except ValueError as error:
            self.destroy_node()
            raise ConfigurationError(str(error)) from None
        return None

    def _keep_motion(self, changes: List[Any]) -> SetParametersResult:
        """Refuse a run-time change of what the running motion of time is made of."""
        shape = self.configuration.shape
        changed = [parameter.name for parameter in changes
                   if parameter.name in FIXED_WHILE_RUNNING[shape]
                   and _plain(parameter.value) != _plain(self.parameter_value(parameter.name))]
        if changed:
            return SetParametersResult(successful=False, reason=(
                f'{", ".join(changed)} cannot change while shape {shape} runs: its motion '
                'would jump (set it at start)'))
        return SetParametersResult(successful=True)

    def on_configuration(self, configuration: ReferenceConfiguration) -> None:
        """Apply limits changed at run time from the reference's current time; redraw."""
        motion = self._motion
        if isinstance(motion, TwistReference):
            if (motion.limits, motion.timeout) != (configuration.limits,
                                                   configuration.cmd_vel_timeout):
                motion.reconfigure(configuration.limits, configuration.cmd_vel_timeout)
        elif isinstance(motion, PathReference):
            if (motion.limits, motion.smoothing) != (configuration.limits,
                                                     configuration.path_smoothing):
                motion.reconfigure(configuration.limits, configuration.path_smoothing)
        self._publish_path()

    def _subscribe(self) -> None:
        self.diagnostics.report(Diagnostics.OK, 'publishing')
        shape = self.configuration.shape
        if shape == 'chase':
            self.create_control_subscription(
                Odometry, self.parameter_value('target_topic'), self._on_target)
            return
        if shape == 'twist':
            # Raw, as every subscription of the package's nodes: bytes that do not
            # deserialize are dropped, counted and warned about here, not in the middleware.
            self.create_control_subscription(
                Twist, 'cmd_vel', lambda data: self._on_command(
                    'cmd_vel', data, lambda message: message))
            self.create_control_subscription(
                TwistStamped, 'cmd_vel_stamped', lambda data: self._on_command(
                    'cmd_vel_stamped', data, stamped_twist))
        elif shape == 'path':
            # A transient-local subscription hears the latched path of a transient-local
            # publisher (Nav2's planner), but no volatile publisher; a volatile one hears
            # both, live. Both, then, and the second copy of a message dropped.
            self.create_subscription(
                Path, 'path', lambda data: self._on_path('latched', data), _LATCHED_PATH_QOS,
                raw=True,
                event_callbacks=SubscriptionEventCallbacks(incompatible_qos=lambda _: None))
            self.create_subscription(Path, 'path', lambda data: self._on_path('volatile', data),
                                     _VOLATILE_PATH_QOS, raw=True)
        if self.get_parameter('mode').value == 'realtime':
            self._started_ns = self.now_ns()
            loop = self.create_loop_timer(1.0 / self.get_parameter('publish_rate').value,
                                          self._on_timer)
            self.diagnostics.watch('timer', loop)
        else:
            self.create_control_subscription(Clock, '/clock', self._on_clock)

    def _reference_time(self) -> float:
        """Return the reference's time now (s): of the newest tick, or since the start."""
        if self._started_ns is not None:
            return (self.now_ns() - self._started_ns) * 1e-9
        return 0.0 if self._last_tick is None else self._last_tick * 1e-9

    def _on_command(self, stream: str, data: bytes, twist_of: Any) -> None:
        msg_type = Twist if stream == 'cmd_vel' else TwistStamped
        command = self.diagnostics.take(stream, data, lambda data: velocity_command(
            twist_of(deserialized(data, msg_type))))
        if command is not None:
            self._motion.command(self._reference_time(), *command)
            self._draw_pending = True

    def _on_path(self, heard_on: str, data: bytes) -> None:
        """Take a path heard on the ``heard_on`` subscription, unless it is the other's copy."""
        # Each subscription hears a message once: one the other heard and this one had not
        # is its copy. The same bytes sent again later (a route resent) are a new message.
        other = self._unmatched_paths['volatile' if heard_on == 'latched' else 'latched']
        if data in other:
            other.remove(data)
            self.duplicate_paths += 1
            return
        self._unmatched_paths[heard_on].append(data)
        points = self.diagnostics.take('path', data, self._read_path)
        if points is None:
            return
        if self._path_points is not None and np.array_equal(points, self._path_points):
            # A planner's same plan again: the motion goes on.
            self.duplicate_paths += 1
            return
        try:
            self._motion.set_path(self._reference_time(), points)
        except ValueError as error:
            self.diagnostics.drop('path', str(error))
            return
        self._path_points = points
        self._publish_path()

    def _on_target(self, data: bytes) -> None:
        target = self.diagnostics.take('target odometry', data, self._read_target,
                                       self._target_guard.check)
        if target is not None:
            self._publisher.publish(self._message.pack(*target))

    def _on_timer(self) -> None:
        """Realtime: the reference at the time since this node started, stamped now."""
        now = self.now_ns()
        self._publish_at(now, (now - self._started_ns) * 1e-9)

    def _on_clock(self, data: bytes) -> None:
        tick = self._take_tick(data)
        if tick is None:
            return
        if tick != self._published_ahead:
            self._publish_at(tick, tick * 1e-9)
        ahead = None if self._last_tick is None else 2 * tick - self._last_tick
        if ahead is not None and tick < ahead <= MAX_STAMP_NS:
            self._publish_at(ahead, ahead * 1e-9)
            self._published_ahead = ahead
        self._last_tick = tick

    def _publish_at(self, stamp: int, t: float) -> None:
        source = self._motion if self._motion is not None else self.configuration.trajectory
        sample = source.sample(t)
        self._publisher.publish(self._message.pack(stamp, sample.pose, sample.twist))
        if self._draw_pending and t - self._drawn_at >= self.DRAW_PERIOD:
            self._publish_path()
        elif self._rolling and t > self._newest:
            self._newest = t
            if t - self._drawn_at >= self.ROLLING_PERIOD:
                self._publish_path()

    def _publish_path(self) -> None:
        if self._motion is not None:
            motion = self._motion
            start = motion.time if math.isfinite(motion.time) else 0.0
            span = max(motion.rest_time - start, 0.0)
            self._draw_pending, self._drawn_at = False, start
            count = self.PATH_POINTS if span > 0.0 else 0
            times = [start + span * i / max(count, 1) for i in range(count + 1)]
            self._path_publisher.publish(self._drawing(times, motion.preview))
            return
        config = self.configuration
        if config.trajectory is None:
            return
        start = self._newest if self._rolling else 0.0
        self._drawn_at = start
        count = self.ROLLING_POINTS if self._rolling else self.PATH_POINTS
        times = [start + config.path_duration * i / count for i in range(count + 1)]
        self._path_publisher.publish(self._drawing(times, config.trajectory.sample))

    def _drawing(self, times: Sequence[float], sample: Any) -> Path:
        """Return the Path of point c's poses at ``times``, each stamped with its time."""
        frame = self._frames[0]
        path = Path()
        path.header.frame_id = frame
        for t in times:
            x, y, theta = sample(t).pose
            pose = PoseStamped()
            pose.header.frame_id = frame
            pose.header.stamp = time_from_ns(max(int(round(t * 1e9)), 0))
            pose.pose.position.x, pose.pose.position.y = x, y
            orientation = pose.pose.orientation
            orientation.z, orientation.w = math.sin(theta / 2), math.cos(theta / 2)
            path.poses.append(pose)
        return path


def _plain(value: Any) -> Any:
    """Return a parameter's value comparable with ==: a sequence as a tuple."""
    return value if isinstance(value, (str, int, float, bool)) else tuple(value)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the reference node with ``argv`` (sys.argv[1:] if None); return the exit code."""
    return run(ReferenceNode, argv)


if __name__ == '__main__':
    sys.exit(main())
