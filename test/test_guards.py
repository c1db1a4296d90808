"""The input guards and the command shaper, without ROS."""

import pytest

from tiny_decoupling.guards import extrapolate, InputGuard, TorqueShaper
from tiny_decoupling.trajectory import Circle

MS = 1_000_000


def test_guard_refuses_late_future_and_jumping_messages():
    guard = InputGuard('reference', max_future=0.5, max_jump=1.0, horizon=0.1)
    assert guard.check(100 * MS, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 100 * MS) == ''
    assert 'older than the newest' in guard.check(100 * MS, (0.0, 0.0, 0.0), (1, 0, 0), 0)
    assert 'older than the newest' in guard.check(90 * MS, (0.0, 0.0, 0.0), (1, 0, 0), 0)
    assert 'in the future' in guard.check(2000 * MS, (0.01, 0, 0), (1, 0, 0), 100 * MS)
    # 10 ms later at 1 m/s the reference should be near x = 0.01: 3 m off is a jump.
    assert 'jumped by 3' in guard.check(110 * MS, (3.01, 0.0, 0.0), (1, 0, 0), 110 * MS)
    assert guard.check(110 * MS, (0.01, 0.0, 0.0), (1.0, 0.0, 0.0), 110 * MS) == ''
    # After a silence longer than the horizon a far position starts the stream afresh.
    assert guard.check(400 * MS, (3.0, 0.0, 0.0), (1.0, 0.0, 0.0), 400 * MS) == ''
    assert guard.age(500 * MS) == pytest.approx(0.1)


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
