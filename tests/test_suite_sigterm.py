"""A suite cut by SIGTERM says so: a run inside the test process is not stopped as if by an
operator (and then failed on its cycle count); the test run ends as an interrupt."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

PROBE = """
import os, signal

from ehss_rt.config import load_config
from ehss_rt.runner import run


def sigterm_at_cycle_200(k):
    if k == 200:  # inside the loop: what a CI timeout's SIGTERM meets
        os.kill(os.getpid(), signal.SIGTERM)


def test_a_long_run_in_process():
    cfg = load_config(None, ["loop.duration_s=5", "record.enabled=false",
                             "loop.priority=0", "loop.mlockall=false"])
    result = run(cfg, work_injector=sigterm_at_cycle_200)
    assert result.stats.cycles == 5000, "stopped early"
"""


def test_sigterm_to_the_test_process_cuts_the_run_and_says_so(tmp_path: Path) -> None:
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = dict(os.environ, PYTHONPATH=str(TESTS))
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           "-p", "conftest", "test_probe.py"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert "KeyboardInterrupt: SIGTERM: the test run was cut" in out, out[-3000:]
    assert "stopped early" not in out and "1 failed" not in out, out[-3000:]
    assert proc.returncode == 2, out[-3000:]  # pytest's "interrupted"
