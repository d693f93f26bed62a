from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest


def run_cli(*args: str, cwd: Path, timeout: float = 240.0,
            check: bool = False) -> subprocess.CompletedProcess[str]:
    """``ehss-rt ARGS`` as a new process, the way a user runs it."""
    proc = subprocess.run([sys.executable, "-m", "ehss_rt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"ehss-rt {' '.join(args)} -> {proc.returncode}\n{proc.stderr}")
    return proc


@pytest.fixture
def cli(tmp_path: Path):  # type: ignore[no-untyped-def]
    def _run(*args: str, **kw: object) -> subprocess.CompletedProcess[str]:
        return run_cli(*args, cwd=tmp_path, **kw)  # type: ignore[arg-type]

    return _run


def _cut(signum: int, frame: object) -> None:
    """SIGTERM to the test process (a CI timeout): say so and end the run as an interrupt,
    so that a loop running inside a test stops (valve safe) and no test is judged on it."""
    raise KeyboardInterrupt("SIGTERM: the test run was cut (a timeout?)")


def pytest_configure(config: pytest.Config) -> None:
    # Claimed here, so that ehss_rt.runner.run() inside a test does not take it as an
    # operator stop (it installs its stop handlers only over the default).
    signal.signal(signal.SIGTERM, _cut)
