"""
The bag layer's former single module, for importers that have not named the new ones yet.

Writing is :mod:`tiny_decoupling.bags.writer`, reading :mod:`tiny_decoupling.bags.reader`;
this module goes once nothing imports it.
"""

from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.bags.writer import BagWriter

__all__ = ['BagWriter', 'read_messages', 'read_metadata']
