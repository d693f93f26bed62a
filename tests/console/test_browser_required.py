"""CI must not pass with the browser tests skipped: with EHSS_RT_REQUIRE_BROWSER=1 (set by
.ci/run) a missing chromium fails them; without it they skip with the reason."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

PROBE = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
from live_console import browser  # noqa: F401


def test_needs_the_browser(browser):
    pass
"""


def _run_without_a_browser(tmp_path: Path, require: bool) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = {k: v for k, v in os.environ.items() if k != "EHSS_RT_REQUIRE_BROWSER"}
    env["PATH"] = str(tmp_path)  # no chromium on it
    if require:
        env["EHSS_RT_REQUIRE_BROWSER"] = "1"
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           "test_probe.py"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)


def test_a_missing_browser_skips_outside_ci(tmp_path: Path) -> None:
    proc = _run_without_a_browser(tmp_path, require=False)
    assert proc.returncode == 0 and "1 skipped" in proc.stdout, proc.stdout[-2000:]


def test_a_missing_browser_fails_where_it_is_required(tmp_path: Path) -> None:
    proc = _run_without_a_browser(tmp_path, require=True)
    assert proc.returncode == 1 and "1 error" in proc.stdout, proc.stdout[-2000:]
    assert "EHSS_RT_REQUIRE_BROWSER=1 requires it" in proc.stdout
