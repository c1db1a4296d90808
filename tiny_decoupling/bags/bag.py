"""
rosbag2-compatible MCAP bags, written and read without rosbag2.

A bag is a directory holding ``metadata.yaml`` and ``<name>_0.mcap`` (``<name>`` is the
directory's own name), laid out as rosbag2 on Jazzy writes them:

- MCAP profile ``ros2``; one schema per message type with encoding ``ros2msg``, the ``.msg``
  text followed by the text of every nested type, each once, under a line of 80 ``=`` and a
  ``MSG: pkg/Type`` line (rosbag2_cpp ``LocalMessageDefinitionSource``); message encoding
  ``cdr``, the serialized bytes exactly as received.
- Channel metadata ``offered_qos_profiles`` (the publishers' QoS profiles as a YAML sequence
  in a string) and ``topic_type_hash`` (``RIHS01_...``).
- A Metadata record named ``rosbag2`` whose ``serialized_metadata`` holds the bag metadata as
  YAML, written when a file is opened and again when it is closed, so a lone ``.mcap`` file
  describes itself.
- ``metadata.yaml`` in the version 9 layout: QoS profiles as a YAML sequence with policy
  names (``keep_last``, ``reliable``, ...), ``type_description_hash`` per topic, ``files``,
  ``custom_data`` and ``ros_distro``.
- Splitting as rosbag2_cpp's ``SequentialWriter``: before a message is written, the current
  file is closed and ``<name>_<n+1>.mcap`` opened if the file has reached ``max_bagfile_size``
  bytes or the message is more than ``max_bagfile_duration`` after the file's first message.
  Every file registers every topic; ``metadata.yaml`` lists each file with its start,
  duration and message count.

A writer killed before :meth:`BagWriter.close` leaves its last file without a summary and the
bag without ``metadata.yaml``. :func:`read_messages` and :func:`read_metadata` read such a bag
up to its last complete chunk; :func:`reindex` repairs it for every other reader. A writer
whose write fails (a full disk) ends its files where they are on disk, without summary, and
writes ``metadata.yaml`` (:class:`BagWriteError`).

This module imports no ROS package, so plotting and analysis tools can use it on a machine
without ROS. The message definitions and type hashes come from the ``.msg`` and ``.json``
files the message packages install under ``<prefix>/share/<package>/msg/``.
"""

import errno
import functools
import heapq
import itertools
import os
from pathlib import Path
import re
import struct
import sys
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema)
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import CompressionType, MCAP0_MAGIC as MCAP_MAGIC, Writer
import yaml

__all__ = [
    'BagWriteError',
    'BagWriter',
    'checked_metadata',
    'message_definition',
    'read_messages',
    'read_metadata',
    'reindex',
    'type_hash',
]

# Version of the metadata.yaml layout written (rosbag2 Jazzy writes 9).
METADATA_VERSION = 9
METADATA_FILE = 'metadata.yaml'
STORAGE_IDENTIFIER = 'mcap'
SERIALIZATION_FORMAT = 'cdr'
PROFILE = 'ros2'
# Name and key of the MCAP Metadata record in which rosbag2 keeps the bag metadata.
METADATA_RECORD_NAME = 'rosbag2'
SERIALIZED_METADATA_KEY = 'serialized_metadata'
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_ROS_DISTRO = 'jazzy'
# rosbag2's MCAP storage refuses smaller split sizes (get_minimum_split_file_size).
MINIMUM_SPLIT_SIZE = 1024
# Bytes of an MCAP Message record besides its data: opcode, length, channel id, sequence and
# the two times.
MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
# Suffix of a file being rewritten by reindex(); not matched by the '*.mcap' of a bag.
RECOVERING_SUFFIX = '.partial'
# Bytes of the disk a bag holds while it is written, at least, so that a bag whose disk fills
# up can still be ended with its metadata (more when the metadata is larger), and the file
# that holds them.
RESERVE_SIZE = 64 * 1024
RESERVE_FILE = '.reserve'
# Bytes of a metadata.yaml with no topic and one file at most, of each further file's entries
# in it (its path twice, its times and count at their largest), and that largest count.
_METADATA_FILE_SIZE = 2048
_METADATA_FILE_ENTRY_SIZE = 256
_LARGEST_COUNT = 2 ** 64 - 1

_DELIMITER = '=' * 80 + '\n'
# Field types in .msg text ('foo_msgs/Bar' in 'foo_msgs/Bar[] bar'), as rosbag2 parses them.
_MSG_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
# Included types in .idl text ('foo_msgs/msg/Bar' in '#include "foo_msgs/msg/Bar.idl"').
_IDL_INCLUDE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_ROS_NAME = '[a-zA-Z][a-zA-Z0-9_]*'
_TYPE_NAME = re.compile(f'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')
# rosbag2's list, plus wstring: rosbag2 would look for a message named 'wstring' and fail.
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'})
_MAX_DEFINITION_DEPTH = 50

