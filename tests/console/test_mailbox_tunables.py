"""The mailbox protocol, the change checks (fuzzed) and bumpless gain changes, in-process."""

from __future__ import annotations

import json
import math
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mailbox_serve import serve

from ehss_rt.config import load_config
from ehss_rt.console.server import strict_json
from ehss_rt.console.tunables import ChangeError, check_changes, declared
from ehss_rt.control import LevantDifferentiator, Pid, StaDo, SuperTwisting
from ehss_rt.core.mailbox import (
    ACK_CYCLE,
    ACK_SEQ,
    ACK_STATUS,
    APPLIED,
    REFUSED_INVALID,
    REFUSED_STATE,
    Binding,
    Mailbox,
    MailboxClient,
)
from ehss_rt.core.safety import RUNNING, STARTING, TRIPPED
from ehss_rt.reference import Sine


class FakeSupervisor:
    def __init__(self) -> None:
        self.state = STARTING
        self.trip = None


class Audited:
    """A mailbox whose audit goes into a real recording (its writer process formats the
    events); ``events()`` closes the recording and reads them back."""

    def __init__(self, tmp_path, values: dict[str, float], tighten: dict[str, int] | None = None,
                 judge=None) -> None:
        from ehss_rt.core.recorder import Recorder

        self.sup = FakeSupervisor()
        bindings = [Binding(name, 0.0, 10.0, (lambda n=name: values[n]),
                            (lambda v, t, n=name: values.__setitem__(n, v)),
                            (tighten or {}).get(name, 0)) for name in values]
        self.box = Mailbox(bindings, self.sup, judge)
        self.path = tmp_path / "audit.ehrec"
        self.rec = Recorder(self.path, ["t_s"], {}, rate_hz=100.0).open()
        self.box.audit = self.rec.audit

    def events(self) -> list[dict]:
        self.rec.close()
        with open(str(self.path) + ".events") as f:
            return [json.loads(line) for line in f]

    def close(self) -> None:
        self.rec.close()
        self.box.close()


def _mailbox(values: dict[str, float], tmp_path):
    a = Audited(tmp_path, values)
    return a.box, a.sup, a



def _status(buf) -> tuple[int, int, int]:
    return (struct.unpack_from("=Q", buf, ACK_SEQ)[0], struct.unpack_from("=Q", buf, ACK_STATUS)[0],
            struct.unpack_from("=Q", buf, ACK_CYCLE)[0])


def test_request_applied_atomically_at_the_boundary_and_acknowledged(tmp_path):
    values = {"a": 1.0, "b": 2.0}
    box, sup, audited = _mailbox(values, tmp_path)
    client = MailboxClient(box.name)
    try:
        seen = box.view[0]
        assert box.view[0] == seen  # nothing to do: the loop's compare is false
        seq = client.submit([(0, 3.0), (1, 4.0)], "op@127.0.0.1:1")
        assert box.view[0] != seen and client.busy()
        seen = serve(box, 6, sup.state)
        assert seen == seq and values == {"a": 3.0, "b": 4.0}
        assert _status(box.buf) == (seq, APPLIED, 7) and not client.busy()
        assert client.ack(2)["old"] == [1.0, 2.0]
        assert client.live_values(2) == [3.0, 4.0]
        # out of the loop's own range (the console should have refused it): nothing applied
        seq = client.submit([(0, 5.0), (1, 11.0)], "x")
        serve(box, 20, sup.state)
        assert _status(box.buf)[:2] == (seq, REFUSED_INVALID) and values["a"] == 3.0
        seq = client.submit([(5, 1.0)], "x")  # no such parameter
        serve(box, 30, sup.state)
        assert _status(box.buf)[:2] == (seq, REFUSED_INVALID)
        # the sequence byte wraps at 256 without a request being lost
        for i in range(300):
            seq = client.submit([(0, float(i % 10))], "x")
            seen = serve(box, 100 + 3 * i, sup.state)
            assert seen == seq == box.view[0] and values["a"] == float(i % 10)
            if i % 100 == 99:  # the writer drains the event ring every 20 ms
                time.sleep(0.1)
        events = audited.events()
        assert [(e["kind"], e["name"], e["old"], e["new"], e["cycle"], e["who"])
                for e in events[:2]] == [("param", "a", 1.0, 3.0, 7, "op@127.0.0.1:1"),
                                         ("param", "b", 2.0, 4.0, 7, "op@127.0.0.1:1")]
        assert [(e["kind"], e["cycle"]) for e in events[2:4]] == [("param_refused", 21),
                                                                 ("param_refused", 31)]
        assert len(events) == 4 + 300 and all(e["kind"] == "param" for e in events[4:])
    finally:
        client.close()
        audited.close()


