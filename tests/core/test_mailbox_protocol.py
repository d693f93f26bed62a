"""The mailbox's loop end judged from its bytes: the offsets below are the layout in the
module's docstring, written out here (not imported), so a moved field fails these tests."""

from __future__ import annotations

import math
import os
import struct

import pytest

from ehss_rt.core.mailbox import Binding, Mailbox, MailboxClient, NullMailbox

# The documented layout (ehss_rt/core/mailbox.py docstring).
REQ_SEQ, REQ_N, WHO_LEN, ENTRIES, WHO = 0, 8, 16, 64, 576
ACK_SEQ, ACK_STATUS, ACK_CYCLE, ACK_T, ACK_OLD = 1024, 1032, 1040, 1048, 1056
STATE, START_NS, PERIOD_NS, TRIP_LEN, TRIP = 2048, 2056, 2064, 2072, 2080
APPLIED, REFUSED_STATE, REFUSED_INVALID = 1, 2, 3
# The supervisor's states (docs/safety-contract.md): starting, running, stopping, tripped, done.
STARTING, RUNNING, STOPPING, TRIPPED, DONE = range(5)


class Sup:
    def __init__(self, state: int = RUNNING, trip: object = None) -> None:
        self.state = state
        self.trip = trip


class Box:
    """A mailbox with two bindings a in [0, 10] and b in [-1, 1], and its audit events."""

    def __init__(self, state: int = RUNNING) -> None:
        self.values = {"a": 1.0, "b": 0.5}
        self.sup = Sup(state)
        self.events: list[dict] = []
        bindings = [Binding("a", 0.0, 10.0, lambda: self.values["a"],
                            lambda v, t: self.values.__setitem__("a", v)),
                    Binding("b", -1.0, 1.0, lambda: self.values["b"],
                            lambda v, t: self.values.__setitem__("b", v))]
        self.box = Mailbox(bindings, self.sup, self.events.append)
        self.buf = self.box.buf

    def request(self, entries: list[tuple[float, float]], who: bytes = b"op",
                n: int | None = None, who_len: int | None = None) -> int:
        """Write a request by hand, as the layout says: fields first, the sequence byte last."""
        buf = self.buf
        for i, (index, value) in enumerate(entries):
            struct.pack_into("=dd", buf, ENTRIES + 16 * i, index, value)
        buf[WHO:WHO + len(who)] = who
        struct.pack_into("=Q", buf, WHO_LEN, len(who) if who_len is None else who_len)
        struct.pack_into("=Q", buf, REQ_N, len(entries) if n is None else n)
        seq = (buf[REQ_SEQ] + 1) % 256
        buf[REQ_SEQ] = seq
        return seq

    def ack(self) -> tuple[int, int, int, float]:
        return (struct.unpack_from("=Q", self.buf, ACK_SEQ)[0],
                struct.unpack_from("=Q", self.buf, ACK_STATUS)[0],
                struct.unpack_from("=Q", self.buf, ACK_CYCLE)[0],
                struct.unpack_from("=d", self.buf, ACK_T)[0])

    def old(self, i: int) -> float:
        return struct.unpack_from("=d", self.buf, ACK_OLD + 8 * i)[0]


@pytest.fixture
def mb():
    b = Box()
    yield b
    b.box.close()


def test_an_applied_request_acks_every_field_and_audits_each_change(mb):
    seq = mb.request([(0.0, 3.0), (1.0, -0.25)], who=b"op@127.0.0.1:4242")
    assert mb.box.service(17, 0.017, RUNNING) == (seq, RUNNING)
    assert mb.values == {"a": 3.0, "b": -0.25}
    assert mb.ack() == (seq, APPLIED, 17, 0.017)
    assert (mb.old(0), mb.old(1)) == (1.0, 0.5)
    assert mb.events == [
        {"kind": "param", "cycle": 17, "t_s": 0.017, "name": "a", "old": 1.0, "new": 3.0,
         "who": "op@127.0.0.1:4242"},
        {"kind": "param", "cycle": 17, "t_s": 0.017, "name": "b", "old": 0.5, "new": -0.25,
         "who": "op@127.0.0.1:4242"}]


@pytest.mark.parametrize("value", [0.0, 10.0])
def test_a_value_on_its_bound_is_applied(mb, value):
    seq = mb.request([(0.0, value)])
    mb.box.service(1, 0.0, RUNNING)
    assert mb.ack()[:2] == (seq, APPLIED) and mb.values["a"] == value


