"""The loop on the simulated plant: determinism, cycle accounting, trips, crash safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from ehss_rt.drivers.base import PositionSample
from ehss_rt.drivers.sim import SimPlant

from ehss_rt.config import load_config
from ehss_rt.control import SuperTwisting
from ehss_rt.core.recorder import read_header, read_recording
from ehss_rt.core.safety import DONE, RUNNING, TRIPPED
from ehss_rt.core.signals import COLUMNS
from ehss_rt.runner import run

# For tests about something else than timing: a loaded CI machine must not end them early.
LENIENT_OVERRUNS = ["--set", "loop.overrun_max_consecutive=1000000",
                    "--set", "loop.overrun_max_total=1000000"]

TIMING_COLUMNS = {"read_us", "control_us", "safety_us", "write_us", "record_us", "tet_us",
                  "wake_latency_us", "sample_age_us"}


def _cfg(*sets: str) -> dict:
    return load_config(None, ["loop.clock=virtual", "loop.duration_s=3.0", *sets])


def test_same_config_twice_on_the_virtual_clock_gives_identical_recordings(tmp_path: Path):
    a, b = tmp_path / "a.ehrec", tmp_path / "b.ehrec"
    run(_cfg(), record_path=a)
    run(_cfg(), record_path=b)
    ha, da = read_recording(a)
    hb, db = read_recording(b)
    assert da.shape == db.shape == (3000, len(COLUMNS))
    control = [i for i, name in enumerate(COLUMNS) if name not in TIMING_COLUMNS]
    # Bitwise: NaN (no reference before enable) must match NaN too.
    assert da[:, control].tobytes() == db[:, control].tobytes()
    assert ha["config"] == hb["config"]


def test_a_different_config_gives_a_different_recording(tmp_path: Path):
    a, b = tmp_path / "a.ehrec", tmp_path / "b.ehrec"
    run(_cfg(), record_path=a)
    run(_cfg("disturbance.amplitude_v=0.2"), record_path=b)
    pos = COLUMNS.index("position_m")
    assert not np.array_equal(read_recording(a)[1][:, pos], read_recording(b)[1][:, pos])


def test_recording_header_holds_config_versions_and_rt_status(tmp_path: Path):
    path = tmp_path / "r.ehrec"
    run(_cfg(), record_path=path)
    header, _ = read_recording(path)
    assert header["config"]["controller"]["kind"] == "sta_do"
    assert header["versions"]["numpy"] == np.__version__
    assert set(header["rt_status"]) == {"sched_fifo", "affinity", "mlockall", "gc",
                                        "cpu_dma_latency", "kernel_preemption"}


def test_valve_stays_disabled_until_the_sensor_is_healthy_then_ramps_in(tmp_path: Path):
    path = tmp_path / "r.ehrec"
    run(_cfg("safety.startup_healthy_cycles=25", "safety.startup_ramp_s=0.1"), record_path=path)
    header, data = read_recording(path)
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    enable_cycle = int(np.argmax(col["state"] == RUNNING))
    assert enable_cycle == 24  # the 25th healthy sample enables; commands from the next cycle
    first_live = enable_cycle + 1
    assert np.all(col["u_applied_v"][:first_live] == 0.0)
    assert np.all(np.isnan(col["reference_m"][:enable_cycle]))
    # ramp-in: the applied command never exceeds the ramp fraction of the controller's
    ramp = np.clip(np.arange(1, 101) / 100.0, 0, 1)
    seg = slice(first_live, first_live + 100)
    assert np.all(np.abs(col["u_applied_v"][seg]) <= ramp * np.abs(col["u_cmd_v"][seg]) + 1e-12)


def test_position_limit_trips_to_safe_and_records_a_tail(tmp_path: Path):
    path = tmp_path / "r.ehrec"
    # A soft limit the step will cross: the load starts at 0.05 m and is sent to 0.15 m.
    result = run(_cfg("safety.position_max_m=0.08", "safety.tail_s=0.2", "loop.duration_s=6"),
                 record_path=path)
    assert result.trip is not None and result.trip["kind"] == "position_limit"
    header, data = read_recording(path)
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    trip_cycle = result.trip["cycle"]
    tripped = col["state"] == TRIPPED
    assert int(np.argmax(tripped)) == trip_cycle
    assert np.all(col["u_applied_v"][tripped] == 0.0)
    assert tripped.sum() == 200 + 1  # the trip cycle and a 0.2 s tail
    assert col["position_m"][trip_cycle] > 0.08 >= col["position_m"][trip_cycle - 1]
    assert result.rows_recorded == result.stats.cycles


def test_nan_from_the_controller_trips(tmp_path: Path):
    import ehss_rt.control as control

    cfg = _cfg()
    real = control.make_controller

    class Broken:
        s = velocity_est_mps = rho_hat = 0.0

        def __init__(self) -> None:
            self.n = 0

        def reset(self) -> None:
            pass

        def step(self, reference_m: float, position_m: float, velocity_mps: float,
                 periods: int) -> float:
            self.n += 1
            return float("nan") if self.n > 50 else 1.0

    control.make_controller = lambda *a, **k: Broken()  # type: ignore[assignment]
    try:
        result = run(cfg, record_path=tmp_path / "r.ehrec")
    finally:
        control.make_controller = real
    assert result.trip is not None and result.trip["kind"] == "not_finite"


def test_real_clock_accounts_for_every_cycle(tmp_path: Path):
    path = tmp_path / "r.ehrec"
    cfg = load_config(None, ["loop.clock=real", "loop.duration_s=2.0",
                             "loop.overrun_max_consecutive=1000000",
                             "loop.overrun_max_total=1000000"])
    result = run(cfg, record_path=path)
    stats = result.stats
    assert stats.cycles + stats.skipped == result.periods_elapsed == result.cycles_planned
    assert result.cycles_planned == 2000  # 2 s at 1 kHz; no trip: every period accounted
    assert result.rows_recorded == stats.cycles
    header, data = read_recording(path)
    t = data[:, header["columns"].index("t_s")]
    assert np.all(np.diff(t) > 0)  # on the time grid, skipped periods leave gaps, never go back
    grid = t * 1000.0
    assert np.allclose(grid, np.round(grid), atol=1e-6)


def test_overrun_storm_trips_with_overrun(tmp_path: Path):
    cfg = load_config(None, ["loop.clock=real", "loop.duration_s=2.0",
                             "loop.overrun_startup_cycles=0", "loop.overrun_max_consecutive=3"])

    def storm(k: int) -> None:
        if k >= 200:
            end = time.perf_counter() + 0.003  # 3 ms of work in a 1 ms period
            while time.perf_counter() < end:
                pass

    result = run(cfg, record_path=tmp_path / "r.ehrec", work_injector=storm)
    assert result.trip is not None and result.trip["kind"] == "overrun"
    assert result.trip["cycle"] >= 200


CHILD = """
import sys
from ehss_rt.config import load_config
from ehss_rt.runner import run
cfg = load_config(None, ["loop.clock=real", "loop.duration_s=60", "loop.priority=0",
                         "loop.overrun_max_consecutive=1000000", "loop.overrun_max_total=1000000"])
