"""
rosbag2's QoS profiles as data: policy names and rmw integers, durations, metadata entries.

The writer writes the publishers' offers as rosbag2 does (metadata version 9, policy names);
replay reads them back, with names or rmw integers (up to version 8), and makes rclpy
profiles of them in :mod:`tiny_decoupling.nodes.qos`.
"""

from typing import Any, Dict, Iterable, List, Mapping

from tiny_decoupling.bags.layout import load_yaml
import yaml

NANOSECONDS_PER_SECOND = 1_000_000_000
# RMW_DURATION_INFINITE, what rclpy's Infinite holds.
DURATION_INFINITE = 2 ** 63 - 1
# What RMW implementations wrote for an infinite duration before RMW_DURATION_INFINITE
# (bags from Foxy); rosbag2 reads them as infinite.
_FOXY_INFINITIES = frozenset({
    (0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF), (9223372036, 854775807)})

# QoS policy values (rmw enums) and the names rosbag2 writes for them since version 9; the
# names are those of rclpy's policy enums, in lower case.
POLICY_NAMES = {
    'history': {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'},
    'reliability': {
        0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown', 4: 'best_available'},
    'durability': {
        0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
        4: 'best_available'},
    'liveliness': {
        0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
        5: 'best_available'},
}
DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# rmw_qos_profile_default, used for keys a plain dict leaves out.
DEFAULT_QOS = {
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': {'sec': 0, 'nsec': 0}, 'lifespan': {'sec': 0, 'nsec': 0},
    'liveliness': 'system_default', 'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
    'avoid_ros_namespace_conventions': False,
}


def policy_name(key: str, value: Any, strict: bool = True) -> str:
    """
    Turn a policy value (rmw integer, enum or name) into the name rosbag2 writes.

    A value of no ``key`` policy raises ValueError, or is ``'unknown'`` unless ``strict``.
    """
    names = POLICY_NAMES[key]
    if isinstance(value, str):
        name = value.strip().lower()
    else:
        try:
            name = names.get(int(getattr(value, 'value', value)))
        except (TypeError, ValueError):
            name = None
    if name in names.values():
        return name
    if strict:
        raise ValueError(f'unknown {key} policy {value!r}')
    return 'unknown'


def duration_entry(key: str, value: Any) -> Dict[str, int]:
    """Turn a duration (dict, nanoseconds or rclpy Duration) into rosbag2's {sec, nsec}."""
    if isinstance(value, Mapping):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    nanoseconds = int(getattr(value, 'nanoseconds', value))
    if nanoseconds < 0:
        raise ValueError(f'negative {key} duration {value!r}')
    return {
        'sec': nanoseconds // NANOSECONDS_PER_SECOND,
        'nsec': nanoseconds % NANOSECONDS_PER_SECOND,
    }


def qos_profile_to_dict(profile: Any) -> Dict[str, Any]:
    """
    Serialise one QoS profile the way rosbag2 (metadata version 9) does.

    ``profile`` is a plain dict (missing keys default to ``rmw_qos_profile_default``) or an
    object with the attributes of ``rclpy.qos.QoSProfile``.
    """
    result = {}
    for key, default in DEFAULT_QOS.items():
        if isinstance(profile, Mapping):
            value = profile.get(key, default)
        else:
            value = getattr(profile, key, default)
        if value is None:
            value = default
        if key in POLICY_NAMES:
            result[key] = policy_name(key, value)
        elif key in DURATIONS:
            result[key] = duration_entry(key, value)
        elif key == 'depth':
            result[key] = int(value)
        else:
            result[key] = bool(value)
    return result


def serialize_qos_profiles(profiles: Iterable[Any]) -> str:
    """Serialise QoS profiles to the YAML string rosbag2 puts into channel metadata."""
    dumped = [qos_profile_to_dict(p) for p in profiles]
    if not dumped:
        return '[]'
    return yaml.safe_dump(dumped, default_flow_style=False, sort_keys=False).rstrip('\n')


def read_duration(value: Any) -> int:
    """
    Read a recorded ``{sec, nsec}`` duration in nanoseconds.

    A missing duration, and the infinities of every RMW and ROS release, are
    :data:`DURATION_INFINITE`.
    """
    if not isinstance(value, Mapping):
        return DURATION_INFINITE
    seconds, nanoseconds = int(value.get('sec', 0)), int(value.get('nsec', 0))
    if (seconds, nanoseconds) in _FOXY_INFINITIES:
        return DURATION_INFINITE
    total = seconds * NANOSECONDS_PER_SECOND + nanoseconds
    if total < 0 or total >= DURATION_INFINITE:
        return DURATION_INFINITE
    return total


def parse_qos_profiles(offered: Any) -> List[Dict[str, Any]]:
    """
    Parse a topic's ``offered_qos_profiles`` into dicts of policy names and nanoseconds.

    Parameters
    ----------
    offered : str or list of dict
        As rosbag2 keeps them: a YAML string (channel metadata; ``metadata.yaml`` before
        version 9, with rmw integers) or a list of dicts (``metadata.yaml`` version 9, with
        policy names). Empty or None means no profile was recorded.

    Returns
    -------
    list of dict
        Each profile's policies by name (``'unknown'`` if unreadable), durations in ns
        (:func:`read_duration`), ``depth`` and ``avoid_ros_namespace_conventions``.

    """
    if isinstance(offered, str):
        try:
            offered = load_yaml(offered) if offered.strip() else []
        except yaml.YAMLError:
            offered = []
    profiles = []
    for item in offered or []:
        if not isinstance(item, Mapping):
            continue
        profile = {key: policy_name(key, item.get(key), strict=False) for key in POLICY_NAMES}
        profile.update({key: read_duration(item.get(key)) for key in DURATIONS})
        profile['depth'] = int(item.get('depth', 0) or 0)
        profile['avoid_ros_namespace_conventions'] = bool(
            item.get('avoid_ros_namespace_conventions', False))
        profiles.append(profile)
    return profiles