def test_refused_while_tripped_and_the_trip_published(tmp_path):
    values = {"a": 1.0}
    box, sup, audited = _mailbox(values, tmp_path)
    client = MailboxClient(box.name)
    try:
        sup.state = RUNNING
        box.service(10, 0.01, sup.state)
        sup.state = TRIPPED
        sup.trip = "position_limit: 0.31 m > 0.295 m (cycle 20, t = 0.020 s)"
        seq = client.submit([(0, 2.0)], "x")
        serve(box, 20, sup.state)
        assert _status(box.buf)[:2] == (seq, REFUSED_STATE) and values["a"] == 1.0
        assert client.loop_status()["trip"].startswith("position_limit")
        events = audited.events()
        assert [e["new"] for e in events if e["kind"] == "state"] == ["running", "tripped"]
        assert [e.get("detail") for e in events if e["kind"] == "state"] == [None, sup.trip]
        refused = [e for e in events if e["kind"] == "param_refused"]
        assert [(e["name"], e["new"], e["old"]) for e in refused] == [("a", 2.0, 1.0)]
        assert "tripped" in refused[0]["reason"]
    finally:
        client.close()
        audited.close()


def _tunables():
    cfg = load_config(None, [])
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    ts = {t.name: t for t in declared(cfg, resolved)}
    live = {"controller.sta.k1": 4.7, "controller.sta.k2": 0.01, "safety.u_max_v": 10.0,
            "safety.position_min_m": 0.005, "safety.position_max_m": 0.295}
    return ts, live


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                max_size=3), max_leaves=6)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["controller.sta.k1", "controller.sta.k2",
                                        "safety.u_max_v", "safety.position_max_m", "bogus",
                                        "controller.do.b0"]), json_values, max_size=4)
       | json_values)
def test_check_changes_only_passes_finite_values_in_range(changes):
    ts, live = _tunables()
    try:
        clean = check_changes(changes, ts, live, position_m=0.1)
    except ChangeError as exc:
        assert str(exc)
        return
    assert clean and set(clean) <= set(ts)
    for name, x in clean.items():
        t = ts[name]
        assert isinstance(x, float) and math.isfinite(x) and t.min <= x <= t.max
        if t.tighten == "down":
            assert x <= live.get(name, math.inf)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=60) | st.binary(max_size=60).map(lambda b: b.decode("latin-1")))
def test_strict_json_raises_only_value_errors(text):
    try:
        value = strict_json(text)
    except ValueError:
        return
    json.dumps(value, allow_nan=False)  # whatever it accepts is plain JSON


def test_sta_gain_change_keeps_the_integrator():
    law = SuperTwisting(4.7, 0.01, 1e-3)
    for _ in range(100):
        law.step(0.1, 0.05)
    v = law.v
    law.set_gains(k1=2.0, k2=0.05)
    assert law.v == v
    u = law.step(0.1, 0.05)
    # Eq. 38 with the new k1 and the kept v (then v integrates with the new k2)
    assert u == pytest.approx(v - 2.0 * math.sqrt(0.05) * -1.0)
    with pytest.raises(ValueError, match=r"STA gains must be finite and >= 0, got k1=nan"):
        law.set_gains(k1=math.nan)


def test_sta_do_b0_change_keeps_the_compensation_voltage():
    law = StaDo(4.7, 0.01, 1e-3, b0=0.008)
    for i in range(500):
        law.step(0.1, 0.05 + 1e-5 * i)
    before = -law.rho_hat / law.b0
    law.set_gains(b0=0.016)
    assert -law.rho_hat / law.b0 == pytest.approx(before)


def test_pid_ki_change_keeps_the_integral_term():
    law = Pid(100.0, 2.0, 0.0, 0.02, 1e-3)
    for _ in range(200):
        law.step(0.1, 0.05)
    term = law.ki * law.integral
    law.set_gains(ki=8.0)
    assert law.ki * law.integral == pytest.approx(term)


def test_differentiator_bound_change_keeps_its_state():
    d = LevantDifferentiator(1.0, 1e-3)
    for i in range(100):
        d.step(0.001 * i)
    z, v = d.z, d.v
    d.set_bound(4.0)
    assert (d.z, d.v) == (z, v) and d.lam == 3.0 and d.alpha == pytest.approx(4.4)


def test_sine_frequency_change_keeps_the_phase():
    from ehss_rt.console.tunables import _sine_frequency

    ref = Sine(0.01, 2.0, 0.0, 0.0)
    ref.base_m = 0.1
    tau = 1.3
    x = ref.at(tau)
    _sine_frequency(ref, tau, 2.0)  # 0.5 Hz -> 2 Hz at tau
    assert ref.at(tau) == pytest.approx(x)
    assert ref.omega == pytest.approx(4 * math.pi)


