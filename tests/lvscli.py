"""The tests' one way to run the command line, as a user does: ``python -m lvs.cli.app ARGS`` in a
subprocess (the repository on PYTHONPATH, so it also runs from another working directory), and the
check every bad input gets: exit code 2 and one line on stderr that names the problem."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def lvs(*args, timeout=900, cwd=None, env=None):
    """Run ``lvs ARGS`` (each argument str()-ed) and return the finished process, output captured."""
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return subprocess.run([sys.executable, "-m", "lvs.cli.app", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def one_line_exit2(r, needle=None):
    """Assert ``r`` failed as bad input: exit 2, no traceback, one stderr line (containing ``needle``)."""
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = [line for line in r.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle is None or needle in lines[0], (needle, lines[0])
    return lines[0]
