"""The loop's end of the mailbox as the judge of live changes, in-process: a client writes
the block as the console would (or as a console with a stale cache would), the loop's
``service`` applies or refuses, and the audit lands in a real recording's event stream."""

from __future__ import annotations

import json
import struct

import pytest
from mailbox_serve import serve

from ehss_rt.core import recorder_writer
from ehss_rt.core.mailbox import (
    APPLIED,
    REFUSED_LOOSEN,
    REFUSED_STATE,
    REFUSED_TARGET,
    Binding,
    Mailbox,
    MailboxClient,
)
from ehss_rt.core.recorder import Recorder
from ehss_rt.core.safety import RUNNING
from ehss_rt.schema import ConfigError

# The block's ack fields, from the layout in the mailbox's docstring (not its constants).
ACK_SEQ, ACK_STATUS = 1024, 1032


class Sup:
    state = RUNNING
    trip = None



def _ack(box: Mailbox) -> tuple[int, int]:
    return (struct.unpack_from("=Q", box.buf, ACK_SEQ)[0],
            struct.unpack_from("=Q", box.buf, ACK_STATUS)[0])


@pytest.fixture
def audited(tmp_path):
    made = []

    def make(values, tighten, judge=None, watched=0):
        bindings = [Binding(name, 0.0, 10.0, (lambda n=name: values[n]),
                            (lambda v, t, n=name: values.__setitem__(n, v)), tighten.get(name, 0))
                    for name in values]
        box = Mailbox(bindings, Sup(), judge, watched)
        path = tmp_path / "r.ehrec"
        rec = Recorder(path, ["t_s"], {}, rate_hz=100.0).open()
        box.audit = rec.audit
        client = MailboxClient(box.name)
        made.append((client, rec, box))

        def events():
            rec.close()
            with open(str(path) + ".events") as f:
                return [json.loads(line) for line in f]

        return box, client, events

    yield make
    for client, rec, box in made:
        client.close()
        rec.close()
        box.close()


def test_the_loop_refuses_a_loosening_limit_against_the_value_it_uses(audited):
    """Two writes that each passed a check against a cached 10 V (the console's old race):
    8.0 is a tightening and applies; 8.5 loosens against the 8.0 the loop now uses and is
    refused by the loop itself, acknowledged with the reason, audited, the limit kept."""
    values = {"safety.u_max_v": 10.0, "gain": 1.0}
    box, client, events = audited(values, {"safety.u_max_v": -1})
    seq = client.submit([(0, 8.0)], "a@127.0.0.1:1")
    serve(box, 9, RUNNING)  # applied at cycle 10
    assert _ack(box) == (seq, APPLIED) and values["safety.u_max_v"] == 8.0
    seq = client.submit([(1, 2.0), (0, 8.5)], "b@127.0.0.1:2")
    serve(box, 10, RUNNING)
    assert _ack(box) == (seq, REFUSED_LOOSEN)
    assert values == {"safety.u_max_v": 8.0, "gain": 1.0}  # all or nothing
    ack = client.ack(2)
    assert (ack["index"], ack["asked"], ack["live"]) == (0, 8.5, 8.0)
    assert client.live_values(2) == [8.0, 1.0]
    seq = client.submit([(0, 7.5)], "a@127.0.0.1:1")  # tightening again: fine
    serve(box, 11, RUNNING)
    assert _ack(box) == (seq, APPLIED) and values["safety.u_max_v"] == 7.5
    got = [(e["kind"], e["cycle"], e["name"], e["old"], e["new"], e["who"]) for e in events()]
    assert got == [("param", 10, "safety.u_max_v", 10.0, 8.0, "a@127.0.0.1:1"),
                   ("param_refused", 11, "safety.u_max_v", 8.0, 8.5, "b@127.0.0.1:2"),
                   ("param", 12, "safety.u_max_v", 8.0, 7.5, "a@127.0.0.1:1")]
    assert "loosen" in events()[1]["reason"]


def test_a_lower_limit_may_only_rise(audited):
    values = {"safety.position_min_m": 0.005}
    box, client, _ = audited(values, {"safety.position_min_m": +1})
    client.submit([(0, 0.001)], "x")
    serve(box, 1, RUNNING)
    assert _ack(box)[1] == REFUSED_LOOSEN and values["safety.position_min_m"] == 0.005


def test_the_judges_refusal_applies_nothing_and_names_the_limit(audited):
    """A rule across values (here: the reference's target above the high limit) refuses
    the whole change, values checked singly first included."""
    values = {"reference.amplitude_m": 0.1, "gain": 1.0, "safety.position_max_m": 0.295}

    def judge(proposed, touched):
        target = 0.05 + proposed[0]
        return (REFUSED_TARGET, 2, target, proposed[2]) if target > proposed[2] else (
            APPLIED, 0, 0.0, 0.0)

    box, client, events = audited(values, {}, judge, watched=0b101)  # amplitude, limit
    client.submit([(1, 3.0), (0, 0.3)], "x")
    serve(box, 4, RUNNING)
    assert _ack(box)[1] == REFUSED_TARGET
    assert values == {"reference.amplitude_m": 0.1, "gain": 1.0, "safety.position_max_m": 0.295}
    ack = client.ack(2)
    assert ack["index"] == 2 and ack["asked"] == pytest.approx(0.35)
    (event,) = events()
    assert (event["kind"], event["name"], event["old"]) == (
        "param_refused", "safety.position_max_m", 0.295)


