"""Property-based fuzzing of every serial decoder: arbitrary byte streams, cut anywhere.

The reference is the peer's brute-force search for well-formed frames (peers/serial_peer.py,
written from the spec): a decoder may only ever report a value that such a frame carries.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from typing import Any

import pytest
from ehss_rt.drivers import serial_codec as codec
from ehss_rt.drivers.base import OK, STALE
from ehss_rt.drivers.serial_adc import SerialAdcSensor
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from peers.serial_peer import (
    PtyPeer,
    ascii_line,
    polls_in,
    sample_frame,
    valid_lines,
    valid_samples,
)

from ehss_rt.config import _validate

seqs = st.integers(0, 255)
i32 = st.integers(-(2**31), 2**31 - 1)


def _corrupt(frame: bytes, data: st.DataObject) -> bytes:
    i = data.draw(st.integers(0, len(frame) - 1))
    return frame[:i] + bytes([frame[i] ^ data.draw(st.integers(1, 255))]) + frame[i + 1:]


@st.composite
def binary_streams(draw: Any) -> bytes:
    parts = []
    for _ in range(draw(st.integers(0, 12))):
        choice = draw(st.integers(0, 3))
        if choice == 0:
            parts.append(draw(st.binary(max_size=40)))
        elif choice == 1:
            parts.append(sample_frame(draw(seqs), draw(i32)))
        elif choice == 2:  # a damaged frame
            parts.append(_corrupt(sample_frame(draw(seqs), draw(i32)), draw(st.data())))
        else:  # a cut frame
            frame = sample_frame(draw(seqs), draw(i32))
            parts.append(frame[:draw(st.integers(1, len(frame) - 1))])
    return b"".join(parts)


@st.composite
def ascii_streams(draw: Any) -> bytes:
    parts = []
    for _ in range(draw(st.integers(0, 12))):
        choice = draw(st.integers(0, 3))
        if choice == 0:
            parts.append(draw(st.binary(max_size=40)))
        elif choice == 1:
            parts.append(ascii_line(draw(seqs), draw(st.integers(-10**9, 10**9))))
        elif choice == 2:
            parts.append(_corrupt(ascii_line(draw(seqs), draw(i32)), draw(st.data())))
        else:
            parts.append(draw(st.sampled_from([b"$", b"$1,", b"*", b"\r\n", b"$1,2*", b"?",
                                               b"$-1,5\r\n", b"$1,nan\r\n", b"$1,1e999\r\n"])))
    return b"".join(parts)


def _scan(scanner: codec.FrameScanner, stream: bytes, cuts: list[int]) -> list[Any]:
    out = []
    pos = i = 0
    while pos < len(stream):
        step = cuts[i % len(cuts)]
        scanner.feed(stream[pos:pos + step])
        pos += step
        i += 1
        while kind := scanner.next():
            if kind == codec.BINARY:
                out.append(("b", scanner.ftype, scanner.seq, scanner.fields))
            elif kind == codec.ASCII:
                out.append(("a", scanner.seq, scanner.value))
    return out


@settings(max_examples=300)
@given(stream=binary_streams(), cuts=st.lists(st.integers(1, 64), min_size=1, max_size=8))
def test_binary_scanner_reports_only_frames_that_are_in_the_stream(
        stream: bytes, cuts: list[int]) -> None:
    scanner = codec.FrameScanner()
    valid = valid_samples(stream)
    for event in _scan(scanner, stream, cuts):
        _, ftype, seq, fields = event
        if ftype == codec.SAMPLE:
            assert (seq, fields[0]) in valid, event


@settings(max_examples=300)
@given(stream=ascii_streams(), cuts=st.lists(st.integers(1, 64), min_size=1, max_size=8))
def test_ascii_scanner_reports_only_lines_that_are_in_the_stream(
        stream: bytes, cuts: list[int]) -> None:
    scanner = codec.FrameScanner(ascii_lines=True)
    valid = valid_lines(stream)
    for event in _scan(scanner, stream, cuts):
        if event[0] == "a":
            assert (event[1], event[2]) in valid, event


@settings(max_examples=300)
@given(stream=st.binary(max_size=600), ascii_lines=st.booleans(), requests=st.booleans())
def test_scanner_never_raises_and_stays_bounded(stream: bytes, ascii_lines: bool,
                                                requests: bool) -> None:
    scanner = codec.FrameScanner(ascii_lines=ascii_lines, ascii_requests=requests)
    _scan(scanner, stream, [7, 300, 1])
    assert len(scanner.buf) <= codec.FrameScanner.MAX_BUFFER


@settings(max_examples=200)
@given(stream=st.binary(max_size=80), seq=seqs)
def test_poll_lines_only_from_what_the_host_sent(stream: bytes, seq: int) -> None:
    """The device side: '?<seq>' is recognised with its number, whatever surrounds it."""
    sent = codec.encode_ascii_request(seq)
    scanner = codec.FrameScanner(ascii_requests=True)
    scanner.feed(b"\n" + stream + b"\n" + sent)
    seen = []
    while kind := scanner.next():
        if kind == codec.ASCII_POLL:
            seen.append(scanner.seq)
    assert seen and seen[-1] == seq
    assert polls_in(sent) == [seq]


@settings(max_examples=300)
@given(line=st.binary(max_size=40), checksum=st.booleans())
def test_decode_ascii_raises_only_value_error(line: bytes, checksum: bool) -> None:
    try:
        seq, value = codec.decode_ascii(line, checksum)
    except ValueError:
        return
    assert 0 <= seq <= 255 and value == value


# -- the driver through a real pty --------------------------------------------------------


@pytest.fixture(scope="module")
def peer() -> Iterator[PtyPeer]:
    p = PtyPeer()
    try:
        yield p
    finally:
        p.close()


def _position_of(counts: float) -> float:
    return (counts / 100_000 - 4.0) / 16.0 * 0.3  # the default calibration, as documented


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), framing=st.sampled_from(["binary", "ascii"]))
def test_driver_never_ok_with_a_value_not_from_a_valid_frame(
        peer: PtyPeer, data: st.DataObject, framing: str) -> None:
    stream = data.draw(binary_streams() if framing == "binary" else ascii_streams())
    opts = _validate(SerialAdcSensor.OPTIONS,
                     {"port": peer.path, "open_timeout_s": 0.0, "framing": framing,
                      "adc": {"ne43": False}, "stale_after_ms": 500.0,
                      "fault_after_ms": 1000.0}, "sensor")
    valid = valid_samples(stream) if framing == "binary" else valid_lines(stream)
    values = {_position_of(v) for _, v in valid}
    with SerialAdcSensor(opts, {}) as sensor:
        sensor.read()
        os.write(peer.master, stream)
        time.sleep(0.002)
        sample = sensor.read()
        assert sample.status in (OK, STALE, 2)
        if sample.status == OK:
            assert any(abs(sample.position_m - v) <= 1e-9 * max(1.0, abs(v)) for v in values)
    peer.read()


def _status_frame(seq: int, flags: int, monitor: int) -> bytes:
    from peers.serial_peer import crc16_modbus

    body = bytes((0x04, seq & 0xFF, flags & 0xFF)) + monitor.to_bytes(2, "little", signed=True)
    return b"\xa5\x5a" + body + crc16_modbus(body).to_bytes(2, "little")


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sent=st.integers(1, 5), parts=st.lists(st.tuples(
    st.integers(0, 2), seqs, st.integers(0, 7), st.integers(-32768, 32767),
    st.binary(max_size=12)), max_size=10))
def test_dac_status_only_from_a_valid_frame_answering_a_frame_sent(
        peer: PtyPeer, sent: int, parts: list[tuple[int, int, int, int, bytes]]) -> None:
    """The DAC transport's STATUS decoding: whatever the board sends, a status it reports
    comes from a well-formed STATUS frame carrying the number of a DAC frame it sent."""
    from ehss_rt.drivers.serial_dac import SerialDacOutput

    opts = _validate(SerialDacOutput.OPTIONS, {"port": peer.path, "status_timeout_ms": 1000.0},
                     "valve.serial")
    dac = SerialDacOutput(opts, {})
    dac.open()
    try:
        for _ in range(sent):
            dac.write_volts(0.0)
        peer.read()
        sent_seqs = {(dac.seq - i) & 0xFF for i in range(sent)}
        stream = b""
        valid: set[tuple[int, int, int]] = set()
        for kind, seq, flags, monitor, junk in parts:
            if kind == 0:
                stream += junk
            else:
                frame = _status_frame(seq, flags, monitor)
                if kind == 2:
                    frame = frame[:-1] + bytes([frame[-1] ^ 0x01])  # a broken CRC
                else:
                    valid.add((seq, flags, monitor))
                stream += frame
        os.write(peer.master, stream)
        time.sleep(0.002)
        dac.read_fault()
        if dac.status_flags is not None:
            assert dac.status_seq in sent_seqs
            assert (dac.status_seq, dac.status_flags, dac.monitor_counts) in valid
    finally:
        dac.close()
