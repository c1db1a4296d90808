"""
The layout of a rosbag2 (Jazzy) MCAP bag: its names and the metadata that describes it.

A bag is a directory holding ``metadata.yaml`` and ``<name>_0.mcap`` (``<name>`` is the
directory's own name), ``<name>_1.mcap``, ... once it is split. The bag metadata (the body
of ``metadata.yaml``, version 9) is also in a ``rosbag2`` Metadata record of every file.
"""

from typing import Any, Dict, List, Mapping, Optional

import yaml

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
# Suffix of a file being rewritten by reindex(); not matched by the '*.mcap' of a bag.
RECOVERING_SUFFIX = '.partial'
# The file in which a bag being written holds room on its disk for its ending.
RESERVE_FILE = '.reserve'

# libyaml's dumper and loader when PyYAML has them: a split bag writes its metadata into
# every file, and reading a bag reads it back from each (ten times faster than pure Python).
_SAFE_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
_SAFE_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def dump_yaml(data: Any) -> str:
    """Write ``data`` as rosbag2 writes its metadata: block style, in the order given."""
    return yaml.dump(
        data, Dumper=_SAFE_DUMPER, default_flow_style=False, sort_keys=False,
        allow_unicode=True)


def load_yaml(text: Any) -> Any:
    """Read YAML (a string or a stream) as ``yaml.safe_load`` does; raise yaml.YAMLError."""
    return yaml.load(text, Loader=_SAFE_LOADER)


def metadata_record(metadata: Dict[str, Any]) -> Dict[str, str]:
    """Return the contents of the ``rosbag2`` Metadata record of a file of the bag."""
    return {SERIALIZED_METADATA_KEY: dump_yaml(metadata)}


def topic_entry(name: str, type_name: str, serialization_format: str,
                offered_qos_profiles: List[Dict[str, Any]], type_description_hash: str,
                message_count: int) -> Dict[str, Any]:
    """Return a topic's entry of ``topics_with_message_count``."""
    return {
        'topic_metadata': {
            'name': name,
            'type': type_name,
            'serialization_format': serialization_format,
            'offered_qos_profiles': offered_qos_profiles,
            'type_description_hash': type_description_hash,
        },
        'message_count': message_count,
    }


def file_entry(path: str, first: Optional[int], last: Optional[int],
               message_count: int) -> Dict[str, Any]:
    """
    Return a file's entry of ``files``.

    ``path`` is relative to the bag directory; ``first`` and ``last`` are the log times (ns)
    of its first and last message, None if it holds none.
    """
    start = first if first is not None else 0
    end = last if last is not None else start
    return {
        'path': path,
        'starting_time': {'nanoseconds_since_epoch': start},
        'duration': {'nanoseconds': end - start},
        'message_count': message_count,
    }


def bag_metadata(files: List[Dict[str, Any]], topics: List[Dict[str, Any]],
                 custom_data: Optional[Mapping[str, str]], ros_distro: str) -> Dict[str, Any]:
    """
    Return the bag metadata (the body of ``metadata.yaml``) of the bag's files and topics.

    ``files`` are the entries of :func:`file_entry` in split order, ``topics`` those of
    :func:`topic_entry`.
    """
    with_messages = [f for f in files if f['message_count']]
    start = min((f['starting_time']['nanoseconds_since_epoch'] for f in with_messages), default=0)
    end = max((f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds']
               for f in with_messages), default=start)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['message_count'] for f in files),
        'topics_with_message_count': topics,
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': files,
        'custom_data': custom_data,
        'ros_distro': ros_distro,
    }