@pytest.mark.parametrize("entries", [
    [(0.0, 10.5)], [(0.0, -0.5)], [(0.0, math.nan)], [(2.0, 1.0)], [(-1.0, 1.0)],
    [(math.nan, 1.0)], [(math.inf, 1.0)], [(0.0, 2.0), (1.0, 1.5)],  # the 2nd one is out
])
def test_an_invalid_entry_refuses_the_whole_request(mb, entries):
    seq = mb.request(entries)
    mb.box.service(5, 0.005, RUNNING)
    assert mb.ack() == (seq, REFUSED_INVALID, 5, 0.005)
    assert mb.values == {"a": 1.0, "b": 0.5} and mb.events == []


@pytest.mark.parametrize("n", [0, 33])
def test_a_request_with_no_entries_or_too_many_is_refused(mb, n):
    seq = mb.request([(0.0, 2.0)], n=n)
    mb.box.service(3, 0.0, RUNNING)
    assert mb.ack()[:2] == (seq, REFUSED_INVALID) and mb.values["a"] == 1.0


def test_thirty_two_entries_are_allowed(mb):
    seq = mb.request([(0.0, float(i % 10)) for i in range(32)])
    mb.box.service(3, 0.0, RUNNING)
    assert mb.ack()[:2] == (seq, APPLIED) and mb.values["a"] == 1.0  # the last one: 31 % 10
    assert len(mb.events) == 32


@pytest.mark.parametrize(("state", "status"), [(STARTING, APPLIED), (RUNNING, APPLIED),
                                               (STOPPING, REFUSED_STATE),
                                               (TRIPPED, REFUSED_STATE),
                                               (DONE, REFUSED_STATE)])
def test_changes_are_refused_once_the_run_is_stopping_tripped_or_done(state, status):
    b = Box(state)
    try:
        seq = b.request([(0.0, 2.0)])
        b.box.service(9, 0.0, state)
        assert b.ack()[:2] == (seq, status)
        assert b.values["a"] == (2.0 if status == APPLIED else 1.0)
    finally:
        b.box.close()


def test_the_who_is_read_up_to_its_bound_and_bad_utf8_is_replaced(mb):
    mb.request([(0.0, 2.0)], who=b"x" * 256 + b"TAIL", who_len=260)
    mb.box.service(1, 0.0, RUNNING)
    assert mb.events[-1]["who"] == "x" * 256
    mb.request([(0.0, 3.0)], who=b"op\xff")
    mb.box.service(2, 0.0, RUNNING)
    assert mb.events[-1]["who"] == "op\ufffd"


def test_nothing_is_done_while_the_sequence_byte_is_unchanged(mb):
    struct.pack_into("=dd", mb.buf, ENTRIES, 0.0, 5.0)
    struct.pack_into("=Q", mb.buf, REQ_N, 1)  # fields written, sequence byte not yet
    assert mb.box.service(1, 0.0, RUNNING) == (0, RUNNING)
    assert mb.values["a"] == 1.0 and mb.ack() == (0, 0, 0, 0.0) and mb.events == []


def test_a_state_change_is_published_with_the_trip_and_audited(mb):
    class Trip:
        def __str__(self) -> str:
            return "position_limit: position 0.3000 m outside (cycle 9, t = 0.009 s)"

    mb.sup.state, mb.sup.trip = TRIPPED, Trip()
    assert mb.box.service(9, 0.009, TRIPPED) == (0, TRIPPED)
    text = str(Trip()).encode()
    assert struct.unpack_from("=Q", mb.buf, STATE)[0] == TRIPPED
    assert struct.unpack_from("=Q", mb.buf, TRIP_LEN)[0] == len(text)
    assert bytes(mb.buf[TRIP:TRIP + len(text)]) == text
    assert mb.events == [{"kind": "state", "cycle": 9, "t_s": 0.009, "name": "state",
                          "old": "running", "new": "tripped", "who": "loop",
                          "detail": str(Trip())}]
    client = MailboxClient(mb.box.name)
    try:
        assert client.loop_status()["trip"] == str(Trip())
    finally:
        client.close()


