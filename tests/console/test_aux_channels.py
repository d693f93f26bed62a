"""The console lists the run's auxiliary channels (core/daq.py) with the signal table's."""

from __future__ import annotations

from live_console import LiveRun

from ehss_rt.core.signals import LIVE_CHANNELS


def test_the_console_lists_and_streams_the_runs_auxiliary_channels(tmp_path):
    run = LiveRun(tmp_path, clock="real", rate_hz=200.0, duration_s=2.0,
                  extra=["--set", 'sensor.aux=[{name="p1_pa"}, {name="p2_pa"}]'])
    status = run.wait_for(lambda s: s["state"] == "running", what="running")
    assert status["channels"] == [*LIVE_CHANNELS, "p1_pa", "p2_pa"]
    assert {"p1_pa", "p2_pa", "force_n", "load_pressure_pa", "aux_status"} <= set(
        status["columns"])
    run.finish()
