"""Fixtures of the console tests (see live_console.py)."""

from live_console import browser, live_run  # noqa: F401  (pytest fixtures)
