"""
Read rosbag2 MCAP bags without rosbag2: their messages in log-time order and their metadata.

A file without its summary (its writer was killed, or is still writing) is read up to its
last complete chunk (:func:`walk_records`); without ``metadata.yaml`` the bag metadata is
rebuilt from the files, as ``ros2 bag reindex`` would.
"""

from dataclasses import dataclass, field
import heapq
import itertools
import os
from pathlib import Path
import re
import struct
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Tuple

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import MCAP0_MAGIC as MCAP_MAGIC

from tiny_decoupling.bags.definitions import canonical_type_name
from tiny_decoupling.bags.layout import (
    bag_metadata, file_entry, load_yaml, METADATA_FILE, METADATA_RECORD_NAME,
    SERIALIZED_METADATA_KEY, topic_entry)
import yaml

# rosbag2 reads these after a record was cut short.
TRUNCATION_ERRORS = (McapError, EOFError, struct.error, ValueError, IndexError, OSError)

# (topic, type name, log time in ns, serialized data) of one message.
BagMessage = Tuple[str, str, int, bytes]


def _split_order(path: Path) -> Tuple[int, str]:
    """Sort key of a bag's files in split order (``_0``, ``_1``, ... ``_10``), then by name."""
    match = re.search(r'_(\d+)$', path.stem)
    return (int(match.group(1)) if match else -1, path.name)


def load_metadata_yaml(path: Path) -> Dict[str, Any]:
    """Return the ``rosbag2_bagfile_information`` of a ``metadata.yaml``, or raise ValueError."""
    with open(path, encoding='utf-8') as stream:
        try:
            document = load_yaml(stream)
        except yaml.YAMLError as error:
            raise ValueError(f'{path} is not valid YAML: {error}'.splitlines()[0]) from None
    information = (document.get('rosbag2_bagfile_information')
                   if isinstance(document, Mapping) else None)
    if not isinstance(information, Mapping):
        raise ValueError(f'{path} is not a rosbag2 metadata file')
    return information


def listed_files(directory: Path) -> List[Path]:
    """List the files ``metadata.yaml`` names (none without a readable one), in its order."""
    try:
        info = load_metadata_yaml(directory / METADATA_FILE)
    except (OSError, ValueError):
        return []
    names = info.get('relative_file_paths')
    if not isinstance(names, list):
        return []
    return [directory / name for name in names if isinstance(name, str) and name]


def mcap_files(bag) -> List[Path]:
    """
    List the ``.mcap`` files of a bag directory (or a bare ``.mcap`` path) in split order.

    The files are those ``metadata.yaml`` lists that are there and every ``*.mcap`` file of
    the directory: a metadata.yaml that leaves a file out, names it in another order or names
    one that is gone does not decide what is read.
    """
    path = Path(bag)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f'no bag at {path}')
    files = {}
    for candidate in listed_files(path) + list(path.glob('*.mcap')):
        if candidate.is_file():
            files.setdefault(candidate.resolve(), candidate)
    if not files:
        raise FileNotFoundError(f'no .mcap file in {path}')
    return sorted(files.values(), key=_split_order)


def found_mcap_files(directory: Path) -> List[Path]:
    """List the ``*.mcap`` files in a directory in split order (``_0``, ``_1``, ... ``_10``)."""
    found = sorted((f for f in directory.glob('*.mcap') if f.is_file()), key=_split_order)
    if not found:
        raise FileNotFoundError(f'no .mcap file in {directory}')
    return found


def starts_as_mcap(path: Path) -> bool:
    """
    Tell whether a file starts with the MCAP magic, or with a part of it.

    A file cut within its magic (empty: a writer killed as it opened it) holds nothing, and
    is no other format's either.
    """
    with open(path, 'rb') as stream:
        start = stream.read(len(MCAP_MAGIC))
    return start == MCAP_MAGIC[:len(start)]


