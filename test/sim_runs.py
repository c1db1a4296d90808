"""
``sim`` run by the tests in their own process, for tests that are not about its process.

:func:`sim_main` is sim's command line, parsed and checked by its ``main``, with everything
``main`` does but the figures, which take most of a short run's time and are tested apart
(test_sim, test_analysis). The nodes run as sim runs them: composed with --in-process,
else as processes of their own. The stop signals' handlers that sim installs are put back
afterwards, so that the test process keeps its own. What sim prints goes where the test's
goes: a test that reads it takes it with ``capfd`` (rclpy's executor wants a real file
descriptor behind sys.stderr, which ``capsys`` does not give).
"""

from contextlib import contextmanager
import json
from pathlib import Path
import signal
from typing import Any, Dict, Iterator

# Imported with the test module, not by the first run: a run inside a test that takes a
# snapshot of sys.modules (pytester) would have them, and numpy with them, unloaded after it.
from tiny_decoupling.tools import plot, sim

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextmanager
def without_figures() -> Iterator[None]:
    """Have sim make no figures, and give back the signal handlers it takes."""
    handlers = {number: signal.getsignal(number) for number in STOP_SIGNALS}
    make_figures = plot.make_figures
    plot.make_figures = lambda *_, **__: []
    try:
        yield
    finally:
        plot.make_figures = make_figures
        for number, handler in handlers.items():
            signal.signal(number, handler)


def sim_main(params_file, duration, out, *options) -> int:
    """Run sim's main on these arguments, without figures; return its exit code."""
    with without_figures():
        return sim.main(['--params-file', str(params_file), '--duration', str(duration),
                         '--out', str(out), *options])


def sim_summary(params_file, duration, out, *options) -> Dict[str, Any]:
    """Run sim as :func:`sim_main`, assert it succeeded, and return its summary.json."""
    code = sim_main(params_file, duration, out, *options)
    assert code == 0, "sim failed: see the test's captured stderr"
    return json.loads((Path(out) / 'summary.json').read_text())
