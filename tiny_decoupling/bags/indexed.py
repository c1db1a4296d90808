"""
Read a few topics of a large bag fast, through its chunk and message indexes.

:func:`tiny_decoupling.bags.reader.read_messages` parses every record of every chunk and
merges them in log-time order, in Python: for a minute of a cart at 1 kHz (360,000
messages on six topics) that takes most of ten seconds. A complete MCAP file says in its
summary which chunks hold which channels, and each chunk's message indexes where their
messages lie in it, so :func:`read_topic_messages` decompresses only the chunks that hold a
wanted topic and slices only the wanted messages out of them. A file without its summary or
its indexes (a writer killed, or still writing) is read by ``read_messages``, as every file
of such a bag.
"""

import heapq
import io
from pathlib import Path
import struct
from typing import Iterable, Iterator, List, Optional

from mcap.data_stream import ReadDataStream
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import get_chunk_data_stream

from tiny_decoupling.bags.definitions import canonical_type_name
from tiny_decoupling.bags.reader import BagMessage, mcap_files, read_messages, summary_of

__all__ = ['read_topic_messages']

# A record's opcode (1 byte) and length (8); a Message's channel id, sequence, log and
# publish times before its data.
_RECORD_HEAD = 1 + 8
_MESSAGE_HEAD = 2 + 4 + 8 + 8
_LENGTH = struct.Struct('<Q')


def _decompressed(chunk: Chunk) -> bytes:
    """Return a chunk's records, decompressed as the mcap reader decompresses them."""
    stream, length = get_chunk_data_stream(chunk)
    return stream.read(length)


def _indexed_file(path: Path, topics: Optional[set]) -> Optional[List[BagMessage]]:
    """Return a file's wanted messages in log-time order, or None without indexes."""
    with open(path, 'rb') as stream:
        _, summary = summary_of(stream)
        if summary is None or not summary.chunk_indexes or any(
                not index.message_index_offsets for index in summary.chunk_indexes):
            return None
        wanted = {channel_id: channel for channel_id, channel in summary.channels.items()
                  if topics is None or channel.topic in topics}
        names = {channel_id: canonical_type_name(summary.schemas[channel.schema_id].name)
                 if channel.schema_id in summary.schemas else ''
                 for channel_id, channel in wanted.items()}
        found = []
        for index in sorted(summary.chunk_indexes, key=lambda entry: entry.chunk_start_offset):
            channels = [channel_id for channel_id in index.message_index_offsets
                        if channel_id in wanted]
            if not channels:
                continue
            stream.seek(index.chunk_start_offset + _RECORD_HEAD, io.SEEK_SET)
            records = _decompressed(Chunk.read(ReadDataStream(stream)))
            for channel_id in channels:
                stream.seek(index.message_index_offsets[channel_id] + _RECORD_HEAD, io.SEEK_SET)
                topic, type_name = wanted[channel_id].topic, names[channel_id]
                for log_time, offset in MessageIndex.read(ReadDataStream(stream)).records:
                    (length,) = _LENGTH.unpack_from(records, offset + 1)
                    start = offset + _RECORD_HEAD + _MESSAGE_HEAD
                    found.append((log_time, index.chunk_start_offset, offset, topic, type_name,
                                  records[start:offset + _RECORD_HEAD + length]))
    # In log-time order, and at equal times in the file's order, as read_messages has them.
    found.sort(key=lambda item: item[:3])
    return [(topic, type_name, log_time, data) for log_time, _, _, topic, type_name, data in found]


def read_topic_messages(bag_dir, topics: Optional[Iterable[str]] = None) -> Iterator[BagMessage]:
    """
    Yield ``(topic, type_name, log_time_ns, data)`` of a bag's ``topics`` in log-time order.

    What :func:`~tiny_decoupling.bags.reader.read_messages` yields, read through the indexes
    of complete files; a bag with any file that has none is read by ``read_messages``.
    """
    wanted = None if topics is None else set(topics)
    per_file = []
    for path in mcap_files(bag_dir):
        messages = _indexed_file(path, wanted)
        if messages is None:
            yield from read_messages(bag_dir, wanted)
            return
        per_file.append(messages)
    if len(per_file) == 1:
        yield from per_file[0]
        return
    yield from heapq.merge(*per_file, key=lambda item: item[2])