# QoS policy values (rmw enums) and the names rosbag2 writes for them since version 9.
_HISTORY = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
_RELIABILITY = {
    0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown', 4: 'best_available'}
_DURABILITY = {
    0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown', 4: 'best_available'}
_LIVELINESS = {
    0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
    5: 'best_available'}
_POLICIES = {
    'history': _HISTORY,
    'reliability': _RELIABILITY,
    'durability': _DURABILITY,
    'liveliness': _LIVELINESS,
}
_DURATIONS = ('deadline', 'lifespan', 'liveliness_lease_duration')
# rmw_qos_profile_default, used for keys a plain dict leaves out.
_DEFAULT_QOS = {
    'history': 'keep_last',
    'depth': 10,
    'reliability': 'reliable',
    'durability': 'volatile',
    'deadline': {'sec': 0, 'nsec': 0},
    'lifespan': {'sec': 0, 'nsec': 0},
    'liveliness': 'system_default',
    'liveliness_lease_duration': {'sec': 0, 'nsec': 0},
    'avoid_ros_namespace_conventions': False,
}
_NANOSECONDS_PER_SECOND = 1_000_000_000
# rosbag2 reads these after a record was cut short.
_TRUNCATION_ERRORS = (McapError, EOFError, struct.error, ValueError, IndexError, OSError)


# ----------------------------------------------------------------------------------------------
# Message definitions and type hashes

def _prefixes() -> List[Path]:
    """
    List the install prefixes to search, AMENT_PREFIX_PATH first, then sys.prefix.
    """
    entries = [e for e in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if e]
    entries.append(sys.prefix)
    prefixes = []
    for entry in entries:
        path = Path(entry)
        if path not in prefixes:
            prefixes.append(path)
    return prefixes


def _interface_file(package: str, namespace: str, name: str, extension: str) -> Optional[Path]:
    """
    Find ``<prefix>/share/<package>/<namespace>/<name><extension>`` in the first prefix with it.
    """
    for prefix in _prefixes():
        path = prefix / 'share' / package / namespace / f'{name}{extension}'
        if path.is_file():
            return path
    return None


def _split_type_name(type_name: str) -> Tuple[str, str, str]:
    """
    Split 'pkg/msg/Type' or 'pkg/Type' into (package, namespace, name).
    """
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ValueError(f'not a ROS interface type name: {type_name!r}')
    package, namespace, name = match.groups()
    return package, namespace or 'msg', name


@functools.lru_cache(maxsize=None)
def _interface_text(type_name: str, extension: str) -> Tuple[str, str]:
    """
    Return (text, package) of the installed interface file of ``type_name``.
    """
    package, namespace, name = _split_type_name(type_name)
    path = _interface_file(package, namespace, name, extension)
    if path is None:
        raise LookupError(
            f'no {extension} file for {type_name} in any of '
            f'{", ".join(str(p / "share") for p in _prefixes())}')
    return path.read_text(encoding='utf-8'), package


def _dependencies(text: str, package: str, extension: str) -> List[str]:
    """
    List the types a definition refers to, sorted as rosbag2's std::set sorts them.
    """
    if extension == '.idl':
        return sorted(set(_IDL_INCLUDE.findall(text)))
    found = set()
    for field_type in _MSG_FIELD_TYPE.findall(text):
        if field_type in _PRIMITIVE_TYPES:
            continue
        found.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(found)


def _full_text(type_name: str, extension: str) -> str:
    """
    Concatenate a definition with the definitions it depends on, depth first, each once.
    """
    label = 'IDL: ' if extension == '.idl' else 'MSG: '
    seen = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f'definition of {type_name} nests too deep')
        text, package = _interface_text(name, extension)
        parts = [text]
        for dependency in _dependencies(text, package, extension):
            if dependency in seen:
                continue
            seen.add(dependency)
            parts.append(f'\n{_DELIMITER}{label}{dependency}\n')
            parts.append(append(dependency, depth - 1))
        return ''.join(parts)

    result = append(type_name, _MAX_DEFINITION_DEPTH)
    if extension == '.idl':
        result = f'{_DELIMITER}{label}{type_name}\n{result}'
    return result


@functools.lru_cache(maxsize=None)
def schema_for(type_name: str) -> Tuple[str, str]:
    """
    Return (schema encoding, schema text) for a type, as rosbag2 stores it.

    The ``.msg`` definition (encoding ``ros2msg``) when installed, else the ``.idl`` one
    (``ros2idl``), else ``('unknown', '')`` like rosbag2 when it finds neither.
    """
    try:
        return 'ros2msg', _full_text(type_name, '.msg')
    except LookupError:
        pass
    try:
        return 'ros2idl', _full_text(type_name, '.idl')
    except LookupError:
        return 'unknown', ''


def message_definition(type_name: str) -> str:
    """
    Return the ``ros2msg`` schema text of a message type with all its nested types.

    Parameters
    ----------
    type_name : str
        For example ``'nav_msgs/msg/Odometry'``.

    Raises
    ------
    LookupError
        If the ``.msg`` file of the type or of one of its dependencies is not installed.

    """
    return _full_text(type_name, '.msg')


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """
    Return the RIHS01 type description hash of an interface type from its installed JSON.

    Raises
    ------
    LookupError
        If the type description JSON is not installed or does not list the type.

    """
    import json

    package, namespace, name = _split_type_name(type_name)
    path = _interface_file(package, namespace, name, '.json')
    if path is None:
        raise LookupError(f'no type description JSON for {type_name}')
    full_name = f'{package}/{namespace}/{name}'
    for entry in json.loads(path.read_text(encoding='utf-8')).get('type_hashes', []):
        if entry.get('type_name') == full_name:
            return entry['hash_string']
    raise LookupError(f'{path} holds no hash for {full_name}')


# ----------------------------------------------------------------------------------------------
# QoS profiles

def _policy_name(key: str, value: Any) -> str:
    """
    Turn a policy value (rmw integer, enum or name) into the name rosbag2 writes.
    """
    names = _POLICIES[key]
    if isinstance(value, str):
        name = value.strip().lower()
        if name not in names.values():
            raise ValueError(f'unknown {key} policy {value!r}')
        return name
    number = int(getattr(value, 'value', value))
    if number not in names:
        raise ValueError(f'unknown {key} policy {value!r}')
    return names[number]


def _duration(key: str, value: Any) -> Dict[str, int]:
    """
    Turn a duration (dict, nanoseconds or rclpy Duration) into rosbag2's {sec, nsec}.
    """
    if isinstance(value, Mapping):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    nanoseconds = int(getattr(value, 'nanoseconds', value))
    if nanoseconds < 0:
        raise ValueError(f'negative {key} duration {value!r}')
    return {
        'sec': nanoseconds // _NANOSECONDS_PER_SECOND,
        'nsec': nanoseconds % _NANOSECONDS_PER_SECOND,
    }


def qos_profile_to_dict(profile: Any) -> Dict[str, Any]:
    """
    Serialise one QoS profile the way rosbag2 (metadata version 9) does.

    ``profile`` is a plain dict (missing keys default to ``rmw_qos_profile_default``) or an
    object with the attributes of ``rclpy.qos.QoSProfile``.
    """
    result = {}
    for key, default in _DEFAULT_QOS.items():
        if isinstance(profile, Mapping):
            value = profile.get(key, default)
        else:
            value = getattr(profile, key, default)
        if value is None:
            value = default
        if key in _POLICIES:
            result[key] = _policy_name(key, value)
        elif key in _DURATIONS:
            result[key] = _duration(key, value)
        elif key == 'depth':
            result[key] = int(value)
        else:
            result[key] = bool(value)
    return result


def serialize_qos_profiles(profiles: Iterable[Any]) -> str:
    """
    Serialise QoS profiles to the YAML string rosbag2 puts into channel metadata.
    """
    dumped = [qos_profile_to_dict(p) for p in profiles]
    if not dumped:
        return '[]'
    return yaml.safe_dump(dumped, default_flow_style=False, sort_keys=False).rstrip('\n')


# ----------------------------------------------------------------------------------------------
# Writing

class _Topic:
    """
    A topic registered in a bag, with its rosbag2 topic metadata.
    """

    def __init__(self, name: str, type_name: str, profiles: List[Dict[str, Any]], hash_: str):
        self.name = name
        self.type_name = type_name
        self.offered_qos_profiles = profiles
        self.type_description_hash = hash_
        self.message_count = 0

    def metadata(self, message_count: int) -> Dict[str, Any]:
        return {
            'topic_metadata': {
                'name': self.name,
                'type': self.type_name,
                'serialization_format': SERIALIZATION_FORMAT,
                'offered_qos_profiles': self.offered_qos_profiles,
                'type_description_hash': self.type_description_hash,
            },
            'message_count': message_count,
        }


class BagWriteError(OSError):
    """
    A bag could not be written: disk full, I/O error, read-only file system, no permission.

    ``path`` is the file or directory that could not be written; ``str()`` is one line,
    ``cannot write PATH: [Errno N] reason``, followed by what became of the bag.
    """

    def __init__(self, path, error: OSError, outcome: str = ''):
        super().__init__(error.errno, error.strerror or str(error), str(path))
        self.path = Path(path)
        self.outcome = outcome

    def __str__(self) -> str:
        reason = self.strerror if self.errno is None else f'[Errno {self.errno}] {self.strerror}'
        line = f'cannot write {self.path}: {reason}'
        return f'{line}; {self.outcome}' if self.outcome else line


def _write_replacing(path: Path, text: str) -> None:
    """
    Write a text file through a temporary one renamed over it: never half a file at ``path``.

    Raises
    ------
    BagWriteError
        If it cannot be written; the temporary file is gone then, ``path`` as it was.

    """
    partial = path.with_name(f'.{path.name}.partial')
    try:
        partial.write_text(text, encoding='utf-8')
        partial.replace(path)
    except OSError as error:
        _remove_quietly(partial)
        raise BagWriteError(path, error) from None


def _remove_quietly(path: Path) -> None:
    """
    Remove a file if it is there and can be removed (a read-only file system refuses).
    """
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


class _FlushingStream:
    """
    A write-only file that hands every write to the OS at once, and can be cut back.

    The MCAP writer writes whole records (a chunk with its message indexes at a time), so a
    writer killed at any moment leaves every finished chunk on disk. A write that fails (disk
    full, I/O error) raises :class:`BagWriteError`; part of it may be in the file then, and
    :meth:`cut` drops it.
    """

    def __init__(self, path: Path):
        self.path = path
        try:
            # Unbuffered: a buffer would keep the bytes of a failed write and fail again at
            # close.
            self._file = open(path, 'xb', buffering=0)
        except OSError as error:
            raise BagWriteError(path, error) from None
        self._position = 0

    def write(self, data) -> int:
        view = memoryview(data).cast('B')
        written = 0
        try:
            while written < len(view):
                written += self._file.write(view[written:])
        except OSError as error:
            raise BagWriteError(self.path, error) from None
        self._position += written
        return written

    def tell(self) -> int:
        return self._position

    def cut(self, position: int) -> None:
        """
        Drop everything after ``position`` and go on writing there.
        """
        try:
            self._file.truncate(position)
            self._file.seek(position)
        except OSError as error:
            raise BagWriteError(self.path, error) from None
        self._position = position

    def flush(self) -> None:
        pass  # every write went to the OS already

    def close(self) -> None:
        self._file.close()


class _BagFile:
    """
    One ``.mcap`` file of a bag and what rosbag2 records about it.

    Besides the counts of every message handed to the MCAP writer, it keeps those of the
    messages on disk (the last chunk written and the file size then), which is what the file
    holds when a write fails and the chunk in progress is lost.
    """

    def __init__(self, path: Path, compression: Optional[str], chunk_size: int):
        self.path = path
        self.stream = _FlushingStream(path)
        try:
            self.writer = Writer(
                self.stream,
                chunk_size=chunk_size,
                compression=(
                    CompressionType.ZSTD if compression == 'zstd' else CompressionType.NONE))
            self.writer.start(profile=PROFILE, library=_library())
        except BaseException:
            self.stream.close()
            _remove_quietly(path)  # a file without its header would make the bag unreadable
            raise
        self.closed = False
        self.schema_ids: Dict[str, int] = {}
        self.channel_ids: Dict[str, int] = {}
        self.message_counts: Dict[str, int] = {}
        self.message_count = 0
        self.first_time: Optional[int] = None
        self.last_time: Optional[int] = None
        # Bytes of the messages in the chunk in progress (uncompressed), not on disk yet.
        self._pending = 0
        self._commit()

    def _commit(self) -> None:
        """
        Note that everything handed to the writer so far is on disk.
        """
        self._committed = (
            self.stream.tell(), dict(self.message_counts), self.message_count,
            self.first_time, self.last_time)

    @property
    def size(self) -> int:
        """
        Bytes of the file: those written, plus the chunk in progress at its uncompressed size.
        """
        return self.stream.tell() + self._pending

    def add_topic(self, topic: _Topic) -> None:
        schema_id = self.schema_ids.get(topic.type_name)
        if schema_id is None:
            encoding, text = schema_for(topic.type_name)
            schema_id = self.writer.register_schema(
                name=topic.type_name, encoding=encoding, data=text.encode('utf-8'))
            self.schema_ids[topic.type_name] = schema_id
        self.channel_ids[topic.name] = self.writer.register_channel(
            topic=topic.name,
            message_encoding=SERIALIZATION_FORMAT,
            schema_id=schema_id,
            metadata={
                'offered_qos_profiles': serialize_qos_profiles(topic.offered_qos_profiles),
                'topic_type_hash': topic.type_description_hash,
            })
        self.message_counts.setdefault(topic.name, 0)

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int,
              sequence: int) -> None:
        written = self.stream.tell()
        self.writer.add_message(
            channel_id=self.channel_ids[topic], log_time=log_time, data=data,
            publish_time=publish_time, sequence=sequence)
        self.message_counts[topic] += 1
        self.message_count += 1
        if self.first_time is None or log_time < self.first_time:
            self.first_time = log_time
        if self.last_time is None or log_time > self.last_time:
            self.last_time = log_time
        if self.stream.tell() != written:
            self._pending = 0  # the chunk, with this message, went to disk
            self._commit()
        else:
            self._pending += len(data) + MESSAGE_RECORD_OVERHEAD

    def information(self, directory: Path) -> Dict[str, Any]:
        start = self.first_time if self.first_time is not None else 0
        end = self.last_time if self.last_time is not None else start
        return {
            'path': self.path.relative_to(directory).as_posix(),
            'starting_time': {'nanoseconds_since_epoch': start},
            'duration': {'nanoseconds': end - start},
            'message_count': self.message_count,
        }

    def add_metadata_record(self, metadata: Dict[str, Any]) -> None:
        self.writer.add_metadata(METADATA_RECORD_NAME, {
            SERIALIZED_METADATA_KEY: _dump_yaml(metadata),
        })

    def flush(self) -> None:
        self.writer.flush()
        self._pending = 0
        self._commit()

    def close(self, metadata: Dict[str, Any]) -> None:
        """
        End the file with its last metadata record and its summary.
        """
        self.flush()  # a summary that does not fit then costs no message
        self.add_metadata_record(metadata)
        self.writer.finish()
        self.closed = True
        self.stream.close()

    def forget_unwritten(self) -> None:
        """
        Go back to what is on disk: the messages of the chunk in progress are lost.
        """
        (_, self.message_counts, self.message_count, self.first_time,
         self.last_time) = self._committed
        self.message_counts = dict(self.message_counts)

    def end_where_written(self, metadata: Dict[str, Any]) -> bool:
        """
        End a file whose write failed after its last chunk on disk; tell whether that worked.

        What a failed write left of itself is cut off. Then come, as far as there is room, a
        ``rosbag2`` metadata record, the data end and a footer without summary (a valid MCAP
        file that readers read through); with no room even for the footer, the file stays cut
        short at its last chunk, as a killed writer leaves it.
        """
        position = self._committed[0]
        metadata_record = RecordBuilder()
        Metadata(name=METADATA_RECORD_NAME,
                 metadata={SERIALIZED_METADATA_KEY: _dump_yaml(metadata)}).write(metadata_record)
        ending = RecordBuilder()
        DataEnd(data_section_crc=0).write(ending)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(ending)
        ending = ending.end() + MCAP_MAGIC
        ended = False
        try:
            for tail in (metadata_record.end() + ending, ending):
                try:
                    self.stream.cut(position)
                    self.stream.write(tail)
                except BagWriteError:
                    continue
                ended = True
                break
            if not ended:
                self.stream.cut(position)
        except BagWriteError:
            pass  # cannot even cut: the readers stop at the first record cut short
        finally:
            self.closed = True
            self.stream.close()
        return ended


