"""
The QoS of every publisher and subscription of the package, as rclpy profiles.

- The control topics (odom, reference, wheel_torques): keep-last, volatile; reliable and 10
  deep unless the nodes' ``qos_reliability`` and ``qos_depth`` say otherwise.
- Latched topics (the paths RViz and Foxglove show whenever they connect): transient-local.
- The recorder adapts its request to the publishers' offers, and a replay its offers to the
  recorded ones, as rosbag2 does; recorded profiles are read with
  :mod:`tiny_decoupling.bags.qos`.
"""

from typing import Any, Iterable, Optional, Tuple

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy)

from tiny_decoupling.bags.qos import parse_qos_profiles

RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
               'best_effort': ReliabilityPolicy.BEST_EFFORT}
# rosbag2 play offers keep-last with rmw_qos_profile_default's depth on every topic.
PLAYBACK_DEPTH = 10


def control_qos(reliability: str = 'reliable', depth: int = 10) -> QoSProfile:
    """Return the QoS of a control topic: keep-last ``depth``, volatile, ``reliability``."""
    if reliability not in RELIABILITY:
        raise ValueError(f'reliability must be one of {", ".join(RELIABILITY)}, '
                         f'got {reliability!r}')
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=RELIABILITY[reliability], durability=DurabilityPolicy.VOLATILE)


# Reliable and deep enough that a lockstep loop never loses a step.
CONTROL_QOS = control_qos()
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
# /clock of a replay: reliable, so that best-effort (rclpy's TimeSource) and reliable
# subscribers both match, with rosbag2 play's depth.
CLOCK_QOS = control_qos(depth=PLAYBACK_DEPTH)


def adapted_qos(publishers: Iterable[Any], depth: int) -> QoSProfile:
    """
    Choose a subscription QoS that matches every offer, as rosbag2's adapt_request_to_offers.

    Of the ``qos_profile`` of each publisher (TopicEndpointInfo): reliable unless some
    publisher is not (or none is known), transient-local if every publisher is; keep-last
    ``depth``.
    """
    profiles = [info.qos_profile for info in publishers]
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    transient_local = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(
            DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE))


def _offered(enum: Any, name: str) -> Any:
    """Return the rclpy policy of a recorded name; an unknown one is the system default."""
    return enum.SYSTEM_DEFAULT if name == 'unknown' else enum[name.upper()]


def playback_qos(offered: Any, depth: int = PLAYBACK_DEPTH) -> Tuple[QoSProfile, Optional[str]]:
    """
    Choose the QoS to replay a topic with from its recorded offers, as rosbag2 play does.

    As ``Rosbag2QoS::adapt_offer_to_recorded_offers``: if all the offers
    (``offered_qos_profiles``, as :func:`tiny_decoupling.bags.qos.parse_qos_profiles` takes
    them) agree on reliability, durability, deadline and liveliness, that profile with
    keep-last ``depth``; else (or with none recorded) the rosbag2 default, reliable,
    volatile, keep-last ``depth``. Returns the profile and, when the offers disagree, why
    the default was used.
    """
    profiles = parse_qos_profiles(offered)
    if not profiles:
        return control_qos(depth=depth), None
    # The policies that decide whether endpoints match (not history, depth, lifespan).
    matching = {(p['reliability'], p['durability'], p['deadline'], p['liveliness'],
                 p['liveliness_lease_duration']) for p in profiles}
    if len(matching) > 1:
        return control_qos(depth=depth), (
            'the recorded publishers offered different QoS profiles; replayed with the '
            'rosbag2 default (reliable, volatile, keep-last 10)')
    first = profiles[0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=_offered(ReliabilityPolicy, first['reliability']),
        durability=_offered(DurabilityPolicy, first['durability']),
        deadline=Duration(nanoseconds=first['deadline']),
        lifespan=Duration(nanoseconds=first['lifespan']),
        liveliness=_offered(LivelinessPolicy, first['liveliness']),
        liveliness_lease_duration=Duration(nanoseconds=first['liveliness_lease_duration']),
        avoid_ros_namespace_conventions=first['avoid_ros_namespace_conventions'],
    ), None
