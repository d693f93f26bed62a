"""Run recorder: real writer processes, real signals, no mocks; no absolute durations asserted
(timeouts only bound how long a broken recorder can hang the suite)."""

from __future__ import annotations

import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehss_rt.core.recorder import (
    MAGIC,
    SHM_PREFIX,
    NullRecorder,
    Recorder,
    column,
    encode_header,
    read_header,
    read_recording,
)

COLUMNS = ["t", "k", "ref", "pos", "err", "u_cmd", "u_out", "u_applied", "s", "v_est", "rho",
           "read_us", "ctrl_us", "safety_us", "write_us", "record_us", "tet_us", "wake_us",
           "age_us", "status", "state", "flags", "overruns", "skipped"]
WAIT_S = 20.0  # upper bound for "eventually"; never an expectation


def _proc_state(pid: int) -> str | None:
    """State letter from /proc/<pid>/stat, None once the process is gone (reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


def _wait_exited(pid: int) -> None:
    """Wait until pid has exited; an orphan reparented to a non-reaping init stays a zombie."""
    deadline = time.monotonic() + WAIT_S
    while _proc_state(pid) not in (None, "Z", "X"):
        assert time.monotonic() < deadline, f"process {pid} still running"
        time.sleep(0.005)


def _shm_left(pid: int) -> list[str]:
    return [n for n in os.listdir("/dev/shm") if n.startswith(f"{SHM_PREFIX}{pid}_")]


def _row(k: int) -> tuple[float, ...]:
    return tuple(k * 1e-3 + i * 0.1 + (k % 7) / 3.0 for i in range(len(COLUMNS)))


def test_round_trip_exact(tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    rng = np.random.default_rng(1)
    rows = rng.standard_normal((3000, len(COLUMNS))) * 10.0 ** rng.integers(-300, 300, (3000, 1))
    rows[0, :5] = [math.nan, math.inf, -math.inf, -0.0, 5e-324]  # specials and a subnormal
    rows[1, :3] = [2**53, -(2**31), 7]  # integers stay exact
    with Recorder(path, COLUMNS, {"run": "round-trip"}) as rec:
        for r in rows.tolist():
            rec.append(*r)
        rec.append(1, True, np.float64(2.5), np.int64(3), *([0.0] * (len(COLUMNS) - 4)))
        assert rec.rows_appended == len(rows) + 1
    assert rec.close() == len(rows) + 1
    assert rec.overflows == 0 and rec.writer_returncode == 0
    header, data = read_recording(path)
    assert data.dtype == np.float64 and data.shape == (len(rows) + 1, len(COLUMNS))
    assert np.array_equal(data[:-1].view(np.uint64), rows.view(np.uint64))  # bit for bit
    assert data[-1, :4].tolist() == [1.0, 1.0, 2.5, 3.0]
    assert np.array_equal(column(data, header, "pos"), data[:, COLUMNS.index("pos")])
    with pytest.raises(KeyError, match="no column"):
        column(data, header, "nope")


def test_header_round_trip_and_plain_numpy_read(tmp_path: Path) -> None:
    path = tmp_path / "run.rec"
    header = {"config": {"loop": {"rate_hz": 1000.0, "cpu": 1}, "limits": [math.inf, -1.5],
                         "file": Path("/etc/x.toml"), "gain": np.float64(0.25)},
              "versions": {"numpy": np.__version__}, "rt_status": {"mlockall": "ok"},
              "rate_hz": 1000.0, "note": "ünïcode \n and newlines"}
    with Recorder(path, COLUMNS, header, rate_hz=500.0) as rec:
        for k in range(10):
            rec.append(*_row(k))
    got, data = read_recording(path)
    assert got["columns"] == COLUMNS and got["ncols"] == len(COLUMNS) and got["dtype"] == "<f8"
    assert got["format"] == "EHSSREC1" and got["row_bytes"] == 8 * len(COLUMNS)
    assert got["recorder"]["rate_hz"] == 500.0 and got["rate_hz"] == 1000.0
    assert got["config"]["file"] == "/etc/x.toml" and got["config"]["gain"] == 0.25
    assert got["config"]["limits"] == [math.inf, -1.5]
    assert got["note"] == header["note"] and got["versions"] == header["versions"]
    # The documented recipe, numpy and json only.
    with open(path, "rb") as f:
        assert f.readline() == b"EHSSREC1\n"
        h = json.loads(f.readline())
        assert f.tell() == h["data_offset"] and h["data_offset"] % 8 == 0
    plain = np.fromfile(path, dtype="<f8", offset=h["data_offset"]).reshape(-1, h["ncols"])
    assert np.array_equal(plain, data) and plain.shape == (10, len(COLUMNS))
    _, mapped = read_recording(path, mmap=True)
    assert np.array_equal(mapped, data)


def test_header_rejects_reserved_and_unserialisable(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="reserved"):
        Recorder(tmp_path / "a.rec", COLUMNS, {"columns": []}).open()
    with pytest.raises(TypeError, match="not JSON serialisable"):
        Recorder(tmp_path / "b.rec", COLUMNS, {"x": object()}).open()
    with pytest.raises(ValueError, match="duplicate"):
        Recorder(tmp_path / "c.rec", ["a", "a"], {})
    assert not list(tmp_path.iterdir())  # a failed open leaves no file behind


@settings(max_examples=200, deadline=None)
@given(columns=st.lists(st.text(min_size=1, max_size=12), min_size=1, max_size=40, unique=True),
       extra=st.dictionaries(st.text(max_size=8).filter(lambda s: s not in {
           "format", "columns", "ncols", "dtype", "row_bytes", "data_offset", "recorder"}),
           st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=20)
                        | st.floats(allow_nan=False),
                        lambda kids: st.lists(kids, max_size=3)
                        | st.dictionaries(st.text(max_size=5), kids, max_size=3), max_leaves=8),
           max_size=5))
def test_header_encoding_property(tmp_path_factory: pytest.TempPathFactory,
                                  columns: list[str], extra: dict) -> None:
    blob = encode_header(columns, extra)
    assert blob.startswith(MAGIC) and len(blob) % 8 == 0 and blob.count(b"\n") == 2
    path = tmp_path_factory.mktemp("h") / "h.rec"
    path.write_bytes(blob + b"\x00" * 8 * len(columns) * 2 + b"\x01\x02\x03")
    header, data = read_recording(path)
    assert header["data_offset"] == len(blob) and header["columns"] == columns
    assert {k: header[k] for k in extra} == json.loads(json.dumps(extra))
    assert data.shape == (2, len(columns)) and not data.any()  # partial row ignored


def test_rows_reach_the_file_while_running(tmp_path: Path) -> None:
    """The writer flushes on its own: rows are readable long before close()."""
    path = tmp_path / "live.rec"
    with Recorder(path, COLUMNS, {}) as rec:
        for k in range(250):
            rec.append(*_row(k))
        deadline = time.monotonic() + WAIT_S
        while len(read_recording(path)[1]) < 250:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        _, data = read_recording(path)
        assert np.array_equal(data, np.array([_row(k) for k in range(250)]))


def test_overflow_counted_never_blocks(tmp_path: Path) -> None:
    path = tmp_path / "ovf.rec"
    rec = Recorder(path, COLUMNS, {}, ring_seconds=0.01, rate_hz=1000.0).open()  # 10 slots
    pid = rec.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        deadline = time.monotonic() + WAIT_S
        while _proc_state(pid) != "T":  # stopped for sure: it cannot drain anything now
            assert time.monotonic() < deadline
            time.sleep(0.001)
        append = rec.appender()
        for k in range(100):
            append(*_row(k))
        assert (rec.rows_appended, rec.overflows) == (10, 90)
    finally:
        os.kill(pid, signal.SIGCONT)
    assert rec.close() == 10
    _, data = read_recording(path)
    assert np.array_equal(data, np.array([_row(k) for k in range(10)]))


def test_close_idempotent_and_append_outside_open(tmp_path: Path) -> None:
    path = tmp_path / "c.rec"
    rec = Recorder(path, COLUMNS, {})
    rec.append(*_row(0))  # before open: dropped, counted
    assert (rec.rows_appended, rec.overflows) == (0, 1)
    rec.open()
    with pytest.raises(RuntimeError):
        rec.open()
    append = rec.appender()
    with pytest.raises(TypeError):
        append(1.0, 2.0)  # wrong column count: nothing published
    assert rec.rows_appended == 0
    for k in range(5):
        rec.append(*_row(k))
    assert rec.close() == 5
    assert rec.close() == 5
    rec.append(*_row(9))  # after close: dropped (the compiled and the bound one alike)
    append(*_row(9))
    assert (rec.rows_appended, rec.overflows) == (5, 3)
    assert len(read_recording(path)[1]) == 5
    assert Recorder(tmp_path / "never.rec", COLUMNS, {}).close() == 0
    with pytest.raises(FileExistsError):
        Recorder(path, COLUMNS, {}).open()  # never clobbers a previous recording
    with Recorder(path, COLUMNS, {}, overwrite=True) as again:
        again.append(*_row(0))
    assert len(read_recording(path)[1]) == 1


def test_no_leftover_process_or_shm(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "x.rec", COLUMNS, {}).open()
    pid = rec.writer_pid
    assert pid is not None and _proc_state(pid) is not None
    assert _shm_left(os.getpid()) == []  # the writer unlinks the name as soon as it maps it
    rec.append(*_row(0))
    rec.close()
    assert _proc_state(pid) is None  # exited and reaped: no zombie
    assert _shm_left(os.getpid()) == []


def test_null_recorder(tmp_path: Path) -> None:
    with NullRecorder(tmp_path / "n.rec", COLUMNS, {}) as rec:
        rec.append(*_row(0))
        rec.appender()(*_row(1))
        assert (rec.rows_appended, rec.overflows) == (0, 0)
    assert rec.close() == 0 and NullRecorder().open().close() == 0
    assert not list(tmp_path.iterdir())


def test_writer_killed_keeps_whole_rows(tmp_path: Path) -> None:
    path = tmp_path / "wk.rec"
    rec = Recorder(path, COLUMNS, {}).open()
    for k in range(300):
        rec.append(*_row(k))
    deadline = time.monotonic() + WAIT_S
    while len(read_recording(path)[1]) < 300:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    assert rec.writer_pid is not None
    os.kill(rec.writer_pid, signal.SIGKILL)
    for k in range(300, 300 + rec.nslots + 50):  # the loop goes on; the ring fills, then drops
        rec.append(*_row(k))
    assert rec.overflows == 50
    assert rec.close() == 300 and rec.writer_returncode == -signal.SIGKILL
    with open(path, "ab") as f:
        f.write(b"\x00" * 13)  # as if the writer had died inside a write
    _, data = read_recording(path)
    assert np.array_equal(data, np.array([_row(k) for k in range(300)]))
    assert _shm_left(os.getpid()) == []


CHILD = r"""
import os, sys, time
from ehss_rt.core.recorder import Recorder
path, fork_holder = sys.argv[1], sys.argv[2] == "1"
rec = Recorder(path, ["k", "t"] + [f"x{i}" for i in range(20)], {"test": "sigkill"}).open()
if fork_holder:
    holder = os.fork()
    if holder == 0:  # keeps a copy of the writer's stdin pipe open: no EOF for the writer
        os.close(1)
        os.close(2)
        time.sleep(60)
        os._exit(0)
    print("holder", holder, flush=True)
