"""Structured event log (structlog) for everything outside the cycle: start, real-time setup,
HIL server, trips, end. Never called from inside the loop.

Level from ``EHSS_RT_LOG`` (debug, info, warning, error; default warning), to stderr, so
``--json`` output on stdout stays clean.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import structlog

_configured = False


class _Renderer:
    """key=value on one line; a traceback (``exc_info=``) follows it as written, not as one
    escaped string."""

    def __init__(self) -> None:
        self.kv = structlog.processors.KeyValueRenderer(
            key_order=["timestamp", "level", "event"], sort_keys=False)

    def __call__(self, logger: Any, name: str, event_dict: dict[str, Any]) -> str:
        tb = event_dict.pop("exception", None)
        line = self.kv(logger, name, event_dict)
        return line if tb is None else f"{line}\n{tb.rstrip()}"


def configure(level: str | None = None) -> None:
    """(Re)configure; ``level`` None takes ``EHSS_RT_LOG``."""
    global _configured
    name = (level or os.environ.get("EHSS_RT_LOG", "warning")).upper()
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            _Renderer(),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(
            getattr(logging, name, logging.WARNING)),
        # sys.stderr looked up at each event, not once: a redirected stderr (a test's
        # capture, a daemon's log file) gets the events logged after the redirection.
        logger_factory=lambda *args: structlog.PrintLogger(sys.stderr),
        cache_logger_on_first_use=False,  # so that configure() applies to existing loggers
    )
    _configured = True


def get_logger(name: str = "ehss_rt") -> Any:
    if not _configured:
        configure()
    return structlog.get_logger(name)
