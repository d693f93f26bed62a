"""The run's lifecycle stages, each on its own: configure opens nothing, activate releases all
it took when it fails, deactivate leaves the valve safe and releases everything, and a failure
inside the loop still ends in deactivate. What is held is read from /proc (descriptors, child
processes) and /dev/shm, and the valve's state from the simulated plant behind it, never from
the runner's own bookkeeping."""

from __future__ import annotations

import gc
import os
import signal
import socket
import sys
from multiprocessing import resource_tracker
from pathlib import Path

import pytest

from ehss_rt.config import ConfigError, load_config
from ehss_rt.console import ConsoleOptions
from ehss_rt.runner import Run, RunOptions, run


def _held() -> dict[str, object]:
    """What this process holds: descriptors (by target), children, mapped shared memory,
    the SIGTERM handler, the collector's state. Before 3.13 the first shared-memory block
    starts multiprocessing's resource tracker (a child and a pipe held for the life of the
    process): it is started first, so that it is part of every baseline."""
    if sys.version_info < (3, 13):
        resource_tracker.ensure_running()
    fds = set()
    for name in os.listdir("/proc/self/fd"):
        try:
            fds.add(os.readlink(f"/proc/self/fd/{name}"))
        except OSError:
            pass  # the descriptor listdir itself used
    kids = set()
    for task in os.listdir("/proc/self/task"):
        try:
            kids |= set(Path(f"/proc/self/task/{task}/children").read_text().split())
        except OSError:
            pass
    # Shared memory this process maps (/dev/shm itself is shared with every other process).
    shm = {line.split(None, 5)[-1] for line in Path("/proc/self/maps").read_text().splitlines()
           if "/dev/shm/" in line}
    return {"fds": fds, "children": kids, "shm": shm,
            "sigterm": signal.getsignal(signal.SIGTERM), "gc": (gc.isenabled(),
                                                                 gc.get_freeze_count())}


def _same(now: dict[str, object], before: dict[str, object]) -> None:
    for key, was in before.items():
        if isinstance(was, set):
            assert now[key] == was, (key, now[key] - was, was - now[key])  # type: ignore
        else:
            assert now[key] == was, key


def _cfg(tmp_path: Path, *sets: str) -> dict:
    return load_config(None, ["loop.clock=virtual", "loop.duration_s=0.2",
                              f"record.path={tmp_path / 'r.ehrec'}", *sets])


def _energise(stages: Run) -> None:
    """The valve live, as a driver left enabled would be: the stage under test must end it."""
    stages.valve.sim.enabled, stages.valve.sim.command_v = True, 3.0


def _valve_safe(stages: Run) -> bool:
    sim = stages.valve.sim
    return sim.command_v == 0.0 and not sim.enabled


def test_configure_builds_everything_and_opens_nothing(tmp_path: Path):
    before = _held()
    stages = Run.configure(_cfg(tmp_path), RunOptions(console=ConsoleOptions()))
    assert stages.loop.n_cycles == 200 and stages.path == tmp_path / "r.ehrec"
    _same(_held(), before)
    assert not stages.valve._opened and stages.recorder is None and stages.live is None
    assert not (tmp_path / "r.ehrec").exists()


@pytest.mark.parametrize(("sets", "options", "words"), [
    (("record.enabled=false",), RunOptions(console=ConsoleOptions()), "need the recording"),
    (("reference.kind=csv", "reference.file=absent.csv"), RunOptions(), "absent.csv"),
])
def test_a_bad_config_is_refused_in_configure_with_nothing_opened(tmp_path: Path, sets, options,
                                                                  words):
    before = _held()
    cfg = _cfg(tmp_path, *sets)
    with pytest.raises(ConfigError, match=words):
        Run.configure(cfg, options)
    _same(_held(), before)


def test_activate_takes_and_deactivate_releases_everything_and_leaves_the_valve_safe(
        tmp_path: Path):
    before = _held()
    stages = Run.configure(_cfg(tmp_path, "loop.gc_freeze=true"))
    stages.activate()
    during = _held()
    assert stages.valve._opened
    assert len(during["children"] - before["children"]) == 1  # the recorder's writer
    assert during["gc"] != before["gc"]  # frozen and disabled for the run
    _energise(stages)
    assert stages.deactivate() == 0  # no cycle ran: the recording is its header
    assert _valve_safe(stages) and not stages.valve._opened
    _same(_held(), before)
    assert stages.deactivate() == 0 and _held() == before  # idempotent


def test_activate_that_fails_releases_what_it_took_and_leaves_the_valve_safe(tmp_path: Path):
    # The console cannot listen (its port is taken): by then the drivers are open, the
    # real-time set-up done, the recorder's writer and the console's server started.
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        before = _held()
        stages = Run.configure(_cfg(tmp_path, "loop.gc_freeze=true"), RunOptions(
            console=ConsoleOptions(port=taken.getsockname()[1], token="t" * 24)))
        _energise(stages)
        with pytest.raises(ConfigError, match="console"):
            stages.activate()
        assert _valve_safe(stages) and not stages.valve._opened
        _same(_held(), before)
        assert stages.deactivate() == 0  # nothing left to release
    finally:
        taken.close()


def test_a_failure_inside_the_loop_still_deactivates(tmp_path: Path):
    seen: list[bool] = []
    plant: list = []

    def keep(sensor, valve):  # the hook fault injection uses: here it only looks
        plant.append(valve.sim)
        return sensor, valve

    def fail(k: int) -> None:
        if k == 100:
            seen.append(plant[0].enabled)  # live while the loop runs
            raise RuntimeError("a bug inside the cycle")

    before = _held()
    with pytest.raises(RuntimeError, match="a bug"):
        run(_cfg(tmp_path), work_injector=fail, wrap_drivers=keep)
    assert seen == [True]
    assert plant[0].command_v == 0.0 and not plant[0].enabled
    _same(_held(), before)
    # What was recorded before the failure is kept: 100 rows of 8-byte columns after the
    # header (the format in docs/recording.md: two text lines, then the data at data_offset).
    with open(tmp_path / "r.ehrec", "rb") as f:
        f.readline()
        import json

        header = json.loads(f.readline())
    size = (tmp_path / "r.ehrec").stat().st_size
    assert (size - header["data_offset"]) // (8 * header["ncols"]) >= 100


def test_summarise_reports_what_the_stages_did(tmp_path: Path):
    stages = Run.configure(_cfg(tmp_path))
    stages.activate()
    try:
        stages.execute()
    finally:
        rows = stages.deactivate()
    result = stages.summarise()
    assert result.rows_recorded == rows == result.stats.cycles == 200
    assert result.recording == str(tmp_path / "r.ehrec") and result.valve_safe_confirmed
    assert result.header["rt_status"] == result.rt_status
