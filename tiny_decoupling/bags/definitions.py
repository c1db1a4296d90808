"""
Message definitions and type hashes of ROS interface types, as rosbag2 stores them.

They come from the ``.msg``, ``.idl`` and ``.json`` files the message packages install under
``<prefix>/share/<package>/msg/``, not from a ROS package.
"""

import functools
import json
import os
from pathlib import Path
import re
import sys
from typing import List, Optional, Tuple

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


def _prefixes() -> List[Path]:
    """List the install prefixes to search, AMENT_PREFIX_PATH first, then sys.prefix."""
    entries = [e for e in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if e]
    entries.append(sys.prefix)
    prefixes = []
    for entry in entries:
        path = Path(entry)
        if path not in prefixes:
            prefixes.append(path)
    return prefixes


def _interface_file(package: str, namespace: str, name: str, extension: str) -> Optional[Path]:
    """Find ``<prefix>/share/<package>/<namespace>/<name><extension>`` in the first prefix."""
    for prefix in _prefixes():
        path = prefix / 'share' / package / namespace / f'{name}{extension}'
        if path.is_file():
            return path
    return None


def split_type_name(type_name: str) -> Tuple[str, str, str]:
    """Split 'pkg/msg/Type' or 'pkg/Type' into (package, namespace, name), or raise ValueError."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise ValueError(f'not a ROS interface type name: {type_name!r}')
    package, namespace, name = match.groups()
    return package, namespace or 'msg', name


@functools.lru_cache(maxsize=None)
def canonical_type_name(type_name: str) -> str:
    """
    Name a message type as rosbag2 reads it: ``pkg/Type`` (the old way) is ``pkg/msg/Type``.

    rosbag2_cpp's ``extract_type_identifier`` takes an empty middle module for ``msg``; every
    other name is returned as it is.
    """
    parts = type_name.split('/')
    if len(parts) == 2 and all(parts):
        return f'{parts[0]}/msg/{parts[1]}'
    return type_name


@functools.lru_cache(maxsize=None)
def _interface_text(type_name: str, extension: str) -> Tuple[str, str]:
    """Return (text, package) of the installed interface file of ``type_name``."""
    package, namespace, name = split_type_name(type_name)
    path = _interface_file(package, namespace, name, extension)
    if path is None:
        raise LookupError(
            f'no {extension} file for {type_name} in any of '
            f'{", ".join(str(p / "share") for p in _prefixes())}')
    return path.read_text(encoding='utf-8'), package


def _dependencies(text: str, package: str, extension: str) -> List[str]:
    """List the types a definition refers to, sorted as rosbag2's std::set sorts them."""
    if extension == '.idl':
        return sorted(set(_IDL_INCLUDE.findall(text)))
    found = set()
    for field_type in _MSG_FIELD_TYPE.findall(text):
        if field_type in _PRIMITIVE_TYPES:
            continue
        found.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(found)


def _full_text(type_name: str, extension: str) -> str:
    """Concatenate a definition with the definitions it depends on, depth first, each once."""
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
    Return the ``ros2msg`` schema text of a message type (``'nav_msgs/msg/Odometry'``).

    The text of each nested type follows; LookupError if a ``.msg`` file is not installed.
    """
    return _full_text(type_name, '.msg')


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """
    Return the RIHS01 type description hash of an interface type from its installed JSON.

    LookupError if the type description JSON is not installed or does not list the type.
    """
    package, namespace, name = split_type_name(type_name)
    path = _interface_file(package, namespace, name, '.json')
    if path is None:
        raise LookupError(f'no type description JSON for {type_name}')
    full_name = f'{package}/{namespace}/{name}'
    for entry in json.loads(path.read_text(encoding='utf-8')).get('type_hashes', []):
        if entry.get('type_name') == full_name:
            return entry['hash_string']
    raise LookupError(f'{path} holds no hash for {full_name}')