print("writer", rec.writer_pid, flush=True)
append = rec.appender()
xs = [0.5 * i for i in range(20)]
next_t = time.monotonic()
while True:
    now = time.monotonic()
    append(rec.rows_appended, now, *xs)
    sys.stdout.write(f"{rec.rows_appended} {now!r}\n")
    sys.stdout.flush()
    next_t += 0.001
    delay = next_t - time.monotonic()
    if delay > 0:
        time.sleep(delay)
"""


@pytest.mark.parametrize("fork_holder", [False, True], ids=["pipe-eof", "ppid-change"])
def test_sigkill_of_producer_loses_nothing(tmp_path: Path, fork_holder: bool) -> None:
    """kill -9 of the controlling process at ~1 kHz: the writer notices (pipe EOF, or its
    parent pid changing when a forked child still holds the pipe) and drains the ring."""
    path = tmp_path / "killed.rec"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(int(fork_holder))],
                             stdout=subprocess.PIPE)
    assert child.stdout is not None
    fd = child.stdout.fileno()
    pending = b""

    def lines(timeout: float) -> list[list[str]]:
        # Not readline(): after the kill, EOF may never come while the holder (or the resource
        # tracker it keeps alive) still has the child's stdout.
        nonlocal pending
        if not select.select([fd], [], [], timeout)[0]:
            return []
        pending += os.read(fd, 65536)
        *complete, pending = pending.split(b"\n")
        return [line.decode().split() for line in complete]

    holder = writer = 0
    published: list[tuple[int, float]] = []
    try:
        deadline = time.monotonic() + WAIT_S
        while len(published) < 400:
            assert time.monotonic() < deadline
            for word, value in lines(WAIT_S):
                if word == "holder":
                    holder = int(value)
                elif word == "writer":
                    writer = int(value)
                else:
                    published.append((int(word), float(value)))
        t_kill = time.monotonic()
        child.send_signal(signal.SIGKILL)
        child.wait(WAIT_S)
        while more := lines(0.2):
            published += [(int(n), float(t)) for n, t in more]
        _wait_exited(writer)
    finally:
        if child.poll() is None:
            child.kill()
        if holder:
            os.kill(holder, signal.SIGKILL)
        child.stdout.close()
    header, data = read_recording(path)
    assert header["test"] == "sigkill"
    n_rows = len(data)
    assert np.array_equal(data[:, 0], np.arange(n_rows))  # contiguous, in order, exact
    assert np.all(np.diff(data[:, 1]) > 0)
    # The requirement: everything published up to 100 ms before the kill is in the file ...
    assert all(n_rows >= n for n, t in published if t <= t_kill - 0.1)
    # ... and in fact everything: the writer drained the ring after the producer died
    # (the child may have published one row it did not get to print).
    assert published[-1][0] <= n_rows <= published[-1][0] + 1
    assert _shm_left(child.pid) == []


def test_reader_rejects_foreign_and_truncated_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rec"
    bad.write_bytes(b"NOTAREC\n{}\n")
    with pytest.raises(ValueError, match="not an EHSSREC1"):
        read_header(bad)
    bad.write_bytes(encode_header(["a"], {})[:20])
    with pytest.raises(ValueError, match="truncated"):
        read_recording(bad)
    empty = tmp_path / "empty.rec"
    empty.write_bytes(encode_header(["a", "b"], {}) + b"\x00" * 15)
    header, data = read_recording(empty)
    assert header["columns"] == ["a", "b"] and data.shape == (0, 2)


def test_the_writer_formats_audit_records_as_the_lines_earlier_releases_wrote(tmp_path):
    """The loop hands raw numbers; the writer's JSON lines are byte for byte those the
    previous release formatted in the cycle (hand-written here), so old and new
    ``.events`` files read alike; a non-finite number is null (strict JSON)."""
    from ehss_rt.core.recorder import Recorder, read_events

    path = tmp_path / "r.ehrec"
    rec = Recorder(path, ["t_s"], {}, rate_hz=100.0).open()
    rec.audit.put(1, 7, 0.007, 4.7, 0.0, b"controller.sta.k1", b"op@127.0.0.1:1")
    rec.audit.put(3, 9, 0.009, 1.0, 3.0, b"state", b"loop", b"running", b"tripped",
                  b"position_limit: 0.31 m > 0.295 m")
    rec.audit.put(2, 11, 0.011, 8.0, float("nan"), b"safety.u_max_v", b"x", extra=b"why")
    rec.audit.publish()
    rec.close()
    lines = (tmp_path / "r.ehrec.events").read_text().splitlines()
    assert lines == [
        '{"kind":"param","cycle":7,"t_s":0.007,"name":"controller.sta.k1","old":4.7,'
        '"new":0.0,"who":"op@127.0.0.1:1"}',
        '{"kind":"state","cycle":9,"t_s":0.009,"name":"state","old":"running",'
        '"new":"tripped","who":"loop","detail":"position_limit: 0.31 m > 0.295 m"}',
        '{"kind":"param_refused","cycle":11,"t_s":0.011,"name":"safety.u_max_v","old":8.0,'
        '"new":null,"who":"x","reason":"why"}']
    assert [e["kind"] for e in read_events(path)] == ["param", "state", "param_refused"]
