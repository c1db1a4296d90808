"""A bag's metadata as its files hold it, and where ``metadata.yaml`` says otherwise."""

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

from tiny_decoupling.bags.layout import METADATA_FILE
from tiny_decoupling.bags.qos import NANOSECONDS_PER_SECOND
from tiny_decoupling.bags.reader import (
    listed_files, mcap_files, read_metadata, reconstruct_metadata)


def _nanoseconds(metadata: Mapping[str, Any], key: str, field: str) -> Optional[int]:
    """Read ``metadata[key][field]`` as an integer, None if it is missing or not one."""
    value = metadata.get(key)
    value = value.get(field) if isinstance(value, Mapping) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _bag_time(nanoseconds: Optional[int]) -> str:
    """Write a bag time (ns since the epoch) as seconds, to the nanosecond."""
    if nanoseconds is None:
        return '?'
    seconds, rest = divmod(nanoseconds, NANOSECONDS_PER_SECOND)
    return f'{seconds}.{rest:09d} s'


def _span(metadata: Mapping[str, Any]) -> Tuple[Any, Optional[int], Optional[int]]:
    """Return (message count, start, end) that a bag metadata mapping gives."""
    count = metadata.get('message_count')
    start = _nanoseconds(metadata, 'starting_time', 'nanoseconds_since_epoch')
    duration = _nanoseconds(metadata, 'duration', 'nanoseconds')
    end = None if start is None or duration is None else start + duration
    return count, start, end


def _count(value: Any) -> str:
    """Write a message count with thousands separators (anything else as it was given)."""
    if isinstance(value, int) and not isinstance(value, bool):
        return f'{value:,}'
    return repr(value)


def _describe_span(count: Any, start: Optional[int], end: Optional[int]) -> str:
    if count == 0:
        return 'no message'
    return f'{_count(count)} messages from {_bag_time(start)} to {_bag_time(end)}'


def _topic_name(entry: Any) -> Optional[str]:
    """Return the topic name of a ``topics_with_message_count`` entry, None if it has none."""
    if isinstance(entry, Mapping) and isinstance(entry.get('topic_metadata'), Mapping):
        name = entry['topic_metadata'].get('name')
        if isinstance(name, str) and name:
            return name
    return None


def _topic_entries(metadata: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Map each named topic of a metadata mapping to its first topic entry."""
    entries = {}
    for entry in metadata.get('topics_with_message_count') or []:
        name = _topic_name(entry)
        if name is not None:
            entries.setdefault(name, entry)
    return entries


def _file_disagreements(path: Path, files: List[Path]) -> List[str]:
    """Say which files ``metadata.yaml`` lists that are gone, and which it leaves out."""
    disagreements = []
    listed = {f.resolve(): f for f in listed_files(path)}
    absent = [f for f in listed.values() if not f.is_file()]
    if absent:
        disagreements.append(
            f'{METADATA_FILE} lists {", ".join(f.name for f in absent)}, not in {path}')
    unlisted = [f for f in files if f.resolve() not in listed]
    if unlisted:
        disagreements.append(
            f'{path} holds {", ".join(f.name for f in unlisted)}, which {METADATA_FILE} does '
            'not list')
    return disagreements


def _checked_topics(recorded: Mapping[str, Any], found: Mapping[str, Any],
                    disagreements: List[str]) -> List[Any]:
    """
    Return the topic entries of ``recorded`` with the counts and types the files hold.

    Topics only the files hold are added; what metadata.yaml says otherwise is appended to
    ``disagreements``.
    """
    said_topics, held_topics = _topic_entries(recorded), _topic_entries(found)
    topics = []
    miscounted = []
    for entry in recorded.get('topics_with_message_count') or []:
        name = _topic_name(entry)
        if name is None:
            topics.append(entry)  # no topic anybody could replay: kept as it was
            continue
        if said_topics[name] is not entry:
            continue  # listed twice: the first entry stands
        info = dict(entry['topic_metadata'])
        in_files = held_topics.get(name)
        count = in_files['message_count'] if in_files is not None else 0
        if entry.get('message_count') != count:
            miscounted.append((name, entry.get('message_count'), count))
        held_type = in_files['topic_metadata']['type'] if in_files is not None else ''
        if held_type and held_type != info.get('type'):
            disagreements.append(
                f'{METADATA_FILE} says {name} is {info.get("type")!r}; the files hold '
                f'{held_type}')
            info['type'] = held_type
        topics.append(dict(entry, topic_metadata=info, message_count=count))
    if miscounted:
        disagreements.append(
            f'{METADATA_FILE} counts '
            + ', '.join(f'{name} {_count(said)}' for name, said, _ in miscounted)
            + '; the files hold '
            + ', '.join(f'{name} {_count(held)}' for name, _, held in miscounted))
    missing = [entry for name, entry in held_topics.items() if name not in said_topics]
    if missing:
        disagreements.append(
            f'{METADATA_FILE} does not list '
            + ', '.join(f'{e["topic_metadata"]["name"]} ({e["topic_metadata"]["type"]}, '
                        f'{e["message_count"]:,} messages)' for e in missing)
            + ', which the files hold')
        topics.extend(missing)
    return topics


def checked_metadata(bag_dir) -> Tuple[Dict[str, Any], List[str]]:
    """
    Return a bag's metadata as its files hold it, and where ``metadata.yaml`` says otherwise.

    The starting time, duration, message counts (in all and per topic) and files are those
    of the ``.mcap`` files that :func:`~tiny_decoupling.bags.reader.read_messages` reads; a
    topic's type is its schema's. The rest (offered QoS, type hashes, custom data, ...) is
    metadata.yaml's, and topics only the files hold are added as the files describe them.
    Without metadata.yaml, or for a bare ``.mcap`` file, this is
    :func:`~tiny_decoupling.bags.reader.read_metadata`.

    Returns
    -------
    metadata : dict
        As :func:`~tiny_decoupling.bags.reader.read_metadata` returns it.
    disagreements : list of str
        One sentence for each thing metadata.yaml says otherwise than the files, naming both
        (an unreadable metadata.yaml is one); empty when they agree.

    """
    path = Path(bag_dir)
    files = mcap_files(path)
    found = reconstruct_metadata(path, files)
    if not (path.is_dir() and (path / METADATA_FILE).is_file()):
        return found, []
    try:
        recorded = read_metadata(path)
    except (OSError, ValueError) as error:
        return found, [f'{error}; reading the files without it']
    disagreements = _file_disagreements(path, files)
    said, held = _span(recorded), _span(found)
    # An empty bag has no span: rosbag2 writes what its clock gave for one.
    if said != held and not said[0] == held[0] == 0:
        disagreements.append(
            f'{METADATA_FILE} says {_describe_span(*said)}; the files hold '
            f'{_describe_span(*held)}')
    topics = _checked_topics(recorded, found, disagreements)
    metadata = dict(recorded)
    for key in ('starting_time', 'duration', 'message_count', 'relative_file_paths', 'files'):
        metadata[key] = found[key]
    metadata['topics_with_message_count'] = topics
    return metadata, disagreements
