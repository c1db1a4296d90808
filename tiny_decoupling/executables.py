"""
The entry points of the package's executables: setup.py installs one per EXECUTABLES row.

Each handles the stop signals before it imports its module, which takes most of a second
(rclpy, numpy), so that Ctrl-C or a supervisor's SIGTERM then ends it quietly too
(:func:`~tiny_decoupling.nodes.lifetime.stop_while_starting`); its ``main()`` then takes
them over. ``python -m tiny_decoupling.executables NAME [ARGUMENTS]`` runs one as its entry
point does, as sim starts its nodes.
"""

import importlib
import sys
from typing import Callable

from tiny_decoupling import EXECUTABLES
from tiny_decoupling.nodes.lifetime import stop_while_starting


def run(name: str) -> int:
    """Run executable ``name`` (a key of EXECUTABLES); return its exit code."""
    stop_while_starting(name)
    return importlib.import_module(EXECUTABLES[name]).main()


def __getattr__(name: str) -> Callable[[], int]:
    """Return the entry point of executable ``name``: ``plant_node`` runs the plant."""
    if name not in EXECUTABLES:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return lambda: run(name)


if __name__ == '__main__':
    if len(sys.argv) < 2 or sys.argv[1] not in EXECUTABLES:
        sys.exit('usage: python -m tiny_decoupling.executables NAME [ARGUMENTS]; NAME one of '
                 f'{", ".join(EXECUTABLES)}')
    sys.argv[:2] = [sys.argv[1]]
    sys.exit(run(sys.argv[0]))