def check_mcap_bag(directory) -> None:
    """
    Raise ValueError unless the bag ``directory`` is of MCAP files: what this package reads.

    A bag of another storage (sqlite3) says so in its metadata.yaml; a ``.mcap`` file that
    is no MCAP file is named. A directory without ``.mcap`` files raises FileNotFoundError;
    no directory at all is left for the reading to say.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return
    try:
        information = load_yaml((directory / METADATA_FILE).read_text())
        storage = information['rosbag2_bagfile_information']['storage_identifier']
    except Exception:  # no metadata.yaml, or not one that says: the files tell
        storage = None
    if storage not in (None, 'mcap'):
        raise ValueError(f'{directory} is a {storage} bag: only MCAP bags are read (ros2 bag '
                         'convert writes an MCAP copy)')
    for path in found_mcap_files(directory):
        if not starts_as_mcap(path):
            raise ValueError(f'{path} is not an MCAP file (it does not start with the MCAP '
                             'magic)')


def summary_of(stream) -> Tuple[Optional[SeekingReader], Optional[Any]]:
    """Return (reader, summary) of a complete MCAP file, or (None, None) for one cut short."""
    try:
        stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None, None
        stream.seek(0)
        reader = SeekingReader(stream)
        return reader, reader.get_summary()
    except TRUNCATION_ERRORS:
        return None, None


def _top_level_records(stream) -> Iterator[Any]:
    """Yield the top-level records of an MCAP stream, stopping quietly where it is cut short."""
    stream.seek(0)
    try:
        yield from StreamReader(stream, emit_chunks=True).records
    except TRUNCATION_ERRORS:
        return


def walk_records(stream) -> Iterator[Tuple[Any, List[Any]]]:
    """
    Walk an MCAP stream from its start up to where it is cut short.

    Yields
    ------
    record : mcap record
        Each top-level record (a chunk, a message outside a chunk, a schema, ...).
    contents : list
        The records a chunk holds, in order; ``[record]`` for any other record. The walk ends
        before the first chunk that cannot be unpacked.

    """
    for record in _top_level_records(stream):
        if isinstance(record, Chunk):
            try:
                contents = breakup_chunk(record)
            except TRUNCATION_ERRORS:
                return
        else:
            contents = [record]
        yield record, contents


def _type_name(schema: Optional[Schema]) -> str:
    return canonical_type_name(schema.name) if schema is not None else ''


def _iter_indexed(reader, topics) -> Iterator[BagMessage]:
    for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        yield channel.topic, _type_name(schema), message.log_time, bytes(message.data)


def _iter_stream(stream, topics) -> Iterator[BagMessage]:
    """
    Read a file without its summary (a writer killed or still writing), in log-time order.

    Every complete chunk is read. A first pass collects the time range of each chunk (and of
    each message outside a chunk); the second releases a buffered message once no later
    chunk can hold an earlier one, so memory stays bounded by the overlap of the chunks.
    """
    starts = [record.message_start_time if isinstance(record, Chunk) else record.log_time
              for record in _top_level_records(stream) if isinstance(record, (Chunk, Message))]
    # Earliest log time of any unit from index i on.
    earliest = list(itertools.accumulate(reversed(starts), min))[::-1]
    schemas: Dict[int, Schema] = {}
    channels: Dict[int, Channel] = {}
    pending: List[Tuple[int, int, str, str, bytes]] = []
    order = itertools.count()
    unit = 0
    for record, contents in walk_records(stream):
        if isinstance(record, (Chunk, Message)):
            if unit >= len(starts):
                break  # the file grew since the first pass
            while pending and pending[0][0] < earliest[unit]:
                log_time, _, topic, type_name, data = heapq.heappop(pending)
                yield topic, type_name, log_time, data
            unit += 1
        for item in contents:
            if isinstance(item, Schema):
                schemas[item.id] = item
            elif isinstance(item, Channel):
                channels[item.id] = item
            elif isinstance(item, Message):
                channel = channels.get(item.channel_id)
                if channel is not None and (topics is None or channel.topic in topics):
                    heapq.heappush(pending, (
                        item.log_time, next(order), channel.topic,
                        _type_name(schemas.get(channel.schema_id)), bytes(item.data)))
    while pending:
        log_time, _, topic, type_name, data = heapq.heappop(pending)
        yield topic, type_name, log_time, data


def _iter_file(path: Path, topics) -> Iterator[BagMessage]:
    with open(path, 'rb') as stream:
        reader, summary = summary_of(stream)
        if summary is not None and summary.chunk_indexes:
            yield from _iter_indexed(reader, topics)
        else:
            yield from _iter_stream(stream, topics)


def read_messages(bag_dir, topics: Optional[Iterable[str]] = None) -> Iterator[BagMessage]:
    """
    Yield ``(topic, type_name, log_time_ns, data)`` of a bag in log-time order.

    ``bag_dir`` is any rosbag2 MCAP bag directory or a bare ``.mcap`` file; only ``topics``
    are read unless it is None. A file without its summary (the writer was killed, or is
    still writing) is read up to its last complete chunk.
    """
    wanted = None if topics is None else set(topics)
    files = mcap_files(bag_dir)
    if len(files) == 1:
        yield from _iter_file(files[0], wanted)
        return
    streams = [_iter_file(f, wanted) for f in files]
    yield from heapq.merge(*streams, key=lambda item: item[2])


@dataclass
class FileScan:
    """What one ``.mcap`` file holds: its channels and schemas, counts, times and metadata."""

    channels: Dict[int, Channel] = field(default_factory=dict)
    schemas: Dict[int, Schema] = field(default_factory=dict)
    # Messages per channel id.
    counts: Dict[int, int] = field(default_factory=dict)
    # Log times (ns) of the first and last message; None without any.
    first: Optional[int] = None
    last: Optional[int] = None
    # The YAML of its last ``rosbag2`` metadata record.
    serialized: Optional[str] = None

    def add(self, record: Any) -> None:
        """Count a record read through the file."""
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            self.counts[record.channel_id] = self.counts.get(record.channel_id, 0) + 1
            time = record.log_time
            self.first = time if self.first is None else min(self.first, time)
            self.last = time if self.last is None else max(self.last, time)
        elif isinstance(record, Metadata) and record.name == METADATA_RECORD_NAME:
            self.serialized = record.metadata.get(SERIALIZED_METADATA_KEY, self.serialized)


def scan_file(path: Path) -> FileScan:
    """Count the messages of one file per channel, from its summary or by reading it through."""
    scan = FileScan()
    with open(path, 'rb') as stream:
        reader, summary = summary_of(stream)
        if summary is None or summary.statistics is None:
            for _, contents in walk_records(stream):
                for record in contents:
                    scan.add(record)
            return scan
        scan.channels.update(summary.channels)
        scan.schemas.update(summary.schemas)
        scan.counts.update(summary.statistics.channel_message_counts)
        if summary.statistics.message_count:
            scan.first = summary.statistics.message_start_time
            scan.last = summary.statistics.message_end_time
        try:
            for record in reader.iter_metadata():
                scan.add(record)
        except TRUNCATION_ERRORS:
            pass
    return scan


def _channel_entry(channel: Channel, schema: Optional[Schema]) -> Dict[str, Any]:
    """Return the ``topics_with_message_count`` entry of a channel, with no message counted."""
    try:
        profiles = load_yaml(channel.metadata.get('offered_qos_profiles', ''))
    except yaml.YAMLError:
        profiles = None
    return topic_entry(
        channel.topic, _type_name(schema), channel.message_encoding,
        profiles if isinstance(profiles, list) else [],
        channel.metadata.get('topic_type_hash', ''), 0)


def reconstruct_metadata(bag, files: List[Path]) -> Dict[str, Any]:
    """Build ``metadata.yaml`` content from the ``.mcap`` files, like ``ros2 bag reindex``."""
    directory = Path(bag) if Path(bag).is_dir() else Path(bag).parent
    topics: Dict[str, Dict[str, Any]] = {}
    entries = []
    # What only the bag's own record knows (rosbag2#1699: ros2 bag reindex loses these).
    ros_distro = ''
    custom_data = None
    for path in files:
        scan = scan_file(path)
        try:
            recorded = load_yaml(scan.serialized or '') or {}
        except yaml.YAMLError:
            recorded = {}
        if isinstance(recorded, Mapping):
            ros_distro = recorded.get('ros_distro') or ros_distro
            custom_data = recorded.get('custom_data') or custom_data
        for channel_id, channel in scan.channels.items():
            entry = topics.get(channel.topic)
            if entry is None:
                entry = _channel_entry(channel, scan.schemas.get(channel.schema_id))
                topics[channel.topic] = entry
            entry['message_count'] += scan.counts.get(channel_id, 0)
        entries.append(file_entry(path.relative_to(directory).as_posix(), scan.first, scan.last,
                                  sum(scan.counts.values())))
    return bag_metadata(entries, list(topics.values()), custom_data, ros_distro)


def _canonical_topic(entry: Any) -> Any:
    """Return a ``topics_with_message_count`` entry with its type named as rosbag2 reads it."""
    if not isinstance(entry, Mapping) or not isinstance(entry.get('topic_metadata'), Mapping):
        return entry
    info = dict(entry['topic_metadata'])
    if isinstance(info.get('type'), str):
        info['type'] = canonical_type_name(info['type'])
    return dict(entry, topic_metadata=info)


def read_metadata(bag_dir) -> Dict[str, Any]:
    """
    Return a bag's metadata: the ``rosbag2_bagfile_information`` mapping of ``metadata.yaml``.

    Without ``metadata.yaml`` (a recorder killed before closing), or for a bare ``.mcap``
    file, the same mapping is rebuilt from the MCAP files, as ``ros2 bag reindex`` would.
    Type names are read as rosbag2 reads them (``pkg/Type`` is ``pkg/msg/Type``). What
    metadata.yaml says is returned as it says it;
    :func:`tiny_decoupling.bags.consistency.checked_metadata` tells it from what the files
    hold.
    """
    path = Path(bag_dir)
    if not (path.is_dir() and (path / METADATA_FILE).is_file()):
        return reconstruct_metadata(path, mcap_files(path))
    information = dict(load_metadata_yaml(path / METADATA_FILE))
    topics = information.get('topics_with_message_count')
    if isinstance(topics, list):
        information['topics_with_message_count'] = [_canonical_topic(t) for t in topics]
    return information