def _library() -> str:
    """
    Name the software writing the file, for the MCAP header.
    """
    from mcap import __version__ as mcap_version

    return f'tiny_decoupling bag.py; mcap-python {mcap_version}'


# libyaml's dumper when PyYAML has it: a split bag writes its metadata into every file.
_SAFE_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)


def _dump_yaml(data: Any) -> str:
    return yaml.dump(
        data, Dumper=_SAFE_DUMPER, default_flow_style=False, sort_keys=False,
        allow_unicode=True)


class BagWriter:
    """
    Write a rosbag2 (Jazzy layout) MCAP bag directory.

    Use as a context manager or call :meth:`close`; only a closed bag has ``metadata.yaml``
    and the MCAP summary, but every finished chunk of an unclosed one can still be read back
    with :func:`read_messages`.

    A write that fails (disk full, I/O error) raises :class:`BagWriteError` and ends the bag
    then and there: the chunk in progress is lost, every file ends after its last chunk on
    disk, ``metadata.yaml`` says what they hold, and the writer is closed. While it writes, the
    bag keeps room for this ending in a file ``.reserve`` (:data:`RESERVE_SIZE` bytes, or
    more for a large metadata), given back first; a bag whose ``metadata.yaml`` could not be
    written even so is repaired by :func:`reindex`.

    Parameters
    ----------
    directory : str or Path
        The bag directory. It is created; an existing non-empty one is refused.
    compression : {None, 'zstd'}
        MCAP chunk compression (what rosbag2's ``zstd_fast``/``zstd_small`` storage presets
        do; ``compression_mode`` in ``metadata.yaml`` stays empty, as rosbag2 writes it then).
    chunk_size : int
        Bytes of messages per MCAP chunk. Small chunks bound what a killed writer loses;
        :meth:`flush` ends a chunk early.
    custom_data : dict of str to str, optional
        Free-form ``custom_data`` for ``metadata.yaml``.
    max_bagfile_size : int
        Split when the current file holds this many bytes (0: never), counting the chunk in
        progress at its uncompressed size. As rosbag2 with MCAP, at least 1024.
    max_bagfile_duration : float
        Split before a message logged more than this many seconds after the first message
        of the current file (0: never).

    Raises
    ------
    FileExistsError
        If ``directory`` is a non-empty directory or a file.
    BagWriteError
        If the directory or its first file cannot be created (a file on the way, a read-only
        file system, no permission, no room).

    """

    def __init__(
        self,
        directory,
        *,
        compression: Optional[str] = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        custom_data: Optional[Mapping[str, str]] = None,
        max_bagfile_size: int = 0,
        max_bagfile_duration: float = 0.0,
    ):
        if compression not in (None, 'zstd'):
            raise ValueError(f"compression must be None or 'zstd', not {compression!r}")
        if int(chunk_size) <= 0:
            raise ValueError(f'chunk_size must be positive, not {chunk_size!r}')
        if max_bagfile_size != 0 and not int(max_bagfile_size) >= MINIMUM_SPLIT_SIZE:
            raise ValueError(
                f'max_bagfile_size must be 0 (no splitting) or at least {MINIMUM_SPLIT_SIZE} '
                f'bytes, not {max_bagfile_size!r}')
        if not float(max_bagfile_duration) >= 0.0:
            raise ValueError(
                f'max_bagfile_duration must be 0 (no splitting) or a positive number of '
                f'seconds, not {max_bagfile_duration!r}')
        self.directory = Path(directory)
        if self.directory.exists():
            if not self.directory.is_dir():
                raise FileExistsError(f'cannot write a bag to {self.directory}: it is a file')
            if any(self.directory.iterdir()):
                raise FileExistsError(
                    f'refusing to overwrite {self.directory}: the directory is not empty')
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.max_bagfile_size = int(max_bagfile_size)
        self._max_duration_ns = int(round(float(max_bagfile_duration) * _NANOSECONDS_PER_SECOND))
        self.ros_distro = os.environ.get('ROS_DISTRO') or DEFAULT_ROS_DISTRO
        self._topics: Dict[str, _Topic] = {}
        self._files: List[_BagFile] = []
        self._closed = False
        self.failure: Optional[BagWriteError] = None
        self._reserve = self.directory / RESERVE_FILE
        self._reserved = 0
        # Bytes of metadata.yaml at most, kept up as topics and files are added: dumping the
        # whole metadata for each would cost time growing with the topics.
        self._metadata_size = _METADATA_FILE_SIZE
        created = not self.directory.exists()
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._hold_reserve()
            self._open_file()
        except OSError as error:
            for bag_file in self._files:
                bag_file.stream.close()
                _remove_quietly(bag_file.path)
            _remove_quietly(self._reserve)
            if created:
                try:
                    self.directory.rmdir()
                except OSError:
                    pass
            if isinstance(error, BagWriteError):
                raise
            raise BagWriteError(self.directory, error) from None

    def _hold_reserve(self) -> None:
        """
        Hold room on the disk for the ending of a bag whose disk fills up.

        The ending is the metadata twice (the file's last record and metadata.yaml): the
        reserve is twice what metadata.yaml would take with every count at its largest, and
        at least RESERVE_SIZE bytes.
        """
        size = max(RESERVE_SIZE, 2 * self._metadata_size + 4096)
        if size <= self._reserved:
            return
        with open(self._reserve, 'ab') as reserve:
            try:
                # Blocks taken for real, where zeros written might be kept as a hole.
                os.posix_fallocate(reserve.fileno(), 0, size)
            except AttributeError:
                reserve.write(bytes(size - self._reserved))  # not on this OS
            except OSError as error:
                if error.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                    raise
                reserve.write(bytes(size - self._reserved))
        self._reserved = size

    def _grow_reserve(self) -> None:
        """
        Hold room for the larger metadata of more topics or files, if the disk has it.
        """
        try:
            self._hold_reserve()
        except OSError:
            pass  # a disk this full fails the next write, and that ends the bag

    # The topics live in the bag: each file registers all of them and counts its own messages.
    def _open_file(self) -> None:
        index = len(self._files)
        path = self.directory / f'{self.directory.name}_{index}.mcap'
        bag_file = _BagFile(path, self.compression, self.chunk_size)
        self._files.append(bag_file)
        for topic in self._topics.values():
            bag_file.add_topic(topic)
        bag_file.add_metadata_record(self._metadata())

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def topics(self) -> Dict[str, str]:
        """
        Map each registered topic to its type.
        """
        return {name: topic.type_name for name, topic in self._topics.items()}

    @property
    def message_counts(self) -> Dict[str, int]:
        """
        Count the messages written on each topic.
        """
        return {name: topic.message_count for name, topic in self._topics.items()}

    @property
    def paths(self) -> List[Path]:
        """
        List the bag's ``.mcap`` files.
        """
        return [f.path for f in self._files]

    def add_topic(
        self,
        name: str,
        type_name: str,
        offered_qos_profiles: Sequence[Any] = (),
        *,
        type_description_hash: Optional[str] = None,
    ) -> None:
        """
        Register a topic (a schema for its type, once, and a channel).

        ``offered_qos_profiles`` are the publishers' profiles, plain dicts or
        ``rclpy.qos.QoSProfile``-like objects. ``type_description_hash`` defaults to the
        installed RIHS01 hash of the type (empty if none is installed).
        """
        self._check_open()
        if name in self._topics:
            raise ValueError(f'topic {name} is already in the bag')
        _split_type_name(type_name)
        if type_description_hash is None:
            try:
                type_description_hash = type_hash(type_name)
            except LookupError:
                type_description_hash = ''
        topic = _Topic(
            name, type_name, [qos_profile_to_dict(p) for p in offered_qos_profiles],
            str(type_description_hash))
        self._topics[name] = topic
        try:
            self._files[-1].add_topic(topic)
        except BagWriteError as error:
            raise self._fail(error) from None
        # As nested in metadata.yaml, with the largest count there can be.
        entry = {'information': {'topics': [topic.metadata(_LARGEST_COUNT)]}}
        self._metadata_size += len(_dump_yaml(entry).encode('utf-8'))
        self._grow_reserve()

    def write(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: Optional[int] = None,
        *,
        sequence: int = 0,
    ) -> None:
        """
        Write one serialized (CDR) message.

        ``log_time_ns`` is the receive time (rosbag2's ``recv_timestamp``), ``publish_time_ns``
        the send time, defaulting to the log time; ``sequence`` is the MCAP message sequence,
        the publisher's counter (32 bits). The message goes to a new file first if the
        current one has reached ``max_bagfile_size`` or ``max_bagfile_duration``.
        """
        self._check_open()
        entry = self._topics.get(topic)
        if entry is None:
            raise KeyError(f'topic {topic} was not added to the bag')
        log_time = int(log_time_ns)
        publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
        if self._should_split(log_time):
            self.split()
        try:
            self._files[-1].write(topic, bytes(data), log_time, publish_time, int(sequence))
        except BagWriteError as error:
            raise self._fail(error) from None
        entry.message_count += 1

    def _should_split(self, log_time: int) -> bool:
        """
        Tell whether the next message goes to a new file (rosbag2's should_split_bagfile).
        """
        current = self._files[-1]
        if current.message_count == 0:
            return False
        if self.max_bagfile_size and current.size >= self.max_bagfile_size:
            return True
        return bool(self._max_duration_ns) and (
            log_time - current.first_time > self._max_duration_ns)

    def split(self) -> None:
        """
        Close the current file (its summary written) and go on in ``<name>_<n+1>.mcap``.
        """
        self._check_open()
        try:
            self._files[-1].close(self._metadata())
            self._open_file()
        except BagWriteError as error:
            raise self._fail(error) from None
        self._metadata_size += _METADATA_FILE_ENTRY_SIZE + len(self._files[-1].path.name)
        self._grow_reserve()

    def flush(self) -> None:
        """
        End the chunk in progress and hand it to the OS, so a killed writer keeps it.
        """
        self._check_open()
        try:
            self._files[-1].flush()
        except BagWriteError as error:
            raise self._fail(error) from None

    def close(self) -> None:
        """
        Finish the MCAP file and write ``metadata.yaml``. Does nothing on a closed bag.
        """
        if self._closed:
            return
        try:
            self._files[-1].close(self._metadata())
        except BagWriteError as error:
            raise self._fail(error) from None
        self._closed = True
        _remove_quietly(self._reserve)
        try:
            self._write_metadata_file()
        except BagWriteError as error:
            error.outcome = (
                f'the .mcap files are complete; write metadata.yaml with recorder --reindex '
                f'{self.directory}')
            self.failure = error
            raise

    def _write_metadata_file(self) -> None:
        _write_replacing(
            self.directory / METADATA_FILE,
            _dump_yaml({'rosbag2_bagfile_information': self._metadata()}))

    def _fail(self, error: BagWriteError) -> BagWriteError:
        """
        End the bag after a failed write: each file where it is on disk, then metadata.yaml.

        Returns ``error``, with what became of the bag, for the caller to raise.
        """
        self._closed = True
        self.failure = error
        _remove_quietly(self._reserve)  # room for the ending
        current = self._files[-1]
        ended = True
        if not current.closed:
            current.forget_unwritten()
            for topic in self._topics.values():
                topic.message_count = sum(f.message_counts.get(topic.name, 0)
                                          for f in self._files)
            ended = current.end_where_written(self._metadata())
        kept = sum(f.message_count for f in self._files)
        try:
            self._write_metadata_file()
        except BagWriteError:
            error.outcome = (
                f'{kept} messages kept in {self.directory}, metadata.yaml not written: repair '
                f'the bag with recorder --reindex {self.directory} once there is room')
        else:
            error.outcome = f'{kept} messages kept in {self.directory}, ' + (
                'metadata.yaml written' if ended
                else 'metadata.yaml written; complete its last file with recorder --reindex')
        return error

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f'the bag {self.directory} is closed')

    def _metadata(self) -> Dict[str, Any]:
        """
        Build the rosbag2 bag metadata (the body of ``metadata.yaml``).
        """
        starts = [f.first_time for f in self._files if f.first_time is not None]
        ends = [f.last_time for f in self._files if f.last_time is not None]
        start = min(starts) if starts else 0
        end = max(ends) if ends else start
        return {
            'version': METADATA_VERSION,
            'storage_identifier': STORAGE_IDENTIFIER,
            'duration': {'nanoseconds': end - start},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(f.message_count for f in self._files),
            'topics_with_message_count': [
                t.metadata(t.message_count) for t in self._topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f.path.name for f in self._files],
            'files': [f.information(self.directory) for f in self._files],
            'custom_data': dict(self.custom_data) or None,
            'ros_distro': self.ros_distro,
        }

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Reading