@pytest.mark.parametrize("kind, sets", [
    ("step", ["reference.kind=\"step\""]),
    ("pulse", ["reference.kind=\"pulse\""]),
    ("sine", ["reference.kind=\"sine\"", "reference.period_s=2.0"]),
    ("ramp", ["reference.kind=\"ramp\"", "reference.rate_mps=0.01"]),
])
def test_every_reference_tunable_changes_what_the_reference_gives(kind, sets):
    """Set each declared reference tunable through its binding and see at() move by what the
    shape's formula says (amplitude, offset, frequency, ramp rate and travel)."""
    from ehss_rt.console.tunables import bind
    from ehss_rt.reference import make_reference

    cfg = load_config(None, sets)
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    ts = [t for t in declared(cfg, resolved) if t.name.startswith("reference.")]
    assert ts
    for t in ts:
        ref = make_reference(cfg["reference"])
        ref.base_m = 0.1
        (b,) = bind([t], None, ref, None, type("L", (), {"t_enable_s": 0.0})())
        tau = 0.3  # inside the first pulse / ramp, a quarter-ish into the sine
        before = ref.at(tau)
        new = {"reference.amplitude_m": 0.02, "reference.offset_m": 0.01,
               "reference.frequency_hz": 1.0, "reference.rate_mps": 0.02}[t.name]
        if (kind, t.name) == ("ramp", "reference.amplitude_m"):
            new = 0.002  # below the 0.003 m travelled by then: the bound shows
        b.set(new, tau)
        assert b.get() == pytest.approx(new)
        after = ref.at(tau)
        expected = {
            ("step", "reference.amplitude_m"): 0.1 + 0.02,
            ("pulse", "reference.amplitude_m"): 0.1 + 0.02,
            ("sine", "reference.amplitude_m"): 0.1 + 0.02 * math.sin(2 * math.pi * tau / 2.0),
            ("sine", "reference.frequency_hz"): before,  # phase kept at the change
            ("ramp", "reference.rate_mps"): 0.1 + 0.02 * tau,
            ("ramp", "reference.amplitude_m"): 0.1 + 0.002,
        }.get((kind, t.name), before + 0.01)  # the offset adds to every shape
        assert after == pytest.approx(expected), (kind, t.name)


@pytest.mark.parametrize("kind", ["sta", "sta_do", "ntsm", "pid"])
def test_every_gain_tunable_reaches_the_law(kind):
    from ehss_rt.console.tunables import bind
    from ehss_rt.control import make_controller

    cfg = load_config(None, [f"controller.kind=\"{kind}\""])
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    law = make_controller(resolved, 1e-3, 10.0)
    gains = [t for t in declared(cfg, resolved) if t.name.startswith("controller.")]
    assert len(gains) >= 2
    for b in bind(gains, law, None, None, None):
        new = b.get() * 1.5 + 0.01
        b.set(new, 0.0)
        assert b.get() == pytest.approx(new), b.name
    law.step(0.1, 0.05)  # still steps


def test_a_recording_written_again_starts_a_new_event_stream(tmp_path):
    from ehss_rt.core.recorder import Recorder, events_path, read_events

    path = tmp_path / "r.ehrec"
    for run in range(2):
        rec = Recorder(path, ["t_s", "cycle"], {}, rate_hz=100.0, overwrite=True).open()
        rec.append(0.0, 0.0)
        rec.audit.put(1, 0, 0.0, float(run), run + 1.0, b"x", b"test")
        rec.audit.publish()
        assert rec.close() == 1
        assert [e["old"] for e in read_events(path)] == [run]
    assert events_path(path).name == "r.ehrec.events"


def test_a_live_command_limit_reaches_the_laws_anti_windup():
    """One command limit (the README): lowering safety.u_max_v live moves the supervisor's
    clamp and the u_max the STA core's anti-windup integrates against, together. The STA's
    integrator at 7 V with the load below the target winds on against a 10 V limit; against
    the live 5 V limit the output is saturated and the integrator must hold."""
    from types import SimpleNamespace

    from ehss_rt.console.tunables import bind

    cfg = load_config(None)
    resolved = {**cfg["controller"], "kind": "sta_do"}
    law = StaDo(4.7, 0.01, 1e-3, u_max_v=10.0, b0=0.0078)
    sup = SimpleNamespace(u_max=10.0, pos_min=0.005, pos_max=0.295, vel_max=0.5)
    limit = {b.name: b for b in bind(declared(cfg, resolved), law, None, sup, None)}
    limit["safety.u_max_v"].set(5.0, 0.0)
    assert (sup.u_max, law.sta.u_max_v) == (5.0, 5.0)
    law.sta.v = 7.0
    for _ in range(50):
        assert abs(law.step(0.1, 0.099)) <= 5.0
    assert law.sta.v == 7.0


