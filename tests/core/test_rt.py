"""Real-time setup: /dev/cpu_dma_latency held for the run and released after, reported when it
cannot be had; side processes pinned off the loop's CPU. No durations are asserted."""

from __future__ import annotations

import os
import struct
from pathlib import Path
from types import SimpleNamespace

import pytest

from ehss_rt.config import load_config
from ehss_rt.core import rt, sidecar
from ehss_rt.core.recorder import Recorder
from ehss_rt.runner import run
from ehss_rt.status import start_status_process

DEVICE = "/dev/cpu_dma_latency"
# A loaded machine's overruns must not end these runs before the probe has looked.
LENIENT = ("loop.overrun_max_consecutive=1000000", "loop.overrun_max_total=1000000")
TWO_CPUS = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")


def _fds_on(path: str) -> list[int]:
    """This process's descriptors open on ``path`` (from /proc, not from rt's own state)."""
    held = []
    for name in os.listdir("/proc/self/fd"):
        try:
            if os.readlink(f"/proc/self/fd/{name}") == path:
                held.append(int(name))
        except OSError:
            pass  # the descriptor listdir itself used
    return held


@pytest.fixture
def fake_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A plain file in the device's place: what was written, and whether it is held open,
    can be read back on any machine (the real device needs root)."""
    path = tmp_path / "cpu_dma_latency"
    path.write_bytes(b"")
    monkeypatch.setattr(rt, "CPU_DMA_LATENCY_PATH", str(path))
    return path


def test_setup_writes_a_32_bit_zero_holds_it_and_restore_releases(fake_device: Path):
    status = rt.setup(0, -1, False, False, dma_latency=True)
    try:
        assert status.steps["cpu_dma_latency"].startswith("ok")
        # The kernel reads exactly one native s32: 0 us, no C-state exit latency allowed.
        assert fake_device.read_bytes() == struct.pack("=i", 0)
        assert len(_fds_on(str(fake_device))) == 1
    finally:
        rt.restore(status)
    assert _fds_on(str(fake_device)) == []
    rt.restore(status)  # idempotent: nothing left to close


def test_unavailable_device_is_reported_and_the_rest_still_runs(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(rt, "CPU_DMA_LATENCY_PATH", str(tmp_path / "absent"))
    status = rt.setup(0, -1, False, True, dma_latency=True)
    try:
        assert status.steps["cpu_dma_latency"].startswith("not obtained")
        assert "No such file" in status.steps["cpu_dma_latency"]
        assert status.steps["gc"].startswith("ok")
    finally:
        rt.restore(status)


def test_not_requested_opens_nothing(fake_device: Path):
    status = rt.setup(0, -1, False, False, dma_latency=False)
    assert status.steps["cpu_dma_latency"] == "not requested"
    assert _fds_on(str(fake_device)) == []
    rt.restore(status)


def _held_during_run(cfg: dict, path: str) -> tuple[list[bool], dict]:
    seen: list[bool] = []

    def probe(k: int) -> None:  # inside the cycle: is the request held right now?
        if k % 10 == 5:  # every tenth cycle (a stalled machine may skip some numbers)
            seen.append(bool(_fds_on(path)))

    result = run(cfg, work_injector=probe)
    return seen, result.rt_status


def test_a_real_clock_run_holds_the_request_for_the_run_and_releases_it(fake_device: Path):
    cfg = load_config(None, ["loop.clock=real", "loop.duration_s=0.1", "loop.priority=0",
                             "loop.mlockall=false", "record.enabled=false", *LENIENT])
    seen, status = _held_during_run(cfg, str(fake_device))
    assert len(seen) >= 3 and all(seen), seen
    assert status["cpu_dma_latency"].startswith("ok")
    assert _fds_on(str(fake_device)) == []


def test_the_key_switches_it_off_and_the_virtual_clock_never_asks(fake_device: Path):
    off = load_config(None, ["loop.clock=real", "loop.duration_s=0.1", "loop.priority=0",
                             "loop.mlockall=false", "record.enabled=false",
                             "loop.cpu_dma_latency=false", *LENIENT])
    seen, status = _held_during_run(off, str(fake_device))
    assert len(seen) >= 3 and not any(seen), seen
    assert status["cpu_dma_latency"] == "not requested"
    virtual = load_config(None, ["loop.clock=virtual", "loop.duration_s=0.1",
                                 "record.enabled=false"])
    seen, status = _held_during_run(virtual, str(fake_device))
    assert len(seen) >= 3 and not any(seen), seen
    assert status["cpu_dma_latency"] == "not requested"


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason="needs write access to " + DEVICE)
def test_the_real_device_reads_back_zero_while_held():
    # Reading the device gives the kernel's aggregate request over every holder: with ours
    # held it is 0 whatever other processes ask; after release it is not asserted (another
    # process, e.g. a cyclictest, may hold 0 too).
    status = rt.setup(0, -1, False, False, dma_latency=True)
    try:
        assert status.steps["cpu_dma_latency"].startswith("ok"), status.steps
        with open(DEVICE, "rb") as f:
            assert struct.unpack("=i", f.read(4))[0] == 0
        assert len(_fds_on(DEVICE)) == 1
    finally:
        rt.restore(status)
    assert _fds_on(DEVICE) == []


# -- side processes off the loop's CPU ----------------------------------------------------


def test_side_cpus():
    mine = os.sched_getaffinity(0)
    assert sidecar.side_cpus(-1) is None
    cpu = min(mine)
    expected = set(mine) - {cpu}
    assert sidecar.side_cpus(cpu) == (expected or None)


@TWO_CPUS
def test_the_status_process_starts_off_the_loops_cpu(tmp_path: Path):
    loop_cpu = min(os.sched_getaffinity(0))
    cfg = load_config(None, [f"loop.cpu={loop_cpu}"])
    args = SimpleNamespace(record=str(tmp_path / "none.ehrec"))
    proc = start_status_process(args, cfg)
    assert proc is not None
    try:
        assert loop_cpu not in os.sched_getaffinity(proc.pid)
    finally:
        proc.terminate()
        proc.wait()


@TWO_CPUS
def test_the_recorder_writer_runs_off_the_loops_cpu(tmp_path: Path):
    # As in a run: the loop pins itself first, then opens the recorder.
    saved = os.sched_getaffinity(0)
    loop_cpu = min(saved)
    os.sched_setaffinity(0, {loop_cpu})
    try:
        rec = Recorder(tmp_path / "r.ehrec", ("a",), {}, rate_hz=100.0).open()
        try:
            pid = rec.writer_pid
            assert pid is not None
            assert loop_cpu not in os.sched_getaffinity(pid)
        finally:
            rec.close()
    finally:
        os.sched_setaffinity(0, saved)


def test_latency_command_holds_the_request_unless_told_not_to(cli):
    import json

    held = json.loads(cli("latency", "--seconds", "0.2", "--priority", "0", "--json",
                          check=True).stdout)
    # Asked for: obtained, or the reason it was not (never silently skipped).
    assert held["rt_status"]["cpu_dma_latency"].startswith(("ok", "not obtained")), held
    off = json.loads(cli("latency", "--seconds", "0.2", "--priority", "0", "--json",
                         "--no-cpu-dma-latency", check=True).stdout)
    assert off["rt_status"]["cpu_dma_latency"] == "not requested"


@pytest.mark.parametrize(("files", "model"), [
    ({"/sys/kernel/realtime": "1",
      "/proc/version": "Linux version 6.12.57+deb13-rt-amd64 #1 SMP PREEMPT_RT Debian"},
     "PREEMPT_RT"),
    ({"/proc/version": "Linux version 6.12.57+deb13-amd64 #1 SMP PREEMPT_DYNAMIC Debian"},
     "PREEMPT_DYNAMIC"),
    ({"/proc/version": "Linux version 5.10.0-28-amd64 #1 SMP Debian 5.10.209-2"},
     "none (voluntary)"),
    ({}, "unknown"),
])
def test_kernel_preemption_model_from_its_files(files: dict[str, str], model: str) -> None:
    assert rt.preemption_model(files.get) == model


def test_every_run_reports_the_kernel_preemption_model() -> None:
    status = rt.setup(0, -1, False, False)
    rt.restore(status)
    version = Path("/proc/version").read_text()
    found = status.steps["kernel_preemption"]
    # This machine's model, as its version string (or /sys/kernel/realtime) names it
    assert found.split()[0] in version or Path("/sys/kernel/realtime").exists() or (
        found == "none (voluntary)")