def _split_order(path: Path) -> Tuple[int, str]:
    """
    Sort key of a bag's files in split order (``_0``, ``_1``, ... ``_10``), then by name.
    """
    match = re.search(r'_(\d+)$', path.stem)
    return (int(match.group(1)) if match else -1, path.name)


def _listed_files(directory: Path) -> List[Path]:
    """
    List the files ``metadata.yaml`` names (none without a readable one), in its order.
    """
    try:
        info = _load_metadata_yaml(directory / METADATA_FILE)
    except (OSError, ValueError):
        return []
    names = info.get('relative_file_paths')
    if not isinstance(names, list):
        return []
    return [directory / name for name in names if isinstance(name, str) and name]


def _mcap_files(bag) -> List[Path]:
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
    for candidate in _listed_files(path) + list(path.glob('*.mcap')):
        if candidate.is_file():
            files.setdefault(candidate.resolve(), candidate)
    if not files:
        raise FileNotFoundError(f'no .mcap file in {path}')
    return sorted(files.values(), key=_split_order)


def _found_mcap_files(directory: Path) -> List[Path]:
    """
    List the ``*.mcap`` files in a directory in split order (``_0``, ``_1``, ... ``_10``).
    """
    found = sorted((f for f in directory.glob('*.mcap') if f.is_file()), key=_split_order)
    if not found:
        raise FileNotFoundError(f'no .mcap file in {directory}')
    return found