def test_the_loops_judge_keeps_the_references_levels_inside_the_live_limits(tmp_path):
    """make_judge on a live step and supervisor limits, through the loop's end of the mailbox
    (the console's check bypassed): base 0.1 m (set at enable) + offset + amplitude beyond
    0.295 m is refused naming safety.position_max_m; lowering the high limit below a target
    already set, or the low limit above the base, likewise; the limits may not cross."""
    from types import SimpleNamespace

    from ehss_rt.console.tunables import bind, make_judge
    from ehss_rt.core.mailbox import REFUSED_LIMITS, REFUSED_TARGET
    from ehss_rt.reference import Step

    cfg = load_config(None)
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    tunables = declared(cfg, resolved)
    step = Step(0.1, 0.0, 0.0)
    step.base_m = 0.1
    sup = SimpleNamespace(state=RUNNING, trip=None, u_max=10.0, pos_min=0.005, pos_max=0.295,
                          vel_max=0.5)
    law = StaDo(4.7, 0.01, 1e-3, u_max_v=10.0, b0=0.0078)
    loop = SimpleNamespace(relative_reference=True, t_enable_s=0.0)
    box = Mailbox(bind(tunables, law, step, sup, loop), sup, *make_judge(tunables, step, loop))
    rec_path = tmp_path / "r.ehrec"
    from ehss_rt.core.recorder import Recorder

    rec = Recorder(rec_path, ["t_s"], {}, rate_hz=100.0).open()
    box.audit = rec.audit
    client = MailboxClient(box.name)
    at = {t.name: j for j, t in enumerate(tunables)}
    try:
        def change(**values):
            client.submit([(at[k.replace("__", ".")], v) for k, v in values.items()], "x")
            serve(box, 1, RUNNING)
            return client.ack(len(values))

        ack = change(reference__amplitude_m=0.2)  # 0.1 + 0.2 = 0.3 > 0.295
        assert ack["status"] == REFUSED_TARGET and step.amplitude_m == 0.1
        assert tunables[ack["index"]].name == "safety.position_max_m"
        assert ack["asked"] == pytest.approx(0.3) and ack["live"] == 0.295
        ack = change(reference__amplitude_m=0.15, reference__offset_m=0.05)
        assert ack["status"] == REFUSED_TARGET and step.offset_m == 0.0
        assert change(reference__amplitude_m=0.19)["status"] == APPLIED  # 0.29 m
        ack = change(safety__position_max_m=0.25)  # below the 0.29 m target now set
        assert ack["status"] == REFUSED_TARGET and sup.pos_max == 0.295
        ack = change(safety__position_min_m=0.12)  # above the base level 0.1 m
        assert ack["status"] == REFUSED_TARGET and sup.pos_min == 0.005
        assert tunables[ack["index"]].name == "safety.position_min_m"
        ack = change(safety__position_min_m=0.25, safety__position_max_m=0.24)
        assert ack["status"] == REFUSED_LIMITS and (sup.pos_min, sup.pos_max) == (0.005, 0.295)
        assert change(safety__position_max_m=0.292)["status"] == APPLIED  # above 0.29 m
        assert client.live_values(len(tunables))[at["safety.position_max_m"]] == 0.292
    finally:
        client.close()
        rec.close()
        box.close()
# -- each refusal of check_changes, by its message ----------------------------------------------

@pytest.mark.parametrize(("changes", "message"), [
    ([1.0], r"^expected a JSON object \{\"name\": value, \.\.\.\}$"),
    ({}, r"^no values given$"),
    ({f"k{i}": 1.0 for i in range(33)}, r"^at most 32 values per change$"),
    ({"bogus": 1.0}, r"^unknown parameter 'bogus' \(tunable: controller\.sta\.k1, "),
    ({"controller.sta.k1": True}, r"^controller\.sta\.k1: expected a number, got bool True$"),
    ({"controller.sta.k1": "4.7"}, r"^controller\.sta\.k1: expected a number, got str '4\.7'$"),
    ({"controller.sta.k1": 10 ** 400}, r"^controller\.sta\.k1: 1000000000000000000\d\.\.\. is "
                                       r"too large$"),
    ({"controller.sta.k1": math.inf}, r"^controller\.sta\.k1: inf is not a finite number$"),
    ({"controller.sta.k1": -0.5}, r"^controller\.sta\.k1: -0\.5 out of range: must be >= 0\.0 "
                                  r"V/m\^0\.5$"),
    ({"controller.sta.k1": 100.5}, r"^controller\.sta\.k1: 100\.5 out of range: must be <= "
                                   r"100\.0 V/m\^0\.5$"),
    ({"controller.do.b0": 1e-5}, r"^controller\.do\.b0: 1e-05 out of range: must be > 1e-05 "
                                 r"m/s/V$"),
    ({"safety.u_max_v": 0.0}, r"^safety\.u_max_v: 0\.0 out of range: must be > 0\.0 V$"),
    ({"safety.u_max_v": 10.5}, r"^safety\.u_max_v: 10\.5 out of range: must be <= 10\.0 V "
                               r"\(limits may only be tightened while live\)$"),
    ({"safety.position_min_m": 0.004}, r"^safety\.position_min_m: 0\.004 out of range: must be "
                                       r">= 0\.005 m \(limits may only be tightened while "
                                       r"live\)$"),
    ({"safety.position_min_m": 0.3}, r"^safety\.position_min_m \(0\.3\) must stay below "
                                     r"safety\.position_max_m \(0\.295\)$"),
    ({"safety.position_max_m": 0.05}, r"^position limits \[0\.005, 0\.05\] m would not contain "
                                      r"the load \(at 0\.1000 m\): that would trip at once$"),
    ({"safety.position_min_m": 0.1}, r"^position limits \[0\.1, 0\.295\] m would not contain "),
])
def test_check_changes_refuses_with_a_message_naming_the_key_and_the_bound(changes, message):
    ts, live = _tunables()
    with pytest.raises(ChangeError, match=message):
        check_changes(changes, ts, live, position_m=0.1)