run(cfg, record_path=sys.argv[1])
"""


def test_kill_9_mid_run_leaves_a_readable_recording_up_to_the_kill(tmp_path: Path):
    path = tmp_path / "killed.ehrec"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 200_000):
        time.sleep(0.05)
    time.sleep(1.0)
    # What is on disk just before the kill: all of it must still be there afterwards.
    header = read_header(path)
    row_bytes = 8 * len(header["columns"])
    rows_before_kill = (path.stat().st_size - header["data_offset"]) // row_bytes
    proc.send_signal(signal.SIGKILL)
    killed_at = time.monotonic()
    proc.wait()
    # The writer process drains what was published, then the file stops growing.
    size = -1
    while path.stat().st_size != size and time.monotonic() - killed_at < 10:
        size = path.stat().st_size
        time.sleep(0.3)
    header, data = read_recording(path)
    cycles = data[:, header["columns"].index("cycle")]
    assert np.all(np.diff(cycles) >= 1)  # every row whole and in order
    # Nothing written before the kill is lost, and the writer went on draining the ring after
    # the loop died (rows published since its last flush: 20 ms at 1 kHz; > 0 unless the
    # machine stalled the loop for that whole flush interval right before the kill). How
    # close to the kill the file ends, exactly, is tests/test_recorder.py's SIGKILL test,
    # whose producer reports every row it publishes.
    assert len(cycles) >= rows_before_kill > 1000


def test_sigterm_stops_with_a_ramp_and_exits_0(tmp_path: Path):
    path = tmp_path / "term.ehrec"
    proc = subprocess.Popen([sys.executable, "-m", "ehss_rt.cli", "run", "--quiet", "--json",
                             "--no-plot", "--duration", "60", "--record", str(path),
                             "--set", "loop.priority=0", *LENIENT_OVERRUNS], cwd=tmp_path,
                            stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 300_000):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0
    summary = json.loads(out)
    assert summary["stopped_by_operator"] is True and summary["trip"] is None
    header, data = read_recording(path)
    col = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert col["state"][-1] == DONE
    assert col["u_applied_v"][-1] == 0.0
    assert len(col["t_s"]) == summary["rows_recorded"] == summary["cycles"]


@pytest.mark.parametrize("kind", ["sta", "ntsm", "pid"])
def test_every_controller_runs_in_the_loop(kind: str, tmp_path: Path):
    result = run(_cfg(f"controller.kind={kind}"), record_path=tmp_path / "r.ehrec")
    assert result.trip is None
    assert result.stats.cycles == 3000
    _ = os.path.getsize(tmp_path / "r.ehrec")


def test_two_stops_in_one_cycle_go_safe_at_once(tmp_path: Path):
    from ehss_rt import runner

    def double_stop(k: int) -> None:
        if k == 500:
            runner.STOP.count += 2  # two Ctrl-C before the loop saw the first

    base = runner.STOP.count
    try:
        result = run(_cfg(), record_path=tmp_path / "r.ehrec", work_injector=double_stop,
                     stop_baseline=base)
    finally:
        runner.STOP.count = base
    header, data = read_recording(tmp_path / "r.ehrec")
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert cols["cycle"][-1] == 500  # no ramp-out: that cycle was the last
    assert cols["state"][-1] == DONE and cols["u_applied_v"][-1] == 0.0
    assert result.stopped_by_operator


def test_a_stop_before_the_first_cycle_never_enables_the_valve(tmp_path: Path):
    from ehss_rt import runner

    base = runner.STOP.count
    runner.STOP.count += 1  # Ctrl-C while the config loaded and the drivers opened
    try:
        result = run(_cfg("safety.startup_healthy_cycles=1"), record_path=tmp_path / "r.ehrec",
                     stop_baseline=base)
    finally:
        runner.STOP.count = base
    header, data = read_recording(tmp_path / "r.ehrec")
    state = data[:, header["columns"].index("state")]
    assert result.stats.cycles == 1 and state[-1] == DONE
    assert not np.any(state == RUNNING)


def test_a_late_wake_up_skips_and_stays_on_the_grid(tmp_path: Path):
    cfg = load_config(None, ["loop.clock=real", "loop.duration_s=0.5", "loop.priority=0",
                             "loop.overrun_max_consecutive=1000000",
                             "loop.overrun_max_total=1000000"])

    def stall(k: int) -> None:
        if k == 200:
            end = time.perf_counter() + 0.0035  # the next wake-up comes 2.5 periods late
            while time.perf_counter() < end:
                pass

    result = run(cfg, record_path=tmp_path / "r.ehrec", work_injector=stall)
    header, data = read_recording(tmp_path / "r.ehrec")
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert result.stats.skipped >= 2
    # A cycle never runs on a deadline more than a period old: a wake-up late by n periods
    # skips exactly n of them, and the cycle that runs carries its own deadline's time.
    gaps = np.diff(cols["cycle"]) - 1
    late_periods = np.floor(cols["wake_latency_us"][1:] / 1000.0)
    assert np.array_equal(gaps, late_periods)
    assert np.allclose(cols["t_s"], cols["cycle"] / 1000.0)
    after = cols["cycle"] > 200
    assert cols["cycle"][after][0] >= 203
    assert result.stats.cycles + result.stats.skipped == result.periods_elapsed == 500


def test_the_law_is_told_the_periods_a_stall_skipped(tmp_path: Path):
    """The STA's integrator grows by h k2 per period while s < 0 (Eq. 38): after the run it
    must hold every period since the enable cycle, the skipped ones too, not one per step."""
    cfg = load_config(None, ["loop.clock=real", "loop.duration_s=0.5", "loop.priority=0",
                             "loop.overrun_max_consecutive=1000000",
                             "loop.overrun_max_total=1000000"])

    def stall(k: int) -> None:
        if k == 200:
            end = time.perf_counter() + 0.0055  # the next wake-up comes 4.5 periods late
            while time.perf_counter() < end:
                pass

    law = SuperTwisting(4.7, 0.01, 1e-3)
    result = run(cfg, record_path=tmp_path / "r.ehrec", work_injector=stall, controller=law)
    header, data = read_recording(tmp_path / "r.ehrec")
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    running = np.flatnonzero(cols["state"] == RUNNING)
    enable, last = int(cols["cycle"][running[0]]), int(cols["cycle"][-1])
    stepped = cols["cycle"][running[1:]]  # the law is reset at the end of the enable cycle
    assert result.trip is None and last - enable - len(stepped) >= 4  # the stall's skips
    assert np.all(cols["s"][running[1:]] < 0.0)  # one sign: h k2 every period
    # 500 additions of h k2 (or fewer, and products): rounding well under 1e-12 relative
    assert law.v == pytest.approx(1e-3 * 0.01 * (last - enable), rel=1e-12)


# -- a driver with a bug: the loop trips on it, never a traceback exit 1 ---------------------

class BrokenPlant(SimPlant):
    """The simulated plant with a bug (as a short Modbus reply indexed with [0] was): the
    chosen method raises IndexError from ``AT_S`` of plant time on."""

    METHOD = "read"
    AT_S = 1.0
    made: list[BrokenPlant] = []

    def __init__(self, options: dict, cfg: dict) -> None:
        super().__init__(options, cfg)
        self.safe_calls = 0
        BrokenPlant.made.append(self)

    def _bug(self, method: str) -> None:
        if self.METHOD == method and self.sim.t_s >= self.AT_S:
            [][0]  # noqa: B018 - the bug

    def read(self) -> PositionSample:
        sample = super().read()
        self._bug("read")
        return sample

    def write(self, volts: float) -> bool:
        self._bug("write")
        return super().write(volts)

    def enable(self) -> None:
        self._bug("enable")
        super().enable()

    def safe(self) -> bool:
        self.safe_calls += 1
        return super().safe()


@pytest.fixture
def broken_plant(monkeypatch):  # type: ignore[no-untyped-def]
    """``ehss-rt run`` builds BrokenPlant wherever the config names the "sim" driver."""
    from ehss_rt import drivers

    real = drivers.load
    monkeypatch.setattr(drivers, "load",
                        lambda role, name: BrokenPlant if name == "sim" else real(role, name))
    BrokenPlant.made = []

    def configure(method: str, at_s: float) -> None:
        monkeypatch.setattr(BrokenPlant, "METHOD", method)
        monkeypatch.setattr(BrokenPlant, "AT_S", at_s)

    return configure


@pytest.mark.parametrize(("method", "at_s", "kind", "code"), [
    ("read", 1.0, "sensor_fault", 4),
    ("write", 1.0, "valve_fault", 5),
    ("enable", 0.0, "valve_fault", 5),  # the enable itself: the valve never goes live
])
def test_a_driver_that_raises_trips_with_its_roles_code_through_ehss_rt_run(
        broken_plant, capfd, tmp_path: Path, method: str, at_s: float, kind: str, code: int):
    from ehss_rt import cli

    broken_plant(method, at_s)
    rec = tmp_path / "r.ehrec"
    rc = cli.main(["run", "--clock", "virtual", "--duration", "3", "--json", "--no-plot",
                   "--record", str(rec)])
    out, err = capfd.readouterr()
    assert rc == code, err[-3000:]
    summary = json.loads(out)
    trip = summary["trip"]
    assert trip["kind"] == kind and trip["exit_code"] == code
    assert trip["detail"].startswith("IndexError: list index out of range (in BrokenPlant.")
    assert trip["valve_safe_confirmed"] is True and summary["valve_safe_confirmed"] is True
    assert any("IndexError" in e for e in summary["driver_errors"])
    # The traceback is in the log, not on the way out of the process.
    assert "event='driver.raised'" in err and "Traceback (most recent call last)" in err
    (plant,) = BrokenPlant.made
    assert plant.safe_calls >= 1 and not plant.sim.enabled and plant.sim.command_v == 0.0
    header, data = read_recording(rec)
    cols = {n: data[:, i] for i, n in enumerate(header["columns"])}
    assert summary["rows_recorded"] == summary["cycles"] == len(data)  # nothing lost
    tripped = cols["cycle"] >= trip["cycle"]
    assert np.all(cols["state"][tripped] == TRIPPED)
    assert np.all(cols["u_applied_v"][cols["cycle"] > trip["cycle"]] == 0.0)
    if method == "enable":
        assert np.all(cols["u_applied_v"] == 0.0)
    else:
        assert trip["t_s"] == pytest.approx(at_s, abs=0.0015)  # caught in its cycle


# -- names that say what they are -----------------------------------------------------------

class _SlowRecorder:
    """A recorder whose appender takes ``slow_us`` at cycle ``at``: the time shows up where
    the loop says it does."""

    def __init__(self, at: int, slow_us: float) -> None:
        self.rows: list[tuple] = []
        self.at, self.slow_us = at, slow_us

    def appender(self):  # type: ignore[no-untyped-def]
        def record(*row: float) -> None:
            self.rows.append(row)
            if row[1] == self.at:
                end = time.perf_counter() + self.slow_us * 1e-6
                while time.perf_counter() < end:
                    pass
        return record


def test_tet_is_wake_to_write_plus_the_previous_cycles_record_time():
    from ehss_rt.control import make_controller
    from ehss_rt.core import rt
    from ehss_rt.core.loop import Loop
    from ehss_rt.core.safety import Supervisor
    from ehss_rt.reference import make_reference

    cfg = _cfg("controller.do.b0=0.0078")
    plant = SimPlant(cfg["sensor"], cfg)
    recorder = _SlowRecorder(at=100, slow_us=3000.0)
    loop = Loop(clock=rt.VirtualClock(), sensor=plant, valve=plant,
                controller=make_controller(cfg["controller"], 1e-3, 10.0),
                reference=make_reference(cfg["reference"], ""),
                supervisor=Supervisor(cfg["safety"], 1e-3, plant), recorder=recorder,
                rate_hz=1000.0, duration_s=0.3, relative_reference=True,
                overrun_startup_cycles=0, overrun_max_consecutive=1 << 30,
                overrun_max_total=1 << 30)
    with plant:
        loop.run()
    data = np.array(recorder.rows)
    col = {n: data[:, i] for i, n in enumerate(COLUMNS)}
    phases = col["read_us"] + col["control_us"] + col["safety_us"] + col["write_us"]
    # tet_us = this cycle's wake-to-write (the sum of its phases) + the record_us column,
    # which is the previous cycle's record time.
    assert np.allclose(col["tet_us"], phases + col["record_us"], rtol=1e-9, atol=1e-3)
    assert col["record_us"][0] == 0.0
    assert col["record_us"][101] >= 3000.0 and col["tet_us"][101] >= 3000.0
    assert col["tet_us"][100] < 3000.0  # a row cannot hold its own record time
    assert loop.periods_elapsed == loop.n_cycles == 300


def test_a_tripped_run_reports_cycles_run_against_cycles_planned(tmp_path: Path):
    from ehss_rt.runner import format_summary, summarise

    cfg = _cfg("loop.duration_s=30", "safety.position_max_m=0.08", "safety.tail_s=0.1",
               "record.enabled=false")
    result = run(cfg)
    assert result.trip is not None
    summary = summarise(result, cfg, None)
    assert summary["cycles_planned"] == 30000
    assert summary["cycles"] == summary["periods_elapsed"] < 30000  # virtual: none skipped
    assert summary["simulated_s"] == pytest.approx(summary["cycles"] / 1000.0)
    line = next(li for li in format_summary(summary).splitlines() if "cycles run" in li)
    assert line.split()[-3:] == [str(summary["cycles"]), "/", "30000"], line