def _load_metadata_yaml(path: Path) -> Dict[str, Any]:
    with open(path, encoding='utf-8') as stream:
        try:
            document = yaml.safe_load(stream)
        except yaml.YAMLError as error:
            raise ValueError(f'{path} is not valid YAML: {error}'.splitlines()[0]) from None
    information = (document.get('rosbag2_bagfile_information')
                   if isinstance(document, Mapping) else None)
    if not isinstance(information, Mapping):
        raise ValueError(f'{path} is not a rosbag2 metadata file')
    return information


@functools.lru_cache(maxsize=None)
def _canonical_type_name(type_name: str) -> str:
    """
    Name a message type as rosbag2 reads it: ``pkg/Type`` (the old way) is ``pkg/msg/Type``.

    rosbag2_cpp's ``extract_type_identifier`` takes an empty middle module for ``msg``; every
    other name is returned as it is.
    """
    parts = type_name.split('/')
    if len(parts) == 2 and all(parts):
        return f'{parts[0]}/msg/{parts[1]}'
    return type_name


def _summary(stream) -> Tuple[Optional[SeekingReader], Optional[Any]]:
    """
    Return (reader, summary) of a complete MCAP file, or (None, None) for one cut short.
    """
    try:
        stream.seek(-len(MCAP_MAGIC), os.SEEK_END)
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None, None
        stream.seek(0)
        reader = SeekingReader(stream)
        return reader, reader.get_summary()
    except _TRUNCATION_ERRORS:
        return None, None


