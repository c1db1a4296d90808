"""The input guards and the command shaper, without ROS."""

import pytest

from tiny_decoupling.core.guards import (
    DropCounter, extrapolate, implausible, InputGuard, TorqueShaper)
from tiny_decoupling.core.trajectory import Circle

MS = 1_000_000


def test_guard_refuses_late_future_and_jumping_messages():
    guard = InputGuard('reference', max_jump=1.0, horizon=0.1, max_lead=0.05)
    assert guard.check(100 * MS, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 100 * MS) == ''
    assert 'older than the newest' in guard.check(100 * MS, (0.0, 0.0, 0.0), (1, 0, 0), 100 * MS)
    assert 'older than the newest' in guard.check(90 * MS, (0.0, 0.0, 0.0), (1, 0, 0), 100 * MS)
    assert 'ahead of this node' in guard.check(2000 * MS, (0.01, 0, 0), (1, 0, 0), 100 * MS)
    assert '0.150 s old' in guard.check(150 * MS, (0.01, 0, 0), (1, 0, 0), 300 * MS)
    # 10 ms later at 1 m/s the reference should be near x = 0.01: 3 m off is a jump.
    assert 'jumped by 3' in guard.check(110 * MS, (3.01, 0.0, 0.0), (1, 0, 0), 110 * MS)
    assert guard.check(110 * MS, (0.01, 0.0, 0.0), (1.0, 0.0, 0.0), 110 * MS) == ''
    # After a silence longer than the horizon a far position starts the stream afresh.
    assert guard.check(400 * MS, (3.0, 0.0, 0.0), (1.0, 0.0, 0.0), 400 * MS) == ''
    assert guard.age(500 * MS) == pytest.approx(0.1)


@pytest.mark.parametrize('lead', [0.01, 0.04])
def test_a_stamp_ahead_of_the_clock_is_judged_by_the_jump_check_and_locks_nothing_out(lead):
    guard = InputGuard('reference', max_jump=1.0, horizon=0.1, max_lead=0.05)
    now = 1000 * MS
    assert guard.check(now, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), now) == ''
    # Far off and stamped ahead: the lead is within the clock skew, the silence (by the
    # clock) is short, so the jump check sees it.
    ahead = now + int(lead * 1e9)
    assert 'jumped' in guard.check(ahead, (5.0, 0.0, 0.0), (1.0, 0.0, 0.0), now + MS)
    # The valid stream goes on as if nothing had come.
    assert guard.check(now + 2 * MS, (0.002, 0.0, 0.0), (1.0, 0.0, 0.0), now + 2 * MS) == ''
    # Further ahead than the clocks of two hosts disagree: refused whatever it says.
    assert 'ahead' in guard.check(now + 300 * MS, (0.3, 0.0, 0.0), (1, 0, 0), now + 3 * MS)
    assert guard.check(now + 3 * MS, (0.003, 0.0, 0.0), (1.0, 0.0, 0.0), now + 3 * MS) == ''


@pytest.mark.parametrize('pose, twist, words', [
    ((1e100, 0.0, 0.0), (0.0, 0.0, 0.0), 'position'),
    ((0.0, -2e6, 0.0), (0.0, 0.0, 0.0), 'position'),
    ((0.0, 0.0, 0.0), (5e3, 0.0, 0.0), 'speed'),
    ((0.0, 0.0, 0.0), (0.0, -1e4, 0.0), 'speed'),
    ((0.0, 0.0, 0.0), (0.0, 0.0, 1e5), 'turn rate'),
])
def test_no_guard_accepts_what_no_cart_can_say(pose, twist, words):
    for guard in (InputGuard('odom'), InputGuard('odom', ordered=False)):
        assert words in guard.check(0, pose, twist)
        assert words in guard.check(0, pose, twist, 0)
        assert guard.latest is None
    assert implausible((1e5, -1e5, 3.0), (100.0, 10.0, 50.0)) == ''


def test_drops_are_counted_and_warned_once_a_period_per_stream():
    warnings = []
    drops = DropCounter(warnings.append, period=3600.0)
    for _ in range(5):
        drops.drop('odom', 'odometry is truncated')
    drops.drop('/clock', 'message is truncated')
    assert drops.values() == {'dropped_odom': 5, 'dropped_/clock': 1}
    assert warnings == ['dropped odom: odometry is truncated',
                        'dropped /clock: message is truncated']
    drops = DropCounter(warnings.append, period=0.0)
    warnings.clear()
    drops.drop('odom', 'a')
    drops.drop('odom', 'b')
    assert warnings == ['dropped odom: a', 'dropped odom: b']


def test_extrapolation_follows_the_circle_to_second_order():
    circle = Circle()
    for dt in (-0.01, 0.005, 0.02):
        predicted = extrapolate(circle.sample(3.0), dt).pose
        actual = circle.sample(3.0 + dt).pose
        assert predicted == pytest.approx(actual, abs=2 * abs(dt) ** 3 * 10)


def test_shaper_saturates_limits_the_rate_and_stops_at_once():
    shaper = TorqueShaper(max_torque=5.0, max_torque_rate=100.0)
    assert shaper.shape((50.0, -50.0), 0.01) == pytest.approx((1.0, -1.0))
    assert shaper.shape((50.0, -50.0), 0.02) == pytest.approx((3.0, -3.0))
    assert shaper.shape((50.0, -50.0), 1.0) == pytest.approx((5.0, -5.0))
    assert shaper.stop() == (0.0, 0.0)
    assert shaper.shape((50.0, 0.5), 0.001) == pytest.approx((0.1, 0.1))


def test_a_throttle_lets_one_call_through_a_period(monkeypatch):
    from tiny_decoupling.core import guards
    now = [100.0]
    monkeypatch.setattr(guards.time, 'monotonic', lambda: now[0])
    throttle = guards.Throttle(5.0)
    assert throttle() and not throttle()
    now[0] += 4.9
    assert not throttle()
    now[0] += 0.2
    assert throttle() and not throttle()
