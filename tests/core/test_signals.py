"""The signal table: one entry per recorded signal, its docs generated from it."""

from __future__ import annotations

from pathlib import Path

import pytest

from ehss_rt.core import signals
from ehss_rt.core.signals import COLUMNS, LIVE_CHANNELS, SIGNALS, UNITS, unit_of

DOCS = Path(__file__).resolve().parents[2] / "docs" / "signals.md"

# The unit a name's suffix promises (the project's naming rule: units in names).
SUFFIX_UNITS = {"_m": "m", "_v": "V", "_us": "us", "_s": "s", "_mps": "m/s"}


def test_docs_list_is_the_table():
    if not DOCS.is_file():
        pytest.skip("docs/ is not installed beside the tests")
    assert DOCS.read_text() == signals.markdown(), (
        "docs/signals.md is stale: python -m ehss_rt.core.signals > docs/signals.md")


def test_names_are_unique_and_kinds_known():
    assert len(set(COLUMNS)) == len(COLUMNS) == len(SIGNALS)
    assert all(s.kind in signals.KINDS for s in SIGNALS)


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
def test_unit_matches_the_name(sig):
    for suffix, unit in SUFFIX_UNITS.items():
        if sig.name.endswith(suffix):
            assert sig.unit == unit, f"{sig.name} is named in {unit} but declared {sig.unit!r}"


def test_live_channels_are_recorded_signals_in_table_order():
    assert set(LIVE_CHANNELS) <= set(COLUMNS)
    assert list(LIVE_CHANNELS) == [c for c in COLUMNS if c in LIVE_CHANNELS]
    assert "position_m" in LIVE_CHANNELS and "reference_m" in LIVE_CHANNELS


def test_unit_of_prefers_the_recording_header():
    assert unit_of({"position_m": "mm"}, "position_m") == "mm"  # what the file says
    assert unit_of(None, "position_m") == UNITS["position_m"] == "m"  # an older recording
    assert unit_of({}, "no_such_signal") == ""


def test_a_duplicate_or_unknown_kind_is_refused(monkeypatch):
    monkeypatch.setattr(signals, "SIGNALS", SIGNALS + (SIGNALS[0],))
    with pytest.raises(ValueError, match="duplicate signal name"):
        signals._check()
    monkeypatch.setattr(signals, "SIGNALS", (signals.Signal("x_m", "m", "guessed", ""),))
    with pytest.raises(ValueError, match="kind 'guessed'"):
        signals._check()