@pytest.mark.parametrize(("name", "old", "new", "way"), [
    ("safety.u_max_v", 5.0, 6.0, "raised"), ("safety.position_max_m", 0.2, 0.25, "raised"),
    ("safety.position_min_m", 0.05, 0.04, "lowered")])
def test_a_live_limit_may_only_tighten_from_its_current_value(name, old, new, way):
    ts, live = _tunables()
    live[name] = old
    with pytest.raises(ChangeError, match=rf"^{name}: {new!r} would loosen the limit "
                                          rf"\({old!r} \w+\); limits may only be tightened "
                                          rf"while live, not {way}$"):
        check_changes({name: new}, ts, live, position_m=0.1)
    tighter = old - 0.5 * abs(new - old) if way == "raised" else old + 0.5 * abs(new - old)
    assert check_changes({name: tighter}, ts, live, position_m=0.1) == {name: tighter}
    assert check_changes({name: old}, ts, live, position_m=0.1) == {name: old}  # no change


def test_check_changes_passes_values_on_their_bounds_and_within():
    ts, live = _tunables()
    assert check_changes({"controller.sta.k1": 0, "controller.sta.k2": 100.0}, ts, live) == {
        "controller.sta.k1": 0.0, "controller.sta.k2": 100.0}
    assert check_changes({"safety.position_min_m": 0.005, "safety.position_max_m": 0.2}, ts,
                         live, position_m=0.1) == {"safety.position_min_m": 0.005,
                                                   "safety.position_max_m": 0.2}
    assert check_changes({f"controller.sta.k{1 + i % 2}": 1.0 for i in range(2)}, ts, live,
                         max_entries=2)
    # The load's position is checked only when a position limit changes, and only if finite.
    assert check_changes({"controller.sta.k1": 1.0}, ts, live, position_m=0.299)
    assert check_changes({"safety.position_max_m": 0.05}, ts, live, position_m=math.nan)
    assert check_changes({"safety.position_max_m": 0.05}, ts, live, position_m=None)
    # a lone limit with no live counterpart: nothing to compare it with
    assert check_changes({"safety.position_max_m": 0.05}, ts, {}, position_m=0.1)


# -- which parameters a run offers, with their ranges --------------------------------------------

def _declared(*sets: str, **safety: float) -> dict[str, object]:
    cfg = load_config(None, list(sets))
    cfg["safety"].update(safety)
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    return {t.name: t for t in declared(cfg, resolved)}


@pytest.mark.parametrize(("kind", "gains"), [
    ("sta", ["controller.sta.k1", "controller.sta.k2"]),
    ("sta_do", ["controller.sta.k1", "controller.sta.k2", "controller.do.b0",
                "controller.do.w_q_rad_s", "controller.differentiator.L"]),
    ("ntsm", ["controller.ntsm.k3", "controller.ntsm.k4", "controller.ntsm.beta1",
              "controller.differentiator.L"]),
    ("pid", ["controller.pid.kp", "controller.pid.ki", "controller.pid.kd",
             "controller.pid.tf_s"]),
])
def test_each_law_offers_its_own_gains_in_order(kind, gains):
    ts = _declared(f'controller.kind="{kind}"')
    assert [n for n in ts if n.startswith("controller.")] == gains


def test_the_differentiator_bound_is_offered_only_when_it_sets_lambda_and_alpha():
    assert "controller.differentiator.L" not in _declared(
        'controller.kind="sta_do"', "controller.differentiator.lambda=3.0",
        "controller.differentiator.alpha=1.1")


