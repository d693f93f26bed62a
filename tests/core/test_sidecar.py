"""The one side-process policy, read from outside: a child's CPUs from /proc/PID/status
(Cpus_allowed_list), its scheduling class from /proc/PID/stat (field 41) and its environment
from /proc/PID/environ -- never from the helper's own state. The end-to-end case starts a real
run (HIL server, status line, recorder writer, console) as a FIFO loop pinned to one CPU."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ehss_rt.core import sidecar

ROOT = Path(__file__).resolve().parents[2]
TWO_CPUS = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
SECRET_NAME = "EHSS_RT_CONSOLE_TOKEN"  # written out: the test does not take it from the code
SCHED_OTHER, SCHED_FIFO = 0, 1  # linux/sched.h


def _cpus(pid: int) -> set[int]:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Cpus_allowed_list:"):
            cpus: set[int] = set()
            for part in line.split(":", 1)[1].strip().split(","):
                lo, _, hi = part.partition("-")
                cpus.update(range(int(lo), int(hi or lo) + 1))
            return cpus
    raise AssertionError("no Cpus_allowed_list")


def _policy(pid: int) -> int:
    # proc(5): field 41 is the policy; fields after the ")" of comm start at field 3.
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[41 - 3])


def _environ(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    env = dict(e.decode().partition("=")[::2] for e in raw if e)
    assert "PATH" in env, env  # read after the exec (during it /proc shows nothing)
    return env


def _can_fifo() -> bool:
    try:
        saved = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, *saved)
    except OSError:
        return False
    return True


# The "loop": pins itself and goes FIFO through rt.setup, as a run does, then starts a child
# through the helper and prints its pid.
LOOP = """
import os, sys
UP = "import sys; print('up', flush=True); sys.stdin.read()"
from ehss_rt.core import rt, sidecar
cpu = int(sys.argv[1])
status = rt.setup(int(sys.argv[2]), cpu, False, False)
keep = sys.argv[3:]
child = sidecar.start([sys.executable, "-c", UP], keep_env=keep, stdin=-1, stdout=-1)
child.stdout.readline()  # past its exec: /proc shows its own environment from now on
print(child.pid, flush=True)
sys.stdin.read()
child.stdin.close()
child.wait()
"""


def _loop_with_child(cpu: int, priority: int, keep: tuple[str, ...] = ()
                     ) -> tuple[subprocess.Popen[str], int]:
    env = {**os.environ, SECRET_NAME: "hunter2", "EHSS_TEST_PLAIN": "kept"}
    loop = subprocess.Popen([sys.executable, "-c", LOOP, str(cpu), str(priority), *keep],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                            cwd=ROOT)
    assert loop.stdout is not None
    return loop, int(loop.stdout.readline())


def _end(loop: subprocess.Popen[str]) -> None:
    assert loop.stdin is not None
    loop.stdin.close()
    loop.wait(10)


@TWO_CPUS
@pytest.mark.skipif(not _can_fifo(), reason="needs SCHED_FIFO (CAP_SYS_NICE)")
def test_a_child_of_a_pinned_fifo_loop_is_not_real_time_and_not_on_its_cpu():
    cpu = min(os.sched_getaffinity(0))
    loop, pid = _loop_with_child(cpu, 10)
    try:
        assert _policy(loop.pid) == SCHED_FIFO and _cpus(loop.pid) == {cpu}  # the set-up
        assert _policy(pid) == SCHED_OTHER
        assert cpu not in _cpus(pid) and _cpus(pid)
        env = _environ(pid)
        assert SECRET_NAME not in env and env["EHSS_TEST_PLAIN"] == "kept"
    finally:
        _end(loop)


@TWO_CPUS
def test_the_secret_reaches_a_child_that_asks_for_it():
    cpu = min(os.sched_getaffinity(0))
    loop, pid = _loop_with_child(cpu, 0, keep=(SECRET_NAME,))
    try:
        assert _environ(pid)[SECRET_NAME] == "hunter2"
        assert cpu not in _cpus(pid)  # pinned loop, no priority: still off its CPU
    finally:
        _end(loop)


def test_an_unpinned_loop_leaves_the_childs_mask_alone():
    child = sidecar.start([sys.executable, "-c", "import sys; print(); sys.stdin.read()"],
                          loop_cpu=-1, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert child.stdout is not None
        child.stdout.readline()
        assert _cpus(child.pid) == os.sched_getaffinity(0)
        assert _policy(child.pid) == os.sched_getscheduler(0)
    finally:
        assert child.stdin is not None
        child.stdin.close()
        child.wait(10)


def test_the_helper_will_not_take_an_environment_it_did_not_build():
    with pytest.raises(TypeError, match="keep_env"):
        sidecar.start([sys.executable, "-c", "pass"], env={})


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            kids += [int(c) for c in
                     Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except OSError:
            pass
    return kids


def _cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


@TWO_CPUS
@pytest.mark.skipif(not _can_fifo(), reason="needs SCHED_FIFO (CAP_SYS_NICE)")
def test_every_side_process_of_a_run_follows_the_policy(tmp_path: Path):
    # A HIL run on the real clock, FIFO and pinned, with the status line and the console:
    # its four children are the plant server, the status line, the recorder writer and the
    # console server. A low rate keeps the pinned FIFO loop's spinning short on a shared VM.
    cpu = min(os.sched_getaffinity(0))
    env = {**os.environ, SECRET_NAME: "tester:s3cret-token-for-tests"}
    run = subprocess.Popen(
        [sys.executable, "-m", "ehss_rt.cli", "run", str(ROOT / "config/hil-modbus-tcp.toml"),
         "--record", str(tmp_path / "r.ehrec"), "--no-plot", "--clock", "real",
         "--duration", "30", "--console", "127.0.0.1:0", "--set", "loop.rate_hz=100",
         "--set", f"loop.cpu={cpu}", "--set", "loop.priority=10",
         "--set", "loop.overrun_max_total=1000000",
         "--set", "loop.overrun_max_consecutive=100000"],
        cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wanted = ("plant-server", "ehss_rt.status", "ehss_rt.core.recorder_writer",
              "ehss_rt.console.server")
    found: dict[str, int] = {}
    try:
        deadline = time.monotonic() + 60
        while len(found) < len(wanted) and time.monotonic() < deadline and run.poll() is None:
            for kid in _children(run.pid):
                with_cmd = _cmdline(kid)
                found.update({w: kid for w in wanted if w in with_cmd})
            time.sleep(0.1)
        assert set(found) == set(wanted), (found, run.poll())
        while _policy(run.pid) != SCHED_FIFO and run.poll() is None:
            time.sleep(0.05)  # the loop sets itself up after starting the first two
        for name, pid in found.items():
            assert _policy(pid) == SCHED_OTHER or name == "plant-server", name
            assert cpu not in _cpus(pid), name
            assert SECRET_NAME not in _environ(pid), name
        assert _cpus(run.pid) == {cpu}
    finally:
        run.send_signal(signal.SIGINT)
        try:
            run.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            run.kill()
            run.communicate()
