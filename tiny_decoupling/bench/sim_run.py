"""sim as a child process of a benchmark: run to its end, or stopped with the benchmark."""

import json
from pathlib import Path
import subprocess
import sys
from typing import Any, Dict, NamedTuple, Optional

# s a stopping sim may take to stop its nodes and close its bag before it is killed.
STOP_TIMEOUT = 60.0


class SimRun(NamedTuple):
    """What a run of sim left: its exit code, its stderr and its summary.json, if any."""

    exit_code: int
    errors: str
    summary: Optional[Dict[str, Any]]

    @property
    def last_error(self) -> str:
        """Return sim's last line on stderr (its reason, when it failed)."""
        lines = self.errors.strip().splitlines()
        return lines[-1] if lines else ''


def run_sim(params_file: str, duration: float, out: Path, environment: Dict[str, str],
            *options: str, timeout: float) -> SimRun:
    """
    Run ``sim`` for ``duration`` s of sim time into ``out``, ``timeout`` s of wall time at most.

    Interrupted (a stop signal's KeyboardInterrupt) or out of time, sim is asked to stop with
    SIGTERM, so that it stops its nodes and closes its bag (SIGKILL would leave both), and
    the exception goes on. ``options`` are more options of sim (``--in-process``).
    """
    process = subprocess.Popen(
        [sys.executable, '-m', 'tiny_decoupling.tools.sim', '--params-file', str(params_file),
         '--duration', repr(float(duration)), '--out', str(out), *options],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=environment)
    try:
        _, errors = process.communicate(timeout=timeout)
    except BaseException:
        process.terminate()
        try:
            process.communicate(timeout=STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
        raise
    summary = Path(out, 'summary.json')
    return SimRun(process.returncode, errors,
                  json.loads(summary.read_text()) if summary.is_file() else None)
