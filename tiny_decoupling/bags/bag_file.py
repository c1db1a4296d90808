"""
One ``.mcap`` file of a bag being written, and how a failed write is told and survived.

Every write goes to the OS at once, so a writer killed at any moment leaves every finished
chunk on disk; a file whose write fails is ended where it is on disk.
"""

import os
from pathlib import Path
import tempfile
from typing import Any, Dict, Optional, Union

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer, Metadata
from mcap.writer import CompressionType, MCAP0_MAGIC as MCAP_MAGIC, Writer

from tiny_decoupling.bags.definitions import schema_for
from tiny_decoupling.bags.layout import (
    DEFAULT_CHUNK_SIZE, file_entry, metadata_record, METADATA_RECORD_NAME, PROFILE)
from tiny_decoupling.bags.qos import serialize_qos_profiles

# Bytes of an MCAP Message record besides its data: opcode, length, channel id, sequence and
# the two times.
MESSAGE_RECORD_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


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


def write_replacing(path: Path, text: str) -> None:
    """
    Write a text file through a temporary one renamed over it: never half a file at ``path``.

    BagWriteError if it cannot be written; the temporary file is gone then, ``path`` as it was,
    as it is when anything else (a stop signal's KeyboardInterrupt) cuts the writing short.
    """
    partial = path.with_name(f'.{path.name}.partial')
    try:
        partial.write_text(text, encoding='utf-8')
        partial.replace(path)
    except BaseException as error:
        remove_quietly(partial)
        if isinstance(error, OSError):
            raise BagWriteError(path, error) from None
        raise


def remove_quietly(path: Path) -> None:
    """Remove a file if it is there and can be removed (a read-only file system refuses)."""
    try:
        path.unlink(missing_ok=True)
    except OSError:
        pass


def mcap_writer(stream: Any, compression: str, chunk_size: int = DEFAULT_CHUNK_SIZE,
                profile: str = PROFILE, library: Optional[str] = None) -> Writer:
    """Start an MCAP writer on ``stream``, its chunks compressed with ``'zstd'`` or not."""
    from mcap import __version__ as mcap_version

    writer = Writer(
        stream, chunk_size=chunk_size,
        compression=CompressionType.ZSTD if compression == 'zstd' else CompressionType.NONE)
    writer.start(profile=profile,
                 library=library or f'tiny_decoupling bags; mcap-python {mcap_version}')
    return writer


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
        """Write all of ``data``; return its length."""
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
        """Drop everything after ``position`` and go on writing there."""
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


class BagFile:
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
            self.writer = mcap_writer(self.stream, compression, chunk_size)
        except BaseException:
            self.stream.close()
            remove_quietly(path)  # a file without its header would make the bag unreadable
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
        """Note that everything handed to the writer so far is on disk."""
        self._committed = (
            self.stream.tell(), dict(self.message_counts), self.message_count,
            self.first_time, self.last_time)

    @property
    def size(self) -> int:
        """Bytes of the file: those written, plus the chunk in progress uncompressed."""
        return self.stream.tell() + self._pending

    def add_topic(self, topic: Dict[str, Any]) -> None:
        """Register a topic (its ``topic_metadata``), and its type's schema if not yet."""
        name, type_name = topic['name'], topic['type']
        schema_id = self.schema_ids.get(type_name)
        if schema_id is None:
            encoding, text = schema_for(type_name)
            schema_id = self.writer.register_schema(
                name=type_name, encoding=encoding, data=text.encode('utf-8'))
            self.schema_ids[type_name] = schema_id
        self.channel_ids[name] = self.writer.register_channel(
            topic=name, message_encoding=topic['serialization_format'], schema_id=schema_id,
            metadata={
                'offered_qos_profiles': serialize_qos_profiles(topic['offered_qos_profiles']),
                'topic_type_hash': topic['type_description_hash'],
            })
        self.message_counts.setdefault(name, 0)

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int,
              sequence: int) -> None:
        """Write one message of a registered topic."""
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

    def information(self) -> Dict[str, Any]:
        """Return the file's entry of ``files``."""
        return file_entry(self.path.name, self.first_time, self.last_time, self.message_count)

    def add_metadata_record(self, metadata: Dict[str, Any]) -> None:
        """Write the bag metadata into the file, as a ``rosbag2`` Metadata record."""
        self.writer.add_metadata(METADATA_RECORD_NAME, metadata_record(metadata))

    def flush(self) -> None:
        """End the chunk in progress and write it."""
        self.writer.flush()
        self._pending = 0
        self._commit()

    def close(self, metadata: Dict[str, Any]) -> None:
        """End the file with its last metadata record and its summary."""
        self.flush()  # a summary that does not fit then costs no message
        self.add_metadata_record(metadata)
        self.writer.finish()
        self.closed = True
        self.stream.close()

    def forget_unwritten(self) -> None:
        """Go back to what is on disk: the messages of the chunk in progress are lost."""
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
        record = RecordBuilder()
        Metadata(name=METADATA_RECORD_NAME, metadata=metadata_record(metadata)).write(record)
        ending = RecordBuilder()
        DataEnd(data_section_crc=0).write(ending)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(ending)
        ending = ending.end() + MCAP_MAGIC
        try:
            for tail in (record.end() + ending, ending):
                try:
                    self.stream.cut(position)
                    self.stream.write(tail)
                except BagWriteError:
                    continue
                return True
            self.stream.cut(position)
        except BagWriteError:
            pass  # cannot even cut: the readers stop at the first record cut short
        finally:
            self.closed = True
            self.stream.close()
        return False


def cannot_write_in(directory: Union[str, os.PathLike]) -> Optional[str]:
    """
    Return why files cannot be written in ``directory``, or None.

    For what writes files (a bag, figures, a params file) to say so before its work, not
    after it. The directories it makes to try are removed again: a run stopped before it
    writes leaves nothing.
    """
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        return 'is a file, not a directory'
    made, missing = [], directory
    while not missing.exists() and missing != missing.parent:
        made.append(missing)  # the deepest first
        missing = missing.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=directory).close()
    except OSError as error:
        return f'cannot write there: {error.strerror}'
    finally:
        for path in made:
            try:
                path.rmdir()
            except OSError:
                break
    return None
