"""Repair a bag whose writer was killed, as ``ros2 bag reindex`` and ``mcap recover`` do."""

import os
from pathlib import Path
from typing import Any, Dict

from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.writer import Writer

from tiny_decoupling.bags.bag_file import (
    BagWriteError, mcap_writer, remove_quietly, write_replacing)
from tiny_decoupling.bags.layout import (
    dump_yaml, METADATA_FILE, metadata_record, METADATA_RECORD_NAME, RECOVERING_SUFFIX,
    RESERVE_FILE)
from tiny_decoupling.bags.reader import (
    found_mcap_files, reconstruct_metadata, starts_as_mcap, summary_of, walk_records)


def _is_complete(path: Path) -> bool:
    """Tell whether an MCAP file ends with its summary and footer (its writer closed it)."""
    with open(path, 'rb') as stream:
        _, summary = summary_of(stream)
    return summary is not None


def _start_like(source: Any, target: Any) -> Writer:
    """Start a writer on ``target`` with the header and first chunk's compression of ``source``."""
    header, compression = None, ''
    for record, _ in walk_records(source):
        if isinstance(record, Header):
            header = record
        elif isinstance(record, Chunk):
            compression = record.compression
            break
    if header is None:
        return mcap_writer(target, compression)
    return mcap_writer(target, compression, profile=header.profile, library=header.library)


class _Copier:
    """Copy records into a writer, the schema and channel ids renumbered as it registers them."""

    def __init__(self, writer: Writer):
        self._writer = writer
        self._schema_ids: Dict[int, int] = {}
        self._channel_ids: Dict[int, int] = {}

    def __call__(self, record: Any) -> None:
        """Copy a schema, channel, message, metadata record or attachment; skip the rest."""
        writer = self._writer
        if isinstance(record, Schema):
            if record.id not in self._schema_ids:
                self._schema_ids[record.id] = writer.register_schema(
                    name=record.name, encoding=record.encoding, data=bytes(record.data))
        elif isinstance(record, Channel):
            if record.id not in self._channel_ids:
                self._channel_ids[record.id] = writer.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=self._schema_ids.get(record.schema_id, 0),
                    metadata=dict(record.metadata))
        elif isinstance(record, Message):
            channel_id = self._channel_ids.get(record.channel_id)
            if channel_id is not None:
                writer.add_message(
                    channel_id=channel_id, log_time=record.log_time, data=bytes(record.data),
                    publish_time=record.publish_time, sequence=record.sequence)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            writer.add_attachment(
                create_time=record.create_time, log_time=record.log_time, name=record.name,
                media_type=record.media_type, data=bytes(record.data))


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
    # What cannot be written (a full disk, a read-only one) leaves no half file behind.
    try:
        with open(path, 'rb') as source, open(partial, 'wb') as target:
            writer = _start_like(source, target)
            copy = _Copier(writer)
            for _, contents in walk_records(source):
                for record in contents:
                    copy(record)
            writer.add_metadata(METADATA_RECORD_NAME, metadata_record(metadata))
            writer.finish()
            target.flush()
            os.fsync(target.fileno())
        partial.replace(path)
    except BaseException as error:
        remove_quietly(partial)
        if isinstance(error, OSError) and not isinstance(error, BagWriteError):
            raise BagWriteError(path, error) from None
        raise


def reindex(bag_dir) -> Dict[str, Any]:
    """
    Repair a bag whose writer was killed: complete its cut-short files, write metadata.yaml.

    This is what ``ros2 bag reindex`` and ``mcap recover`` do together. Every ``.mcap`` file
    of the directory without its summary is rewritten with what it holds up to its last
    complete chunk (see :func:`tiny_decoupling.bags.reader.read_messages`), so that readers
    which need the summary (the ``rosbags`` library, Foxglove's indexed reading) open it;
    then ``metadata.yaml`` is written from the files, replacing any there was. Run it only on
    a bag no writer is writing any more. Every file is written aside and renamed over the old
    one once complete: what cannot be written (a full or read-only disk) raises
    :class:`~tiny_decoupling.bags.bag_file.BagWriteError` and leaves the bag as it was; a file
    that is no MCAP file raises ValueError, before anything is written.
    Returns the new metadata, as :func:`tiny_decoupling.bags.reader.read_metadata` does.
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
    files = found_mcap_files(directory)
    # A file that is no MCAP file (its start overwritten, another format) holds nothing the
    # rewrite could keep: refused, and left as it is, before anything is written.
    for path in files:
        if not starts_as_mcap(path):
            raise ValueError(f'{path} is not an MCAP file (it does not start with the MCAP '
                             'magic): the bag is left as it is')
    metadata = reconstruct_metadata(directory, files)
    for path in files:
        if not _is_complete(path):
            _recover_file(path, metadata)
    write_replacing(
        directory / METADATA_FILE, dump_yaml({'rosbag2_bagfile_information': metadata}))
    return metadata