def _iter_indexed(reader, summary, topics) -> Iterator[Tuple[str, str, int, bytes]]:
    for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        type_name = _canonical_type_name(schema.name) if schema is not None else ''
        yield channel.topic, type_name, message.log_time, bytes(message.data)


def _records(stream) -> Iterator[Any]:
    """
    Yield the top-level records of an MCAP stream, stopping quietly where it is cut short.
    """
    stream.seek(0)
    try:
        for record in StreamReader(stream, emit_chunks=True).records:
            yield record
    except _TRUNCATION_ERRORS:
        return


def _iter_stream(stream, topics) -> Iterator[Tuple[str, str, int, bytes]]:
    """
    Read a file without its summary (a writer killed or still writing), in log-time order.

    Every complete chunk is read. A first pass collects the time range of each chunk (and of
    each message outside a chunk); the second releases a buffered message once no later
    chunk can hold an earlier one, so memory stays bounded by the overlap of the chunks.
    """
    starts = []
    for record in _records(stream):
        if isinstance(record, Chunk):
            starts.append(record.message_start_time)
        elif isinstance(record, Message):
            starts.append(record.log_time)
    # Earliest log time of any unit from index i on.
    earliest = list(itertools.accumulate(reversed(starts), min))[::-1]
    schemas: Dict[int, Schema] = {}
    channels: Dict[int, Channel] = {}
    pending: List[Tuple[int, int, str, str, bytes]] = []
    order = itertools.count()
    unit = 0

    def take(records) -> None:
        for record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (topics is not None and channel.topic not in topics):
                    continue
                schema = schemas.get(channel.schema_id)
                heapq.heappush(pending, (
                    record.log_time, next(order), channel.topic,
                    _canonical_type_name(schema.name) if schema is not None else '',
                    bytes(record.data)))

    for record in _records(stream):
        if isinstance(record, (Chunk, Message)):
            if unit >= len(starts):
                break  # the file grew since the first pass
            while pending and pending[0][0] < earliest[unit]:
                log_time, _, topic, type_name, data = heapq.heappop(pending)
                yield topic, type_name, log_time, data
            unit += 1
            if isinstance(record, Chunk):
                try:
                    take(breakup_chunk(record))
                except _TRUNCATION_ERRORS:
                    break
            else:
                take([record])
        elif isinstance(record, (Schema, Channel)):
            take([record])
    while pending:
        log_time, _, topic, type_name, data = heapq.heappop(pending)
        yield topic, type_name, log_time, data


def _iter_file(path: Path, topics) -> Iterator[Tuple[str, str, int, bytes]]:
    with open(path, 'rb') as stream:
        reader, summary = _summary(stream)
        if summary is not None and summary.chunk_indexes:
            yield from _iter_indexed(reader, summary, topics)
        else:
            yield from _iter_stream(stream, topics)


def read_messages(
    bag_dir, topics: Optional[Iterable[str]] = None
) -> Iterator[Tuple[str, str, int, bytes]]:
    """
    Yield ``(topic, type_name, log_time_ns, data)`` of a bag in log-time order.

    Works on any rosbag2 MCAP bag directory or a bare ``.mcap`` file. A file without its
    summary (the writer was killed, or is still writing) is read up to its last complete
    chunk.

    Parameters
    ----------
    bag_dir : str or Path
        The bag directory, or one ``.mcap`` file.
    topics : iterable of str, optional
        Only these topics (all when None).

    """
    wanted = None if topics is None else set(topics)
    files = _mcap_files(bag_dir)
    if len(files) == 1:
        yield from _iter_file(files[0], wanted)
        return
    streams = [_iter_file(f, wanted) for f in files]
    yield from heapq.merge(*streams, key=lambda item: item[2])


def _scan_file(path: Path) -> Dict[str, Any]:
    """
    Count the messages of one file per channel, from its summary or by reading it through.
    """
    channels: Dict[int, Channel] = {}
    schemas: Dict[int, Schema] = {}
    counts: Dict[int, int] = {}
    times: List[int] = []
    serialized = None
    with open(path, 'rb') as stream:
        reader, summary = _summary(stream)
        if summary is not None and summary.statistics is not None:
            channels.update(summary.channels)
            schemas.update(summary.schemas)
            counts.update(summary.statistics.channel_message_counts)
            if summary.statistics.message_count:
                times = [
                    summary.statistics.message_start_time,
                    summary.statistics.message_end_time]
            try:
                for record in reader.iter_metadata():
                    if record.name == METADATA_RECORD_NAME:
                        serialized = record.metadata.get(SERIALIZED_METADATA_KEY, serialized)
            except _TRUNCATION_ERRORS:
                pass
        else:
            first = last = None
            for record in _records(stream):
                records = [record]
                if isinstance(record, Chunk):
                    try:
                        records = breakup_chunk(record)
                    except _TRUNCATION_ERRORS:
                        break
                for item in records:
                    if isinstance(item, Schema):
                        schemas[item.id] = item
                    elif isinstance(item, Channel):
                        channels[item.id] = item
                    elif isinstance(item, Message):
                        counts[item.channel_id] = counts.get(item.channel_id, 0) + 1
                        first = item.log_time if first is None else min(first, item.log_time)
                        last = item.log_time if last is None else max(last, item.log_time)
                    elif isinstance(item, Metadata) and item.name == METADATA_RECORD_NAME:
                        serialized = item.metadata.get(SERIALIZED_METADATA_KEY, serialized)
            if first is not None:
                times = [first, last]
    return {
        'channels': channels, 'schemas': schemas, 'counts': counts, 'times': times,
        'serialized': serialized,
    }