@pytest.mark.parametrize(("sets", "refs"), [
    (['reference.kind="step"'], {"reference.amplitude_m": (-0.3, 0.3),
                                 "reference.offset_m": (-0.3, 0.3)}),
    (['reference.kind="sine"', "reference.period_s=2.0"], {
        "reference.amplitude_m": (-0.3, 0.3), "reference.offset_m": (-0.3, 0.3),
        "reference.frequency_hz": (1e-3, 50.0)}),
    (['reference.kind="ramp"'], {"reference.amplitude_m": (0.0, 0.3),
                                 "reference.offset_m": (-0.3, 0.3),
                                 "reference.rate_mps": (-1.0, 1.0)}),
])
def test_each_reference_offers_its_own_shape_with_ranges_in_the_stroke(sets, refs):
    ts = _declared(*sets)
    got = {n: (t.min, t.max) for n, t in ts.items() if n.startswith("reference.")}
    assert got == refs
    assert ts["reference.offset_m"].unit == "m"


def test_the_safety_limits_are_offered_to_tighten_from_the_run_s_own():
    ts = _declared(u_max_v=8.0, position_min_m=0.01, position_max_m=0.25, velocity_max_mps=0.4)
    rows = {n: (t.min, t.max, t.tighten, t.min_exclusive, t.unit)
            for n, t in ts.items() if n.startswith("safety.")}
    assert rows == {"safety.u_max_v": (0.0, 8.0, "down", True, "V"),
                    "safety.position_min_m": (0.01, 0.3, "up", False, "m"),
                    "safety.position_max_m": (0.0, 0.25, "down", False, "m"),
                    "safety.velocity_max_mps": (0.0, 0.4, "down", True, "m/s")}
    assert "safety.velocity_max_mps" not in _declared(velocity_max_mps=0.0)  # off stays off


def test_a_tunable_describes_itself_for_the_page():
    t = _declared()["controller.sta.k1"]
    assert t.describe(4.7) == {"name": "controller.sta.k1", "unit": "V/m^0.5", "min": 0.0,
                               "max": 100.0, "doc": "STA proportional gain (Eq. 38)",
                               "tighten": "", "min_exclusive": False, "type": "float",
                               "value": 4.7}


# -- the setters reach the live objects ---------------------------------------------------------

def test_live_position_and_speed_limits_reach_the_supervisor_and_trip_there():
    """Through the bindings onto a real Supervisor: a tightened limit is what the next
    check judges by."""
    from ehss_rt.drivers.base import OK, PositionSample

    from ehss_rt.console.tunables import bind
    from ehss_rt.core.safety import Supervisor

    class Valve:
        def enable(self) -> None: ...

        def safe(self) -> None: ...

    ts = _declared()
    cfg = load_config(None)
    sup = Supervisor(cfg["safety"], 1e-3, Valve())
    names = ["safety.position_min_m", "safety.position_max_m", "safety.velocity_max_mps",
             "safety.u_max_v"]
    b = {x.name: x for x in bind([ts[n] for n in names], None, None, sup, None)}
    for name, new in [("safety.position_min_m", 0.02), ("safety.position_max_m", 0.2),
                      ("safety.velocity_max_mps", 0.25), ("safety.u_max_v", 4.0)]:
        b[name].set(new, 0.0)
        assert b[name].get() == new, name
    assert (sup.pos_min, sup.pos_max, sup.vel_max, sup.u_max) == (0.02, 0.2, 0.25, 4.0)
    sample = PositionSample()
    k = 0
    while sup.state == STARTING:
        sample.set(0.1, k * 1_000_000, OK, "")
        sup.check(k, 0.0, sample, 0.0)
        k += 1
    sample.set(0.21, k * 1_000_000, OK, "")  # inside the old 0.295, beyond the new 0.2
    sup.check(k, 0.0, sample, 0.0)
    assert sup.state == TRIPPED and sup.trip.kind == "position_limit"


def test_a_live_command_limit_never_raises_a_laws_tighter_own_limit():
    from types import SimpleNamespace

    from ehss_rt.console.tunables import _tighten_command_limit

    law = StaDo(4.7, 0.01, 1e-3, u_max_v=3.0, b0=0.0078)
    sup = SimpleNamespace(u_max=10.0)
    _tighten_command_limit(law, sup, 5.0)
    assert (sup.u_max, law.sta.u_max_v) == (5.0, 3.0)
    _tighten_command_limit(law, sup, 2.0)
    assert (sup.u_max, law.sta.u_max_v) == (2.0, 2.0)


def test_a_frequency_change_before_the_sine_starts_moves_no_start():
    from ehss_rt.console.tunables import _sine_frequency

    ref = Sine(0.01, 2.0, 0.0, 0.5)  # starts at 0.5 s
    _sine_frequency(ref, 0.5, 2.0)  # at its start: nothing has turned yet
    assert ref.start_s == 0.5 and ref.omega == pytest.approx(4 * math.pi)


