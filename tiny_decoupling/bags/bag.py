"""The bag layer's former module, until its importers name bags.reader and bags.writer."""

from tiny_decoupling.bags.reader import read_messages, read_metadata
from tiny_decoupling.bags.writer import BagWriter

__all__ = ['BagWriter', 'read_messages', 'read_metadata']