def _reconstruct_metadata(bag, files: List[Path]) -> Dict[str, Any]:
    """
    Build ``metadata.yaml`` content from the ``.mcap`` files, like ``ros2 bag reindex``.
    """
    directory = Path(bag) if Path(bag).is_dir() else Path(bag).parent
    topics: Dict[str, Dict[str, Any]] = {}
    file_entries = []
    # What only the bag's own record knows (rosbag2#1699: ros2 bag reindex loses these).
    ros_distro = ''
    custom_data = None
    for path in files:
        scan = _scan_file(path)
        if scan['serialized']:
            try:
                recorded = yaml.safe_load(scan['serialized']) or {}
            except yaml.YAMLError:
                recorded = {}
            if isinstance(recorded, Mapping):
                ros_distro = recorded.get('ros_distro') or ros_distro
                custom_data = recorded.get('custom_data') or custom_data
        for channel_id, channel in scan['channels'].items():
            schema = scan['schemas'].get(channel.schema_id)
            entry = topics.get(channel.topic)
            if entry is None:
                try:
                    profiles = yaml.safe_load(channel.metadata.get('offered_qos_profiles', ''))
                except yaml.YAMLError:
                    profiles = None
                entry = {
                    'topic_metadata': {
                        'name': channel.topic,
                        'type': _canonical_type_name(schema.name) if schema is not None else '',
                        'serialization_format': channel.message_encoding,
                        'offered_qos_profiles': profiles if isinstance(profiles, list) else [],
                        'type_description_hash': channel.metadata.get('topic_type_hash', ''),
                    },
                    'message_count': 0,
                }
                topics[channel.topic] = entry
            entry['message_count'] += scan['counts'].get(channel_id, 0)
        start, end = scan['times'] if scan['times'] else (0, 0)
        file_entries.append({
            'path': path.relative_to(directory).as_posix(),
            'starting_time': {'nanoseconds_since_epoch': start},
            'duration': {'nanoseconds': end - start},
            'message_count': sum(scan['counts'].values()),
        })
    with_messages = [f for f in file_entries if f['message_count']]
    start = min((f['starting_time']['nanoseconds_since_epoch'] for f in with_messages), default=0)
    end = max((f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds']
               for f in with_messages), default=start)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['message_count'] for f in file_entries),
        'topics_with_message_count': list(topics.values()),
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in file_entries],
        'files': file_entries,
        'custom_data': custom_data,
        'ros_distro': ros_distro,
    }


def read_metadata(bag_dir) -> Dict[str, Any]:
    """
    Return a bag's metadata: the ``rosbag2_bagfile_information`` mapping of ``metadata.yaml``.

    Without ``metadata.yaml`` (a recorder killed before closing), or for a bare ``.mcap``
    file, the same mapping is rebuilt from the MCAP files, as ``ros2 bag reindex`` would.
    Type names are read as rosbag2 reads them (``pkg/Type`` is ``pkg/msg/Type``). What
    metadata.yaml says is returned as it says it; :func:`checked_metadata` tells it from
    what the files hold.
    """
    path = Path(bag_dir)
    if not (path.is_dir() and (path / METADATA_FILE).is_file()):
        return _reconstruct_metadata(path, _mcap_files(path))
    information = dict(_load_metadata_yaml(path / METADATA_FILE))
    topics = information.get('topics_with_message_count')
    if isinstance(topics, list):
        information['topics_with_message_count'] = [_canonical_topic(t) for t in topics]
    return information


def _canonical_topic(entry: Any) -> Any:
    """
    Return a ``topics_with_message_count`` entry with its type named as rosbag2 reads it.
    """
    if not isinstance(entry, Mapping) or not isinstance(entry.get('topic_metadata'), Mapping):
        return entry
    info = dict(entry['topic_metadata'])
    if isinstance(info.get('type'), str):
        info['type'] = _canonical_type_name(info['type'])
    return dict(entry, topic_metadata=info)


def _nanoseconds(metadata: Mapping[str, Any], key: str, field: str) -> Optional[int]:
    """
    Read ``metadata[key][field]`` as an integer, None if it is missing or not one.
    """
    value = metadata.get(key)
    value = value.get(field) if isinstance(value, Mapping) else None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _bag_time(nanoseconds: Optional[int]) -> str:
    """
    Write a bag time (ns since the epoch) as seconds, to the nanosecond.
    """
    if nanoseconds is None:
        return '?'
    seconds, rest = divmod(nanoseconds, _NANOSECONDS_PER_SECOND)
    return f'{seconds}.{rest:09d} s'


def _span(metadata: Mapping[str, Any]) -> Tuple[Any, Optional[int], Optional[int]]:
    """
    Return (message count, start, end) that a bag metadata mapping gives.
    """
    count = metadata.get('message_count')
    start = _nanoseconds(metadata, 'starting_time', 'nanoseconds_since_epoch')
    duration = _nanoseconds(metadata, 'duration', 'nanoseconds')
    end = None if start is None or duration is None else start + duration
    return count, start, end


def _count(value: Any) -> str:
    """
    Write a message count with thousands separators (anything else as it was given).
    """
    if isinstance(value, int) and not isinstance(value, bool):
        return f'{value:,}'
    return repr(value)


def _describe_span(count: Any, start: Optional[int], end: Optional[int]) -> str:
    if count == 0:
        return 'no message'
    return f'{_count(count)} messages from {_bag_time(start)} to {_bag_time(end)}'


def _topic_name(entry: Any) -> Optional[str]:
    """
    Return the topic name of a ``topics_with_message_count`` entry, None if it has none.
    """
    if isinstance(entry, Mapping) and isinstance(entry.get('topic_metadata'), Mapping):
        name = entry['topic_metadata'].get('name')
        if isinstance(name, str) and name:
            return name
    return None


