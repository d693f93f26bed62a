"""The package imports from a source checkout: ``python -m pytest tests`` run from the
checkout's root puts ./ehss_rt ahead of any installed copy, and that copy must still find
ehss_rt.drivers and ehss_rt.config_data (the top-level drivers/ and config/ folders)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import ehss_rt.drivers.base, ehss_rt.drivers.crc16
from ehss_rt.resources import config_path
import ehss_rt.drivers
print(ehss_rt.__file__)
print(ehss_rt.drivers.__file__)
print(config_path("bench-sim.toml"))
"""


def test_the_checkout_imports_its_top_level_folders_without_an_install() -> None:
    # -S: no site-packages, so no install (plain or editable) can supply the two names; -c
    # puts the working directory, the checkout's root, first on sys.path, as `python -m` does.
    proc = subprocess.run([sys.executable, "-S", "-c", PROBE], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, env={"PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    package, drivers, bench = proc.stdout.split()
    assert Path(package) == ROOT / "ehss_rt" / "__init__.py"
    assert Path(drivers) == ROOT / "drivers" / "__init__.py"
    assert Path(bench) == ROOT / "config" / "bench-sim.toml"


def test_pytest_collects_from_the_checkout_root() -> None:
    """What contributors run, from the root, on a test module that imports the drivers: with
    site-packages on the path but its .pth files unread, so that an editable install's
    finder (which would map the two names itself) is not there, as with a plain install."""
    code = ("import site, sys; sys.path.extend(site.getsitepackages()); import pytest; "
            "sys.exit(pytest.main(['--collect-only', '-q', '-p', 'no:cacheprovider', "
            "'tests/drivers/test_registry.py']))")
    proc = subprocess.run([sys.executable, "-S", "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "test_registry.py::" in proc.stdout
