"""The loop's end of the mailbox, as the loop calls it: shared by the mailbox tests of the core
and of the console (imported as a top-level module: tests/ is on the path, as for
ivp_reference)."""

from __future__ import annotations

from typing import Any


def serve(box: Any, k: int, state: int) -> int:
    """Call the mailbox as the loop does (cycle after cycle while the request byte differs
    from the one it returned), from cycle ``k``; returns the request seen."""
    seen = -1
    while seen != box.view[0]:
        seen, _ = box.service(k, k * 0.001, state)
        k += 1
    return seen