def _topic_entries(metadata: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """
    Map each named topic of a metadata mapping to its first ``topics_with_message_count`` entry.
    """
    entries = {}
    for entry in metadata.get('topics_with_message_count') or []:
        name = _topic_name(entry)
        if name is not None:
            entries.setdefault(name, entry)
    return entries


def checked_metadata(bag_dir) -> Tuple[Dict[str, Any], List[str]]:
    """
    Return a bag's metadata as its files hold it, and where ``metadata.yaml`` says otherwise.

    The starting time, duration, message counts (in all and per topic) and files are those
    of the ``.mcap`` files that :func:`read_messages` reads; a topic's type is its schema's.
    The rest (offered QoS, type hashes, custom data, ...) is metadata.yaml's, and topics only
    the files hold are added as the files describe them. Without metadata.yaml, or for a bare
    ``.mcap`` file, this is :func:`read_metadata`.

    Returns
    -------
    metadata : dict
        As :func:`read_metadata` returns it.
    disagreements : list of str
        One sentence for each thing metadata.yaml says otherwise than the files, naming both
        (an unreadable metadata.yaml is one); empty when they agree.

    """
    path = Path(bag_dir)
    files = _mcap_files(path)
    found = _reconstruct_metadata(path, files)
    if not (path.is_dir() and (path / METADATA_FILE).is_file()):
        return found, []
    try:
        recorded = read_metadata(path)
    except (OSError, ValueError) as error:
        return found, [f'{error}; reading the files without it']
    disagreements = []
    listed = {f.resolve(): f for f in _listed_files(path)}
    absent = [f for f in listed.values() if not f.is_file()]
    if absent:
        disagreements.append(
            f'{METADATA_FILE} lists {", ".join(f.name for f in absent)}, not in {path}')
    unlisted = [f for f in files if f.resolve() not in listed]
    if unlisted:
        disagreements.append(
            f'{path} holds {", ".join(f.name for f in unlisted)}, which {METADATA_FILE} does '
            'not list')
    said, held = _span(recorded), _span(found)
    # An empty bag has no span: rosbag2 writes what its clock gave for one.
    if said != held and not said[0] == held[0] == 0:
        disagreements.append(
            f'{METADATA_FILE} says {_describe_span(*said)}; the files hold '
            f'{_describe_span(*held)}')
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
    metadata = dict(recorded)
    for key in ('starting_time', 'duration', 'message_count', 'relative_file_paths', 'files'):
        metadata[key] = found[key]
    metadata['topics_with_message_count'] = topics
    return metadata, disagreements


# ----------------------------------------------------------------------------------------------
# Recovery

def _is_complete(path: Path) -> bool:
    """
    Tell whether an MCAP file ends with its summary and footer (its writer closed it).
    """
    with open(path, 'rb') as stream:
        _, summary = _summary(stream)
    return summary is not None


def _recover_file(path: Path, metadata: Dict[str, Any]) -> None:
    """
    Rewrite an MCAP file cut short into a complete one holding everything readable in it.

    What is kept: the header, every schema and channel, every message of every complete chunk
    (data, log and publish time, sequence, in file order), metadata records and attachments;
    the chunk the writer was killed in is dropped. Chunks are compressed as the first one was.
    A final ``rosbag2`` metadata record with ``metadata`` is added, as a closing writer adds
    one. The new file replaces the old one only once it is complete and on disk.
    """
    partial = path.with_name(path.name + RECOVERING_SUFFIX)
    header = None
    before_first_chunk: List[Any] = []
    writer: Optional[Writer] = None
    schema_ids: Dict[int, int] = {}
    channel_ids: Dict[int, int] = {}

    def start(compression: str) -> Writer:
        started = Writer(
            target, chunk_size=DEFAULT_CHUNK_SIZE,
            compression=CompressionType.ZSTD if compression == 'zstd' else CompressionType.NONE)
        started.start(
            profile=header.profile if header is not None else PROFILE,
            library=header.library if header is not None else _library())
        for record in before_first_chunk:
            copy(started, record)
        return started

    def copy(target_writer: Writer, record: Any) -> None:
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = target_writer.register_schema(
                    name=record.name, encoding=record.encoding, data=bytes(record.data))
        elif isinstance(record, Channel):
            if record.id not in channel_ids:
                channel_ids[record.id] = target_writer.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=schema_ids.get(record.schema_id, 0),
                    metadata=dict(record.metadata))
        elif isinstance(record, Message):
            channel_id = channel_ids.get(record.channel_id)
            if channel_id is not None:
                target_writer.add_message(
                    channel_id=channel_id, log_time=record.log_time, data=bytes(record.data),
                    publish_time=record.publish_time, sequence=record.sequence)
        elif isinstance(record, Metadata):
            target_writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            target_writer.add_attachment(
                create_time=record.create_time, log_time=record.log_time, name=record.name,
                media_type=record.media_type, data=bytes(record.data))

    # What cannot be written (a full disk, a read-only one) leaves no half file behind.
    try:
        with open(path, 'rb') as source, open(partial, 'wb') as target:
            for record in _records(source):
                if isinstance(record, Header):
                    header = record
                    continue
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record)
                    except _TRUNCATION_ERRORS:
                        break
                    if writer is None:
                        writer = start(record.compression)
                    for item in inner:
                        copy(writer, item)
                elif isinstance(record, (Schema, Channel, Message, Metadata, Attachment)):
                    if writer is None:
                        before_first_chunk.append(record)
                    else:
                        copy(writer, record)
            if writer is None:
                writer = start('')
            writer.add_metadata(
                METADATA_RECORD_NAME, {SERIALIZED_METADATA_KEY: _dump_yaml(metadata)})
            writer.finish()
            target.flush()
            os.fsync(target.fileno())
        partial.replace(path)
    except BaseException as error:
        _remove_quietly(partial)
        if isinstance(error, OSError) and not isinstance(error, BagWriteError):
            raise BagWriteError(path, error) from None
        raise


def reindex(bag_dir) -> Dict[str, Any]:
    """
    Repair a bag whose writer was killed: complete its cut-short files, write metadata.yaml.

    This is what ``ros2 bag reindex`` and ``mcap recover`` do together. Every ``.mcap`` file
    of the directory without its summary is rewritten with what it holds up to its last
    complete chunk (see :func:`read_messages`), so that readers which need the summary (the
    ``rosbags`` library, Foxglove's indexed reading) open it; then ``metadata.yaml`` is
    written from the files, replacing any there was. Run it only on a bag no writer is
    writing any more. Every file is written aside and renamed over the old one once complete:
    what cannot be written (a full or read-only disk) raises :class:`BagWriteError` and leaves
    the bag as it was.

    Returns
    -------
    dict
        The new metadata, as :func:`read_metadata` returns it.

    """
    directory = Path(bag_dir)
    if not directory.is_dir():
        raise FileNotFoundError(f'no bag directory at {directory}')
    # What a killed writer left beside its files: rewrites cut short, its disk reserve.
    for stale in [*directory.glob(f'*.mcap{RECOVERING_SUFFIX}'), directory / RESERVE_FILE]:
        try:
            stale.unlink(missing_ok=True)
        except OSError as error:
            raise BagWriteError(stale, error) from None
    files = _found_mcap_files(directory)
    metadata = _reconstruct_metadata(directory, files)
    for path in files:
        if not _is_complete(path):
            _recover_file(path, metadata)
    _write_replacing(
        directory / METADATA_FILE, _dump_yaml({'rosbag2_bagfile_information': metadata}))
    return metadata