def test_the_live_gain_setters_are_bumpless_through_their_bindings():
    """set_gains / set_bound reached through the console's bindings on real laws: the law's
    state is kept and the new gain is what the next step uses."""
    from ehss_rt.console.tunables import bind
    from ehss_rt.control import make_controller

    cfg = load_config(None, ['controller.kind="sta_do"'])
    resolved = {**cfg["controller"], "do": {**cfg["controller"]["do"], "b0": 0.0078}}
    law = make_controller(resolved, 1e-3, 10.0)
    b = {x.name: x for x in bind(declared(cfg, resolved), law, None, None, None)}
    for i in range(200):
        law.step(0.1, 0.05 + 1e-5 * i)
    v, z = law.sta.v, law.diff.z
    b["controller.sta.k1"].set(2.0, 0.0)
    b["controller.sta.k2"].set(0.02, 0.0)
    b["controller.differentiator.L"].set(4.0, 0.0)
    assert (law.sta.k1, law.sta.k2, law.sta.v) == (2.0, 0.02, v)
    assert (law.diff.L, law.diff.z, law.diff.lam) == (4.0, z, 3.0)  # lambda = 1.5 sqrt(L)
    with pytest.raises(ValueError, match=r"k1=-1\.0"):
        b["controller.sta.k1"].set(-1.0, 0.0)  # the law is its own last judge


# Each gain's unit (from its equation: Eq. 38 u = -k1 |s|^(1/2) sgn(s) + v with s in m and u in
# V gives k1 in V/m^0.5, v' = -k2 sgn(s) gives k2 in V/s) and its live-tuning window (the
# module's docstring: wide enough for any sensible gain, narrow enough to refuse a typo).
GAIN_ROWS = {
    "controller.sta.k1": ("V/m^0.5", 0.0, 100.0, False),
    "controller.sta.k2": ("V/s", 0.0, 100.0, False),
    "controller.do.b0": ("m/s/V", 1e-5, 1.0, True),
    "controller.do.w_q_rad_s": ("rad/s", 1e-3, 100.0, True),
    "controller.differentiator.L": ("m/s^2", 1e-6, 1000.0, True),
    "controller.ntsm.k3": ("V/m^0.5", 0.0, 100.0, False),
    "controller.ntsm.k4": ("V/s", 0.0, 100.0, False),
    "controller.ntsm.beta1": ("s^(5/3)/m^(2/3)", 0.0, 100.0, False),
    "controller.pid.kp": ("V/m", 0.0, 10000.0, False),
    "controller.pid.ki": ("V/(m s)", 0.0, 10000.0, False),
    "controller.pid.kd": ("V s/m", 0.0, 1000.0, False),
    "controller.pid.tf_s": ("s", 1e-5, 1.0, True),
}


@pytest.mark.parametrize("kind", ["sta", "sta_do", "ntsm", "pid"])
def test_each_gain_has_its_unit_and_live_window(kind):
    ts = _declared(f'controller.kind="{kind}"')
    for name, t in ts.items():
        if name.startswith("controller."):
            assert (t.unit, t.min, t.max, t.min_exclusive) == GAIN_ROWS[name], name
            assert t.tighten == "" and t.doc, name
    eq = {"sta": "Eq. 38", "sta_do": "Eq. 38", "ntsm": "Eq. 44", "pid": None}[kind]
    if eq:
        assert any(eq in t.doc for t in ts.values())


def test_a_reference_tunable_s_doc_is_the_schema_s_unless_it_says_more():
    from ehss_rt.config import REFERENCE

    ts = _declared('reference.kind="step"')
    assert ts["reference.offset_m"].doc == REFERENCE["offset_m"].doc
    assert ts["reference.amplitude_m"].doc == (
        "step target (from the base), pulse / sine amplitude")


def test_check_changes_messages_cut_a_long_name_and_omit_an_empty_unit():
    from ehss_rt.console.tunables import Tunable

    ts, live = _tunables()
    with pytest.raises(ChangeError, match=rf"^unknown parameter '{'n' * 60}' \(tunable: "):
        check_changes({"n" * 80: 1.0}, ts, live)
    bare = {"x": Tunable("x", "", 0.0, 1.0, "a unitless value")}
    with pytest.raises(ChangeError, match=r"^x: 2\.0 out of range: must be <= 1\.0$"):
        check_changes({"x": 2.0}, bare, {})


