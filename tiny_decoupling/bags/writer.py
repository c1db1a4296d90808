"""
Write rosbag2-compatible MCAP bags without rosbag2, laid out as rosbag2 on Jazzy writes them.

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
bag without ``metadata.yaml``; :mod:`tiny_decoupling.bags.reader` reads such a bag up to its
last complete chunk, and :func:`tiny_decoupling.bags.reindex.reindex` repairs it for every
other reader. A writer whose write fails (a full disk) ends its files where they are on
disk, without summary, and writes ``metadata.yaml`` (:class:`BagWriteError`).
"""

import errno
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from tiny_decoupling.bags.bag_file import (
    BagFile, BagWriteError, remove_quietly, write_replacing)
from tiny_decoupling.bags.definitions import split_type_name, type_hash
from tiny_decoupling.bags.layout import (
    bag_metadata, DEFAULT_CHUNK_SIZE, dump_yaml, METADATA_FILE, RESERVE_FILE,
    SERIALIZATION_FORMAT, topic_entry)
from tiny_decoupling.bags.qos import NANOSECONDS_PER_SECOND, qos_profile_to_dict

DEFAULT_ROS_DISTRO = 'jazzy'
# rosbag2's MCAP storage refuses smaller split sizes (get_minimum_split_file_size).
MINIMUM_SPLIT_SIZE = 1024
# Bytes of the disk a bag holds while it is written, at least, so that a bag whose disk fills
# up can still be ended with its metadata (more when the metadata is larger).
RESERVE_SIZE = 64 * 1024
# Bytes of a metadata.yaml with no topic and one file at most, of each further file's entries
# in it (its path twice, its times and count at their largest), and that largest count.
_METADATA_FILE_SIZE = 2048
_METADATA_FILE_ENTRY_SIZE = 256
_LARGEST_COUNT = 2 ** 64 - 1


def _check_options(directory: Path, compression: Optional[str], chunk_size: int,
                   max_bagfile_size: int, max_bagfile_duration: float) -> None:
    """Refuse options a bag cannot be written with, naming the option, and a taken directory."""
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
    if directory.exists():
        if not directory.is_dir():
            raise FileExistsError(f'cannot write a bag to {directory}: it is a file')
        if any(directory.iterdir()):
            raise FileExistsError(
                f'refusing to overwrite {directory}: the directory is not empty')