def test_a_state_change_without_a_trip_has_no_detail_and_a_long_trip_is_cut(mb):
    mb.sup.state = STOPPING
    mb.box.service(4, 0.004, STOPPING)
    assert mb.events[-1] == {"kind": "state", "cycle": 4, "t_s": 0.004, "name": "state",
                             "old": "running", "new": "stopping", "who": "loop"}
    assert struct.unpack_from("=Q", mb.buf, TRIP_LEN)[0] == 0
    mb.sup.state, mb.sup.trip = TRIPPED, "é" * 400  # 800 bytes of UTF-8
    mb.box.service(5, 0.005, TRIPPED)
    assert struct.unpack_from("=Q", mb.buf, TRIP_LEN)[0] == 512
    assert bytes(mb.buf[TRIP:TRIP + 512]) == ("é" * 256).encode()


def test_the_loop_s_start_and_period_reach_the_console():
    b = Box(STARTING)
    client = MailboxClient(b.box.name)
    try:
        b.box.started(123_456_789_000, 1_000_000)
        assert struct.unpack_from("=QQ", b.buf, START_NS) == (123_456_789_000, 1_000_000)
        assert client.loop_status() == {"state": STARTING, "start_ns": 123_456_789_000,
                                        "period_ns": 1_000_000, "trip": None}
    finally:
        client.close()
        b.box.close()


def test_the_client_writes_the_layout_and_refuses_a_bad_entry_count(mb):
    client = MailboxClient(mb.box.name)
    try:
        with pytest.raises(ValueError, match=r"^1\.\.32 entries per change$"):
            client.submit([], "op")
        with pytest.raises(ValueError, match=r"^1\.\.32 entries per change$"):
            client.submit([(0, 1.0)] * 33, "op")
        seq = client.submit([(1, -0.5)], "ü" * 200)  # 400 bytes: cut at 256
        assert seq == 1 == mb.buf[REQ_SEQ] and client.busy()
        assert struct.unpack_from("=Q", mb.buf, REQ_N)[0] == 1
        assert struct.unpack_from("=dd", mb.buf, ENTRIES) == (1.0, -0.5)
        assert struct.unpack_from("=Q", mb.buf, WHO_LEN)[0] == 256
        mb.box.service(2, 0.002, RUNNING)
        assert not client.busy() and client.ack_seq() == 1 and client.req_seq() == 1
        assert client.ack(1) == {"status": APPLIED, "cycle": 2, "t_s": 0.002, "old": [0.5]}
        assert mb.events[-1]["who"] == "ü" * 128
    finally:
        client.close()


def test_the_block_leaves_no_name_behind():
    b = Box()
    name = b.box.name
    assert os.path.exists(f"/dev/shm/{name}")
    client = MailboxClient(name)  # mapping it removes the name: whoever dies first, none left
    assert not os.path.exists(f"/dev/shm/{name}")
    client.close()
    b.box.close()  # and closing after that is no error
    assert b.box.buf is None


def test_without_a_console_the_poll_never_changes():
    null = NullMailbox()
    assert bytes(null.view) == b"\x00" and null.service(5, 0.0, TRIPPED) == (0, TRIPPED)
    null.started(1, 2)
    null.close()


def test_a_setter_gets_the_cycle_s_time_and_a_supervisor_may_have_no_trip():
    times: list[float] = []
    sup = type("Bare", (), {"state": RUNNING})()  # no ``trip`` attribute at all
    box = Mailbox([Binding("a", 0.0, 1.0, lambda: 0.0, lambda v, t: times.append(t))], sup,
                  lambda e: None)
    try:
        box.buf[REQ_SEQ] = 0
        struct.pack_into("=dd", box.buf, ENTRIES, 0.0, 0.5)
        struct.pack_into("=Q", box.buf, REQ_N, 1)
        box.buf[REQ_SEQ] = 1
        box.service(12, 0.012, RUNNING)
        assert times == [0.012]
        sup.state = DONE
        assert box.service(13, 0.013, DONE) == (1, DONE)
        assert struct.unpack_from("=Q", box.buf, TRIP_LEN)[0] == 0
    finally:
        box.close()


def test_the_client_reads_each_field_from_its_own_offset(mb):
    client = MailboxClient(mb.box.name)
    try:
        for _ in range(2):
            seq = client.submit([(0, 2.0)] * 32, "op")  # 32 entries: the most allowed
            mb.box.service(4, 0.004, RUNNING)
        assert seq == 2 and client.ack(1)["status"] == APPLIED  # status 1, not seq 2
        assert client.loop_status()["state"] == RUNNING
        mb.sup.state, mb.sup.trip = TRIPPED, "x" + "é" * 300  # cut inside a character
        mb.box.service(5, 0.005, TRIPPED)
        assert client.loop_status()["trip"] == "x" + "é" * 255 + "\ufffd"
    finally:
        client.close()