def test_a_change_in_hand_when_the_run_ends_is_audited_and_acknowledged(audited):
    """The run ends (settle) between the steps of a change: one already applied is audited
    and acknowledged as applied; one only judged is refused, nothing applied."""
    values = {"gain": 1.0}
    box, client, events = audited(values, {})
    seq = client.submit([(0, 2.0)], "x")
    box.service(1, 0.01, RUNNING)  # judged
    box.service(2, 0.02, RUNNING)  # applied
    box.settle(3, 0.03)
    assert _ack(box) == (seq, APPLIED) and values["gain"] == 2.0
    seq = client.submit([(0, 3.0)], "x")
    box.service(4, 0.04, RUNNING)  # judged only
    box.settle(5, 0.05)
    assert _ack(box) == (seq, REFUSED_STATE) and values["gain"] == 2.0
    assert [(e["kind"], e["cycle"], e["new"]) for e in events()] == [
        ("param", 2, 2.0), ("param_refused", 5, 3.0)]


def test_another_architecture_is_refused_with_one_line(monkeypatch, tmp_path, capsys):
    """On a weakly ordered CPU the lock-free blocks could hand over a half-written request or
    row: the mailbox and the ring refuse to start, and the command line says so in one line
    with exit code 2, before anything moves (no recording is created)."""
    monkeypatch.setattr(recorder_writer, "machine", lambda: "aarch64")
    with pytest.raises(ConfigError, match="x86-64"):
        Mailbox([], Sup())
    with pytest.raises(ConfigError, match="x86-64"):
        Recorder(tmp_path / "r.ehrec", ["t_s"], {})
    from ehss_rt.cli import main

    for extra in (["--console", "127.0.0.1:0"], []):
        path = tmp_path / "run.ehrec"
        code = main(["run", "--clock", "virtual", "--duration", "0.1", "--quiet", "--no-plot",
                     "--record", str(path), *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "aarch64" in err[0], err
        assert not path.exists()
    monkeypatch.setattr(recorder_writer, "machine", lambda: "x86_64")
    Mailbox([], Sup()).close()


def test_the_loop_keeps_an_open_lower_bound_open(tmp_path):
    """``safety.u_max_v`` and ``safety.velocity_max_mps`` live in (0, configured]: a command
    limit of 0 V, or -0.0, is not a limit the docs allow (docs/console.md), whatever a
    client sends. The block is written by hand from the layout in the mailbox's docstring
    (req_n at byte 8, who_len at 16, entries (index, value) float64 pairs at 64, the request
    byte last), as a console that checked nothing would; the loop refuses each (status 3,
    out of its range) and keeps 8 V; 0.5 V inside the range is taken."""
    values = {"safety.u_max_v": 8.0}
    binding = Binding("safety.u_max_v", 0.0, 10.0, lambda: values["safety.u_max_v"],
                      lambda v, t: values.__setitem__("safety.u_max_v", v), -1, lo_open=True)
    box = Mailbox([binding], Sup())
    rec = Recorder(tmp_path / "r.ehrec", ["t_s"], {}, rate_hz=100.0).open()
    box.audit = rec.audit
    try:
        for n, (asked, status) in enumerate(((0.0, 3), (-0.0, 3), (0.5, 1)), start=1):
            struct.pack_into("=Q", box.buf, 8, 1)
            struct.pack_into("=Q", box.buf, 16, 0)
            struct.pack_into("=dd", box.buf, 64, 0.0, asked)
            box.buf[0] = n
            serve(box, 10 * n, RUNNING)
            assert _ack(box) == (n, status), asked
        assert values["safety.u_max_v"] == 0.5
    finally:
        rec.close()
        box.close()


def test_live_values_give_up_on_a_publish_left_open(audited):
    """An odd live_seq (byte 3072, the layout in the mailbox's docstring) written by hand, as
    a loop stopped mid-publish leaves it: the reader raises LiveValuesStalled (a
    TimeoutError) instead of spinning; even again, the values read."""
    from ehss_rt.core.mailbox import LiveValuesStalled

    values = {"safety.u_max_v": 10.0, "gain": 1.0}
    box, client, _ = audited(values, {})
    seq = struct.unpack_from("=Q", box.buf, 3072)[0]
    struct.pack_into("=Q", box.buf, 3072, seq + 1)
    with pytest.raises(LiveValuesStalled, match="inside an update of its live values"):
        client.live_values(2)
    struct.pack_into("=Q", box.buf, 3072, seq + 2)
    assert client.live_values(2) == [10.0, 1.0]
