"""Bad input refused before anything moves (one line, exit 2); a limit crossed stops the
session safely; the stop rule; b0 never silently from the model on hardware; the paper's
Section 3 preset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from identify_helpers import run_cli

from ehss_rt.config import load_config
from ehss_rt.control.open_loop import DONE, STOPPED, OpenLoopTest
from ehss_rt.identify.data import load_test
from ehss_rt.identify.schedule import TestSpec, load_schedule, preset
from ehss_rt.identify.session import run_schedule
from ehss_rt.plant import FullPlant, load_params
from ehss_rt.schema import ConfigError


def _refused(proc, words: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


def test_schedule_that_would_leave_the_stroke_is_refused(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(
        "[identify]\nband_m = [0.01, 0.29]\nlookahead_s = 0.001\n"
        "[[test]]\nname = \"big\"\nkind = \"step\"\namplitude_v = 10.0\nduration_s = 2.0\n")
    proc = run_cli("identify", "--clock", "virtual", "--schedule", "s.toml",
                   "--record-dir", "rec", cwd=tmp_path)
    _refused(proc, "would leave the stroke")
    assert not (tmp_path / "rec").exists()  # nothing ran


@pytest.mark.parametrize("text, words", [
    ("[identify]\nband_m = [0.001, 0.2]\n[[test]]\nkind = \"step\"\namplitude_v = 1.0\n"
     "duration_s = 1.0\n", "leaves the soft limits"),
    ("[[test]]\nkind = \"step\"\namplitude_v = 12.0\nduration_s = 1.0\n", "u_max_v"),
    ("[[test]]\nkind = \"ramp\"\namplitude_v = 1.0\nduration_s = 1.0\n", "kind"),
    ("[[test]]\nkind = \"step\"\namplitude_v = 1.0\nduration_s = 1.0\nstart_m = 0.25\n",
     "outside the band"),
])
def test_bad_schedules_are_refused(tmp_path: Path, text: str, words: str) -> None:
    (tmp_path / "s.toml").write_text(text)
    _refused(run_cli("identify", "--dry-run", "--schedule", "s.toml", cwd=tmp_path), words)


@pytest.mark.parametrize("bound", ["beta=2e7:1e7", "beta=1e7:1e7", "beta=-1:5", "beta=x",
                                   "beta=0:1e7", "u_db=-0.1:1", "u_db=0:12", "f_c=-5:100"])
def test_empty_or_bad_bound_is_refused(tmp_path: Path, bound: str) -> None:
    fit = ["--fit", "beta,omega,b_l,i_fs,tau,u_db,f_c"]
    _refused(run_cli("identify", "--dry-run", *fit, "--bound", bound, cwd=tmp_path), "--bound")


def test_a_dead_band_and_friction_may_start_at_zero(tmp_path: Path) -> None:
    run_cli("identify", "--dry-run", "--fit", "beta,u_db,f_c", "--bound", "u_db=0:1",
            "--bound", "f_c=0:500", cwd=tmp_path, check=True)


def test_dry_run_shows_the_plan_and_moves_nothing(tmp_path: Path) -> None:
    proc = run_cli("identify", "--dry-run", "--record-dir", "rec", cwd=tmp_path, check=True)
    assert "step+5" in proc.stdout and "stop at" in proc.stdout and "uncut travel" in proc.stdout
    assert not (tmp_path / "rec").exists()
    out = json.loads(run_cli("identify", "--dry-run", "--json", cwd=tmp_path, check=True).stdout)
    plan = {p["name"]: p for p in out["plan"]}
    # the model's 5 V step would cross the middle third; the stop rule cuts it inside
    assert plan["step+5"]["leaves_band_uncut"] and plan["step+5"]["stop_at_s"] is not None
    assert 0.1 < plan["step+5"]["peak_m"][0] and plan["step+5"]["peak_m"][1] < 0.2


@pytest.fixture(scope="module")
def one_step(tmp_path_factory: pytest.TempPathFactory):
    """One real open-loop test recording on the simulated plant, and a closed-loop one."""
    d = tmp_path_factory.mktemp("recs")
    cfg = load_config(None, ["loop.clock=virtual", "disturbance.kind=none"])
    sched = load_schedule("default", 0.3, cfg["safety"])
    sched = type(sched)(**{**sched.__dict__, "tests": (TestSpec("s", "step", 2.0, 1.0),)})
    (good,) = run_schedule(cfg, sched, load_params(), d / "ok")
    slew = {**cfg, "safety": {**cfg["safety"], "slew_v_per_s": 20.0}}
    (slewed,) = run_schedule(slew, sched, load_params(), d / "slew")
    run_cli("run", "--clock", "virtual", "--duration", "1", "--no-plot", "--record",
            str(d / "closed.ehrec"), cwd=d, check=True)
    return d, good.recording, slewed.recording


def test_a_good_recording_loads(one_step) -> None:
    t = load_test(one_step[1])
    assert t.n > 500 and t.u_v[0] == 2.0 and abs(t.x0_m - 0.15) < 2e-3


def test_bad_recordings_are_refused(one_step) -> None:
    d, good, slewed = one_step
    short = d / "short.ehrec"
    raw = Path(good).read_bytes()
    short.write_bytes(raw[: len(raw) - (len(raw) - 4096) * 9 // 10])  # cut to its first part
    cases = [(d / "closed.ehrec", "not an open-loop"), (short, "too short"),
             (slewed, "saturated"), (d / "none.ehrec", "not found")]
    for path, words in cases:
        with pytest.raises(ConfigError, match=words):
            load_test(path)
        _refused(run_cli("identify", "--from", str(path), cwd=d), words)


def test_a_limit_crossed_stops_the_session_safely(tmp_path: Path) -> None:
    proc = run_cli("identify", "--clock", "virtual", "--json", "--record-dir", "rec", "--set",
                   "safety.velocity_max_mps=0.05", cwd=tmp_path, timeout=300)
    out = json.loads(proc.stdout)
    assert out["trip"]["kind"] == "velocity_limit" and proc.returncode == 3
    assert "parameters" not in out  # nothing fitted
    tripped = out["runs"][-1]
    assert tripped["test"] == "step+5" and len(out["runs"]) == 3  # no test after the trip
    _refused(run_cli("identify", "--from", tripped["recording"], cwd=tmp_path), "tripped")


def test_stop_rule_cuts_a_long_step_inside_the_band() -> None:
    p = load_params()
    plant = FullPlant(p, initial_position_m=0.15)
    law = OpenLoopTest([5.0] * 10_000, 0.15, 1e-3, stop_lo_m=0.1, stop_hi_m=0.2)
    phases, top = set(), 0.0
    for _ in range(law.max_cycles()):
        plant.step(law.step(0.0, plant.position_m), 1e-3)
        phases.add(law.phase)
        top = max(top, plant.position_m)
        if law.phase == DONE:
            break
    assert STOPPED in phases and law.phase == DONE
    assert 0.17 < top < 0.2 and law.stop_index < 1000


def test_b0_from_the_model_refused_on_hardware(tmp_path: Path) -> None:
    proc = run_cli("dry-run", "rig-modbus.toml", cwd=tmp_path, timeout=60)
    _refused(proc, "ehss-rt identify")


def test_paper_preset_reports_section_3_figures(tmp_path: Path) -> None:
    sched = preset("paper", 0.3, load_config()["safety"])
    assert [t.amplitude_v for t in sched.tests] == [5.0, 5.0]
    assert sched.tests[1].period_s == 10.0 and sched.tests[1].width_pct == 20.0
    proc = run_cli("identify", "--clock", "virtual", "--schedule", "paper", "--json",
                   "--out", "p.toml", "--no-plot", cwd=tmp_path, check=True, timeout=400)
    out = json.loads(proc.stdout)
    ps = out["paper_section3"]
    assert ps["paper"] == {"excitation_delay_s": 0.7751, "time_constant_s": 5.985}
    (m,) = ps["measured"]
    assert 0.0 < m["excitation_delay_s"] < m["time_constant_s"] < 1.0
    assert all(r["stopped_by_rule"] for r in out["runs"])  # both cut before the soft limits
    assert all(math.isfinite(f["nrmse"]) for f in out["fit"].values())


def _timing_columns(n: int, **given: list[float]) -> dict[str, np.ndarray]:
    cols = {name: np.zeros(n) for name in ("wake_latency_us", "read_us", "sample_age_us",
                                           "control_us", "safety_us", "write_us")}
    cols.update({name: np.asarray(v, dtype=float) for name, v in given.items()})
    return cols


def test_sample_and_command_times_come_from_the_recorded_io() -> None:
    """Written out from the loop's order (wake, read, control, safety, write) at 200 Hz: a
    polled read's sample is its age before the read's end, a value read during the previous
    cycle's write (FC 23) is older than a period, no age means half the read, and a wake-up
    later than a period keeps only what is past the grid it rejoined."""
    from ehss_rt.identify.data import _io_timing

    dt = 0.005
    t = np.array([0.0, 0.005, 0.010, 0.020])  # one period skipped before the last sample
    cols = _timing_columns(4, wake_latency_us=[10.0, 20.0, 30.0, 5040.0],
                           read_us=[400.0, 500.0, 600.0, 400.0],
                           sample_age_us=[200.0, 6000.0, 0.0, 100.0],
                           control_us=[10.0] * 4, safety_us=[5.0] * 4,
                           write_us=[300.0] * 4)
    time_s, delay_s = _io_timing(cols, 0, 4, dt, t)
    sampled = [0.0 + 10e-6 + 400e-6 - 200e-6,        # polled: age before the read's end
               0.005 + 20e-6 + 500e-6 - 6000e-6,     # FC 23: the previous cycle's reading
               0.010 + 30e-6 + 300e-6,               # no age: half the read
               0.020 + 40e-6 + 400e-6 - 100e-6]      # woke 5.04 ms late: 40 us past its grid
    arrival = [0.0 + 10e-6 + 400e-6 + 165e-6, 0.005 + 20e-6 + 500e-6 + 165e-6,
               0.010 + 30e-6 + 600e-6 + 165e-6, 0.020 + 40e-6 + 400e-6 + 165e-6]
    assert time_s == pytest.approx(np.array(sampled) - sampled[0], abs=1e-12)
    assert delay_s == pytest.approx(np.array(arrival) - np.array(sampled), abs=1e-12)
    assert delay_s[1] > dt  # the FC 23 command reaches the valve after the next sample