class BagWriter:
    """
    Write a rosbag2 (Jazzy layout) MCAP bag directory.

    Use as a context manager or call :meth:`close`; only a closed bag has ``metadata.yaml``
    and the MCAP summary, but every finished chunk of an unclosed one can still be read back
    with :func:`tiny_decoupling.bags.reader.read_messages`.

    A write that fails (disk full, I/O error) raises :class:`BagWriteError` and ends the bag
    then and there: the chunk in progress is lost, every file ends after its last chunk on
    disk, ``metadata.yaml`` says what they hold, and the writer is closed. While it writes, the
    bag keeps room for this ending in a file ``.reserve`` (:data:`RESERVE_SIZE` bytes, or
    more for a large metadata), given back first; a bag whose ``metadata.yaml`` could not be
    written even so is repaired by :func:`tiny_decoupling.bags.reindex.reindex`.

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

    def __init__(self, directory, *, compression: Optional[str] = None,
                 chunk_size: int = DEFAULT_CHUNK_SIZE,
                 custom_data: Optional[Mapping[str, str]] = None, max_bagfile_size: int = 0,
                 max_bagfile_duration: float = 0.0):
        self.directory = Path(directory)
        _check_options(self.directory, compression, chunk_size, max_bagfile_size,
                       max_bagfile_duration)
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.max_bagfile_size = int(max_bagfile_size)
        self._max_duration_ns = int(round(float(max_bagfile_duration) * NANOSECONDS_PER_SECOND))
        self.ros_distro = os.environ.get('ROS_DISTRO') or DEFAULT_ROS_DISTRO
        # Each topic's entry of topics_with_message_count, its count kept up.
        self._topics: Dict[str, Dict[str, Any]] = {}
        self._files: List[BagFile] = []
        self._closed = False
        self.failure: Optional[BagWriteError] = None
        self._reserve = self.directory / RESERVE_FILE
        self._reserved = 0
        # Bytes of metadata.yaml at most, kept up as topics and files are added: dumping the
        # whole metadata for each would cost time growing with the topics.
        self._metadata_size = _METADATA_FILE_SIZE
        self._create()

    def _create(self) -> None:
        """Create the directory, its reserve and its first file; on failure, none of them."""
        created = not self.directory.exists()
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._hold_reserve()
            self._open_file()
        except OSError as error:
            for bag_file in self._files:
                bag_file.stream.close()
                remove_quietly(bag_file.path)
            remove_quietly(self._reserve)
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
        """Hold room for the larger metadata of more topics or files, if the disk has it."""
        try:
            self._hold_reserve()
        except OSError:
            pass  # a disk this full fails the next write, and that ends the bag

    def _open_file(self) -> None:
        """Open the next file; the topics live in the bag, so it registers all of them."""
        path = self.directory / f'{self.directory.name}_{len(self._files)}.mcap'
        bag_file = BagFile(path, self.compression, self.chunk_size)
        self._files.append(bag_file)
        for topic in self._topics.values():
            bag_file.add_topic(topic['topic_metadata'])
        bag_file.add_metadata_record(self._metadata())

    @property
    def closed(self) -> bool:
        """Tell whether the bag was closed, or ended by a failed write."""
        return self._closed

    @property
    def topics(self) -> Dict[str, str]:
        """Map each registered topic to its type."""
        return {name: topic['topic_metadata']['type'] for name, topic in self._topics.items()}

    @property
    def message_counts(self) -> Dict[str, int]:
        """Count the messages written on each topic."""
        return {name: topic['message_count'] for name, topic in self._topics.items()}

    @property
    def paths(self) -> List[Path]:
        """List the bag's ``.mcap`` files."""
        return [f.path for f in self._files]

    def add_topic(self, name: str, type_name: str, offered_qos_profiles: Sequence[Any] = (),
                  *, type_description_hash: Optional[str] = None) -> None:
        """
        Register a topic (a schema for its type, once, and a channel).

        ``offered_qos_profiles`` are the publishers' profiles, plain dicts or
        ``rclpy.qos.QoSProfile``-like objects. ``type_description_hash`` defaults to the
        installed RIHS01 hash of the type (empty if none is installed).
        """
        self._check_open()
        if name in self._topics:
            raise ValueError(f'topic {name} is already in the bag')
        split_type_name(type_name)
        if type_description_hash is None:
            try:
                type_description_hash = type_hash(type_name)
            except LookupError:
                type_description_hash = ''
        topic = topic_entry(
            name, type_name, SERIALIZATION_FORMAT,
            [qos_profile_to_dict(p) for p in offered_qos_profiles], str(type_description_hash), 0)
        self._topics[name] = topic
        try:
            self._files[-1].add_topic(topic['topic_metadata'])
        except BagWriteError as error:
            raise self._fail(error) from None
        # As nested in metadata.yaml, with the largest count there can be.
        entry = {'information': {'topics': [dict(topic, message_count=_LARGEST_COUNT)]}}
        self._metadata_size += len(dump_yaml(entry).encode('utf-8'))
        self._grow_reserve()

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None, *, sequence: int = 0) -> None:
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
        entry['message_count'] += 1

    def _should_split(self, log_time: int) -> bool:
        """Tell whether the next message goes to a new file (rosbag2's should_split_bagfile)."""
        current = self._files[-1]
        if current.message_count == 0:
            return False
        if self.max_bagfile_size and current.size >= self.max_bagfile_size:
            return True
        return bool(self._max_duration_ns) and (
            log_time - current.first_time > self._max_duration_ns)

    def split(self) -> None:
        """Close the current file (its summary written) and go on in ``<name>_<n+1>.mcap``."""
        self._check_open()
        try:
            self._files[-1].close(self._metadata())
            self._open_file()
        except BagWriteError as error:
            raise self._fail(error) from None
        self._metadata_size += _METADATA_FILE_ENTRY_SIZE + len(self._files[-1].path.name)
        self._grow_reserve()

    def flush(self) -> None:
        """End the chunk in progress and hand it to the OS, so a killed writer keeps it."""
        self._check_open()
        try:
            self._files[-1].flush()
        except BagWriteError as error:
            raise self._fail(error) from None

    def close(self) -> None:
        """Finish the MCAP file and write ``metadata.yaml``; do nothing on a closed bag."""
        if self._closed:
            return
        try:
            self._files[-1].close(self._metadata())
        except BagWriteError as error:
            raise self._fail(error) from None
        self._closed = True
        remove_quietly(self._reserve)
        try:
            self._write_metadata_file()
        except BagWriteError as error:
            error.outcome = (
                f'the .mcap files are complete; write metadata.yaml with recorder --reindex '
                f'{self.directory}')
            self.failure = error
            raise

    def _write_metadata_file(self) -> None:
        write_replacing(self.directory / METADATA_FILE,
                        dump_yaml({'rosbag2_bagfile_information': self._metadata()}))

    def _fail(self, error: BagWriteError) -> BagWriteError:
        """
        End the bag after a failed write: each file where it is on disk, then metadata.yaml.

        Returns ``error``, with what became of the bag, for the caller to raise.
        """
        self._closed = True
        self.failure = error
        remove_quietly(self._reserve)  # room for the ending
        current = self._files[-1]
        ended = True
        if not current.closed:
            current.forget_unwritten()
            for name, topic in self._topics.items():
                topic['message_count'] = sum(f.message_counts.get(name, 0) for f in self._files)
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
        """Build the rosbag2 bag metadata (the body of ``metadata.yaml``)."""
        return bag_metadata(
            [f.information() for f in self._files],
            list(self._topics.values()),
            dict(self.custom_data) or None, self.ros_distro)

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
