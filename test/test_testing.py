"""
The pytest plugin as a user meets it: a test file of their own, no conftest, outside the repo.

Each case runs pytest in a process of its own (``pytester``), as a user would, on a test
file written to a fresh directory; the fixtures come from the plugin the installed package
registers (entry point ``pytest11``), not from the package's own conftest.
"""

from pathlib import Path

pytest_plugins = ['pytester']

PHYSICAL = Path(__file__).resolve().parents[1] / 'config' / 'physical.yaml'

GAINS_TEST = f"""
import pytest

@pytest.mark.parametrize('k0, k1', [(400.0, 40.0), (0.0, 0.0)])
def test_the_cart_ends_within_a_centimetre(cart_loop, k0, k1):
    loop = cart_loop('{PHYSICAL}', overrides={{'controller': {{'k0': k0, 'k1': k1}}}})
    summary = loop.run(5.0)
    assert summary['final_position_error_m'] < 0.01
"""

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
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines(['*a million messages not met within 2 s; the probes saw:*',
                                 '*/odom: * messages, last *'])