def test_position_limits_may_not_meet_nor_put_the_load_on_a_limit():
    ts, live = _tunables()
    with pytest.raises(ChangeError, match=r"must stay below"):
        check_changes({"safety.position_min_m": 0.2, "safety.position_max_m": 0.2}, ts, live)
    with pytest.raises(ChangeError, match=r"would not contain the load \(at 0\.2000 m\)"):
        check_changes({"safety.position_max_m": 0.2}, ts, live, position_m=0.2)
    with pytest.raises(ChangeError, match=r"would not contain the load \(at 0\.0500 m\)"):
        check_changes({"safety.position_min_m": 0.05}, ts, live, position_m=0.05)


def test_a_binding_carries_the_tunable_s_range_for_the_loop_to_judge():
    from ehss_rt.console.tunables import bind

    ts = _declared()
    (b,) = bind([ts["safety.position_max_m"]], None, None, object(), None)
    assert (b.name, b.lo, b.hi) == ("safety.position_max_m", 0.0, 0.295)


def test_a_frequency_change_through_its_binding_keeps_the_phase_at_the_sine_s_own_time():
    """The loop enabled at 0.5 s, so its t = 0.8 s is the reference's tau = 0.3 s; the sine
    started at 0.1 s. After 0.5 Hz -> 2 Hz the value at tau is unchanged and the new
    frequency shows 0.25 s later: omega_new (tau' - start_new) with start_new from
    omega_old (tau - 0.1) = omega_new (tau - start_new)."""
    from types import SimpleNamespace

    from ehss_rt.console.tunables import bind

    ts = _declared('reference.kind="sine"', "reference.period_s=2.0")
    ref = Sine(0.01, 2.0, 0.0, 0.1)
    ref.base_m = 0.1
    (b,) = bind([ts["reference.frequency_hz"]], None, ref, None,
                SimpleNamespace(t_enable_s=0.5))
    before = ref.at(0.3)
    b.set(2.0, 0.8)
    assert b.get() == pytest.approx(2.0) and ref.omega == pytest.approx(4 * math.pi)
    assert ref.at(0.3) == pytest.approx(before, abs=1e-15)
    start_new = 0.3 - math.pi * (0.3 - 0.1) / (4 * math.pi)
    assert ref.start_s == pytest.approx(start_new)
    assert ref.at(0.55) == pytest.approx(0.1 + 0.01 * math.sin(4 * math.pi * (0.55 - start_new)))


def test_a_live_command_limit_passes_over_a_law_without_its_own_limit():
    from types import SimpleNamespace

    from ehss_rt.console.tunables import _tighten_command_limit

    law, sup = SimpleNamespace(), SimpleNamespace(u_max=10.0)  # e.g. an open-loop test law
    _tighten_command_limit(law, sup, 5.0)
    assert sup.u_max == 5.0 and not hasattr(law, "u_max_v")


@pytest.mark.parametrize("fixed", ["lambda=3.0", "alpha=1.1"])
def test_a_differentiator_with_either_gain_fixed_offers_no_bound(fixed):
    """L sets lambda and alpha (1.5 sqrt(L), 1.1 L) only where they are not given: with
    either one fixed, changing L would move only the other, so L is not offered."""
    assert "controller.differentiator.L" not in _declared(
        'controller.kind="ntsm"', f"controller.differentiator.{fixed}")


def test_the_pulse_and_sine_offer_their_amplitude_and_the_sine_its_frequency_in_hz():
    ts = _declared('reference.kind="pulse"')
    assert (ts["reference.amplitude_m"].min, ts["reference.amplitude_m"].max) == (-0.3, 0.3)
    ts, live = _declared('reference.kind="sine"', "reference.period_s=2.0"), {}
    f = ts["reference.frequency_hz"]
    assert (f.unit, f.min_exclusive, f.doc) == ("Hz", False, "sine frequency (saved as period_s)")
    assert check_changes({"reference.frequency_hz": 1e-3}, ts, live) == {
        "reference.frequency_hz": 1e-3}  # the bound itself is allowed
    ramp = _declared('reference.kind="ramp"')["reference.amplitude_m"]
    assert ramp.doc == "ramp travel (a bound on |travel|)"


def test_the_safety_tunables_carry_the_schema_s_docs():
    from ehss_rt.config import SAFETY

    ts = _declared()
    for key in ("u_max_v", "position_min_m", "position_max_m", "velocity_max_mps"):
        assert ts[f"safety.{key}"].doc == SAFETY[key].doc, key


def test_each_gain_that_has_an_equation_cites_it():
    cites = {name: t.doc for kind in ("sta_do", "ntsm") for name, t in
             _declared(f'controller.kind="{kind}"').items() if name.startswith("controller.")}
    eq = {"controller.sta.k1": 38, "controller.sta.k2": 38, "controller.ntsm.k3": 44,
          "controller.ntsm.k4": 44, "controller.ntsm.beta1": 43,
          "controller.differentiator.L": 40}
    for name, number in eq.items():
        assert cites[name].endswith(f" (Eq. {number})"), name
