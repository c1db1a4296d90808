"""
The pytest plugin as a user meets it: a test file of their own, no conftest, outside the repo.

Each case runs pytest in a process of its own (``pytester``), as a user would, on a test
file written to a fresh directory; the fixtures come from the plugin the installed package
registers (entry point ``pytest11``), not from the package's own conftest.
"""

from pathlib import Path

from sim_runs import sim_summary

pytest_plugins = ['pytester']

CONFIG = Path(__file__).resolve().parents[1] / 'config'

# docs/testing.md's first test, as written, with the gains that fail added: in a
# directory of its own, it finds the package's config wherever the package is installed.
FIRST_TEST = (Path(__file__).resolve().parents[1] / 'docs' / 'testing.md').read_text().split(
    '## A first test\n\n```python\n', 1)[1].split('```', 1)[0]
GAINS_TEST = FIRST_TEST.replace('[(400.0, 40.0)]', '[(400.0, 40.0), (0.0, 0.0)]', 1)
assert GAINS_TEST != FIRST_TEST

CUSTOM_LAW_TEST = """
class ConstantTorque:
    '''A law of the user's: the same torque on both wheels, whatever the error.'''

    def torque(self, q, q_dot, reference):
        return (1.25, 1.25)


def test_the_law_passed_in_is_the_one_that_runs(cart_loop):
    loop = cart_loop(law=ConstantTorque())
    summary = loop.run(0.5)
    assert summary['max_abs_torque_nm'] == 1.25
    assert set(loop.samples.tau_right) == {1.25}
    assert loop.nodes['controller'].configuration.law.__class__ is ConstantTorque
"""

PROBE_TEST = """
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock

from tiny_decoupling.nodes.reference import ReferenceNode


def test_the_reference_answers_the_clock(ros_context, executor, topic_probe, spin_until):
    executor.add_node(ReferenceNode(context=ros_context))
    reference = topic_probe('reference', Odometry)
    clock = topic_probe.node.create_publisher(Clock, '/clock', 10)
    spin_until(lambda: clock.get_subscription_count() == 1, what='the reference on /clock')
    clock.publish(Clock())
    spin_until(lambda: len(reference) == 1, what='a reference')
    assert reference.last.header.stamp.sec == 0


def test_a_probe_sees_what_the_loop_publishes(cart_loop, topic_probe, spin_until):
    odometry = topic_probe('/odom', Odometry)
    cart_loop(duration=0.05)
    spin_until(lambda: len(odometry) >= 20, timeout=30.0, what='twenty odometry messages')
    assert odometry.last.header.frame_id == 'odom'


def test_a_condition_never_met_fails_with_what_was_seen(cart_loop, topic_probe, spin_until):
    odometry = topic_probe('/odom', Odometry)
    cart_loop(duration=0.01)
    spin_until(lambda: len(odometry) > 10 ** 6, timeout=2.0, what='a million messages')
"""


def test_a_gain_assertion_passes_with_gains_and_fails_without(pytester):
    pytester.makepyfile(test_gains=GAINS_TEST)
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider')
    result.assert_outcomes(passed=1, failed=1)
    # Without gains the cart stays where it starts, off the circle: the assertion fails.
    result.stdout.fnmatch_lines(['E * assert * < 0.01',
                                 '*test_the_cart_ends_within_a_centimetre[[]0.0-0.0[]]*'])


def test_a_custom_law_object_runs_in_the_loop(pytester):
    pytester.makepyfile(test_law=CUSTOM_LAW_TEST)
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider')
    result.assert_outcomes(passed=1)


def test_probes_and_spin_until_report_what_they_saw(pytester):
    pytester.makepyfile(test_probe=PROBE_TEST)
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider')
    result.assert_outcomes(passed=2, failed=1)
    result.stdout.fnmatch_lines(['*a million messages not met within 2 s; the probes saw:*',
                                 '*/odom: * messages, last *'])


REPLAY_TEST = """
from pathlib import Path

from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from tiny_decoupling.nodes.controller import ControllerNode
from tiny_decoupling.tools.replay import Replayer

BAG = Path('{bag}')


def test_the_controller_answers_a_recorded_run(ros_context, executor, topic_probe, spin_until):
    torques = topic_probe('/wheel_torques', Float64MultiArray)
    # Deep queues on both ends: a bag replayed faster than recorded loses nothing.
    controller = ControllerNode(context=ros_context,
                                parameter_overrides=[Parameter('qos_depth', value=1000)])
    replay = Replayer(BAG, topics=['/odom', '/reference'], rate=5.0, qos_depth=1000,
                      wait_for_subscribers=1, context=ros_context)
    for node in (controller, replay):
        executor.add_node(node)
    spin_until(replay.done.done, timeout=60.0, what='the end of the bag')
    spin_until(lambda: len(torques) >= {steps}, timeout=10.0, what='a torque for each odometry')
    assert all(abs(torque) <= 600.0 for message in torques.messages for torque in message.data)
"""


def test_a_recorded_run_replayed_into_the_controller_under_test(pytester, tmp_path):
    sim_summary(CONFIG / 'paper.yaml', 0.5, tmp_path / 'run', '--in-process')
    pytester.makepyfile(test_replay_into_controller=REPLAY_TEST.format(
        bag=tmp_path / 'run' / 'bag', steps=500))
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider')
    result.assert_outcomes(passed=1)


NAMED_LAW_TEST = """
import os


def test_a_law_named_module_colon_class_is_built_and_runs(cart_loop):
    loop = cart_loop(law='my_laws:Braking', overrides={'controller': {'k0': 3.0}})
    summary = loop.run(0.2)
    assert summary['max_abs_torque_nm'] == 3.0


def test_the_run_is_in_the_domain_it_was_given():
    assert os.environ['ROS_DOMAIN_ID'] == '77'
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
"""

MY_LAWS = """
class Braking:
    '''Built by the controller as Braking(cart, k0, k1, feedforward): k0 N m on each wheel.'''

    def __init__(self, cart, k0, k1, feedforward):
        self.level = k0

    def torque(self, q, q_dot, reference):
        return (-self.level, -self.level)
"""


def test_a_law_named_by_module_and_class_and_a_domain_given(pytester):
    pytester.makepyfile(my_laws=MY_LAWS, test_named=NAMED_LAW_TEST)
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider', '--ros-domain-id', '77')
    result.assert_outcomes(passed=2)


class RaisingLaw:
    """A law with a bug in it."""

    def torque(self, q, q_dot, reference):
        raise ZeroDivisionError('the law divided by zero')


def test_a_law_that_raises_sends_zero_torque_and_says_so(cart_loop, capfd):
    loop = cart_loop(law=RaisingLaw())
    summary = loop.run(0.1)
    assert summary['max_abs_torque_nm'] == 0.0 and not summary['diverged']
    assert 'the law gave an error: ZeroDivisionError: the law divided by zero' in (
        capfd.readouterr().err)
