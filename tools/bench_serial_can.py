"""Read latency of the serial and CAN drivers in a 1 kHz-style loop, beside the protocol floor.

Each case starts the HIL plant server of its path (a real process behind a pty, as in
``ehss-rt run config/hil-*.toml``), opens the drivers on it and runs a loop on absolute
deadlines (sleep, then spin, like the controller's real clock) that calls ``read()`` and the
valve transport's ``write_volts()`` once per cycle. Reported per case: read and write latency
p50 / p99 / max, the fresh-sample rate sustained (samples with a new stamp per second), the
sample age, the share of cycles whose I/O alone overran the period, and the protocol floor --
the time the bytes need on the wire at the configured baud (serial: frame bytes x 10 / baud;
SLCAN: ASCII line length x 10 / tty baud; the CAN frame itself at the bus bit rate).

The in-process ``virtual`` CAN cases separate the reception strategy from the slcan
interface's cost: same driver, a python-can bus with no serial parsing behind it.

The in-process cases measure what the checks added for issue 8 cost, beside the drivers as
they were before them (``--old-rev``, loaded from git into a private package, same run):

* ``checks-cost-serial`` / ``checks-cost-can``: ``read()`` with one new frame per cycle, old and
  new drivers interleaved in blocks (so both see the same machine);
* ``backlog-age``: a 600-frame backlog after a reader stall: the time the first ``read()``
  takes, and the age it reports beside the value's true age (the peer encodes when each value
  was taken in the value itself);
* ``worst-case-blocking``: the longest ``read()`` / ``write_volts()`` of each driver while the
  peer is silent, trickles bytes, sends half frames or floods, beside the call's budget.

    python tools/bench_serial_can.py [--seconds 3] [--priority 80] [--cases a,b,...]

Prints one JSON object. Figures depend on the machine; compare cases on one machine.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

import can  # noqa: E402
from ehss_rt.drivers import can_bus as cb  # noqa: E402
from ehss_rt.drivers import load  # noqa: E402
from ehss_rt.drivers import serial_codec as codec  # noqa: E402
from ehss_rt.drivers.atos_dhzo import load_transport  # noqa: E402
from ehss_rt.drivers.base import OK  # noqa: E402
from ehss_rt.drivers.can_position import CanPositionSensor, encode_position  # noqa: E402
from ehss_rt.drivers.serial_adc import SerialAdcSensor  # noqa: E402

from ehss_rt.config import _validate, load_config  # noqa: E402
from ehss_rt.hil.launch import start_server  # noqa: E402

CASES: dict[str, tuple[str, tuple[str, ...]]] = {
    "serial-binary-stream": ("hil-serial.toml", ()),
    "serial-ascii-stream": ("hil-serial.toml", ('sensor.framing="ascii"',)),
    "serial-binary-poll-pipelined": ("hil-serial.toml", ('sensor.mode="poll"',)),
    "serial-binary-poll-wait": ("hil-serial.toml", ('sensor.mode="poll"',
                                                    "sensor.poll_wait_us=600")),
    "slcan-notifier": ("hil-can.toml", ()),
    "slcan-poll": ("hil-can.toml", ('sensor.rx="poll"', 'valve.can.rx="poll"')),
    "slcan-sync-notifier": ("hil-can.toml", ('sensor.transmission="sync"',
                                             "sensor.sync_period_us=1000")),
    "virtual-notifier": ("", ('sensor.rx="notifier"',)),
    "virtual-poll": ("", ('sensor.rx="poll"',)),
    "checks-cost-serial": ("@", ()),
    "checks-cost-can": ("@", ()),
    "backlog-age": ("@", ()),
    "worst-case-blocking": ("@", ()),
    "canopen-master": ("@", ()),
}

OLD_REV = "10caa92"  # the drivers before issue 8's checks
LEGACY_MODULES = ("serial_codec", "device_clock", "serial_link", "serial_adc", "can_bus",
                  "can_position")


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def stats_us(ns: list[int]) -> dict[str, float]:
    us = [v * 1e-3 for v in ns]
    return {"p50": round(pct(us, 0.5), 1), "p99": round(pct(us, 0.99), 1),
            "max": round(max(us), 1) if us else float("nan")}


def floor(cfg: dict[str, Any]) -> dict[str, Any]:
    s = cfg["sensor"]
    if s["driver"] == "serial":
        if s["framing"] == "binary":
            sample = codec.frame_len(codec.SAMPLE, len(s["sync"]))
            request = codec.frame_len(codec.REQUEST, len(s["sync"]))
        else:
            sample = len(codec.encode_ascii(255, -2_000_000, s["ascii_checksum"]))
            request = len(codec.encode_ascii_request(255))
        baud = s["baudrate"]
        out: dict[str, Any] = {"baud": baud, "sample_bytes": sample,
                               "sample_wire_us": round(sample * 10 / baud * 1e6, 1)}
        if s["mode"] == "poll":
            out["request_bytes"] = request
            out["round_trip_wire_us"] = round((sample + request) * 10 / baud * 1e6, 1)
        dac = codec.frame_len(codec.DAC, len(s["sync"]))
        out["dac_frame_bytes"] = dac
        out["dac_wire_us"] = round(dac * 10 / baud * 1e6, 1)
        return out
    size = max(s["byte_offset"] + s["size"], 4)
    line = 1 + 3 + 1 + 2 * size + 1  # t iii l dd.. CR
    tty = s["slcan"]["tty_baudrate"]
    bits = 47 + 8 * size  # CAN 2.0A frame, before bit stuffing
    return {"slcan_line_chars": line, "tty_baud": tty,
            "slcan_line_us": round(line * 10 / tty * 1e6, 1),
            "can_frame_bits": bits, "can_bitrate": s["bitrate"],
            "can_frame_us": round(bits / s["bitrate"] * 1e6, 1) if s["bitrate"] else None,
            "can_frame_us_worst_stuffing": round((bits + (34 + 8 * size - 1) // 4)
                                                 / s["bitrate"] * 1e6, 1) if s["bitrate"]
            else None}


def loop(sensor: Any, writer: Any, seconds: float, period_s: float = 1e-3,
         spin_s: float = 150e-6) -> dict[str, Any]:
    read_ns: list[int] = []
    write_ns: list[int] = []
    ages: list[int] = []
    fresh = 0
    overrun = 0
    statuses = {0: 0, 1: 0, 2: 0}
    last_stamp = -1
    n = int(seconds / period_s)
    period_ns = int(period_s * 1e9)
    deadline = time.monotonic_ns() + period_ns
    perf = time.perf_counter_ns
    for k in range(n):
        left = deadline - time.monotonic_ns()
        if left > spin_s * 1e9:
            time.sleep((left - spin_s * 1e9) * 1e-9)
        while time.monotonic_ns() < deadline:
            pass
        t0 = perf()
        sample = sensor.read()
        t1 = perf()
        if writer is not None:
            writer(0.001 * (k % 100))
        t2 = perf()
        read_ns.append(t1 - t0)
        write_ns.append(t2 - t1)
        statuses[sample.status] += 1
        if sample.status == OK:
            ages.append(sample.age_ns)
        if sample.stamp_ns != last_stamp:
            fresh += 1
            last_stamp = sample.stamp_ns
        if t2 - t0 > period_ns:
            overrun += 1
        deadline += period_ns
        now = time.monotonic_ns()
        if now > deadline + 10 * period_ns:  # far behind: rejoin the grid
            deadline = now + period_ns
    out: dict[str, Any] = {
        "cycles": n,
        "read_us": stats_us(read_ns),
        "fresh_samples_per_s": round(fresh / seconds, 1),
        "age_us": stats_us(ages),
        "io_overrun_cycles": overrun,
        "status_counts": {"ok": statuses[0], "stale": statuses[1], "fault": statuses[2]},
    }
    if writer is not None:
        out["write_us"] = stats_us(write_ns)
    return out


def hil_case(config: str, sets: tuple[str, ...], seconds: float) -> dict[str, Any]:
    cfg = load_config(ROOT / "config" / config, list(sets))
    extra = [a for s in sets for a in ("--set", s)]
    server, live = start_server(cfg, extra)
    try:
        s_cls = load("sensor", live["sensor"]["driver"])
        sensor = s_cls(live["sensor"], live)
        name = live["valve"]["transport"]
        transport = load_transport(name)(live["valve"][name], live)
        with sensor:
            transport.open()
            try:
                transport.set_enable(False)
                result = loop(sensor, transport.write_volts, seconds)
            finally:
                transport.close()
            extra_info: dict[str, Any] = {}
            if isinstance(sensor, CanPositionSensor) and sensor.shared is not None:
                sh = sensor.shared
                extra_info = {"rx_frames": sh.rx_frames, "rx_overflows": sh.rx_overflows,
                              "rx_budget_hits": sh.rx_budget_hits, "rx_thread": sh.rx_sched,
                              "tx_errors": sh.tx_errors}
            elif isinstance(sensor, SerialAdcSensor):
                extra_info = {"seq_gaps": sensor.seq_gaps, "crc_errors": sensor.crc_errors,
                              "timeouts": sensor.timeouts,
                              "low_latency": sensor.link.low_latency if sensor.link else None}
        result.update(extra_info)
        result["protocol_floor"] = floor(live)
        return result
    finally:
        server.stop()


def virtual_case(sets: tuple[str, ...], seconds: float) -> dict[str, Any]:
    """The CAN driver on python-can's virtual bus, a thread sending a TPDO every 1 ms."""
    channel = f"bench-{os.getpid()}"
    rx = sets[0].split("=")[1].strip('"')
    opts = _validate(CanPositionSensor.OPTIONS,
                     {"interface": "virtual", "channel": channel, "bitrate": 0, "rx": rx,
                      "heartbeat_timeout_ms": 0.0, "open_timeout_s": 1.0, "nmt_start": False},
                     "sensor")
    node = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()

    def transmitter() -> None:
        k = 0
        nxt = time.monotonic()
        while not stop.is_set():
            k += 1
            node.send(can.Message(arbitration_id=cb.TPDO1 + 1, is_extended_id=False,
                                  data=encode_position(50_000 + k % 10, 4, False, "little")))
            nxt += 1e-3
            time.sleep(max(0.0, nxt - time.monotonic()))

    t = threading.Thread(target=transmitter, daemon=True)
    t.start()
    try:
        with CanPositionSensor(opts, {}) as sensor:
            result = loop(sensor, None, seconds)
            sh = sensor.shared
            if sh is not None:
                result.update({"rx_frames": sh.rx_frames, "rx_overflows": sh.rx_overflows})
    finally:
        stop.set()
        t.join()
        node.shutdown()
    return result


# -- the old drivers, from git, for the same-run comparison ----------------------------------


def legacy_drivers(rev: str) -> dict[str, Any]:
    """The modules of LEGACY_MODULES at ``rev``, importing each other (not today's)."""
    import subprocess
    import sys
    import types

    pkg = f"_legacy_{rev}"
    mods: dict[str, Any] = {}
    package = types.ModuleType(pkg)
    package.__path__ = []
    sys.modules[pkg] = package
    for name in LEGACY_MODULES:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:drivers/{name}.py"],
                             capture_output=True, text=True, check=True).stdout
        for other in LEGACY_MODULES:
            src = src.replace(f"from ehss_rt.drivers import {other}", f"from {pkg} import {other}")
            src = src.replace(f"from ehss_rt.drivers.{other} import", f"from {pkg}.{other} import")
        mod = types.ModuleType(f"{pkg}.{name}")
        mod.__file__ = f"<{rev}:drivers/{name}.py>"
        sys.modules[mod.__name__] = mod
        setattr(package, name, mod)
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)  # noqa: S102 - our own history
        mods[name] = mod
    return mods


class _Pty:
    def __init__(self) -> None:
        import pty
        import tty

        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            pass

    def drain(self) -> None:
        try:
            while os.read(self.master, 65536):
                pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


COUNTS_BASE = 500_000  # inside NE43's range at the default calibration


def _serial_sensor(cls: Any, path: str, **over: Any) -> Any:
    opts = _validate(cls.OPTIONS, {"port": path, "open_timeout_s": 0.0, "stale_after_ms": 3.0,
                                   "fault_after_ms": 20.0, **over}, "sensor")
    return cls(opts, {})


def checks_cost_serial(seconds: float, old: dict[str, Any]) -> dict[str, Any]:
    """read() with one new frame per cycle: old and new drivers, interleaved blocks."""
    ptys = {"old": _Pty(), "new": _Pty()}
    sensors = {"old": _serial_sensor(old["serial_adc"].SerialAdcSensor, ptys["old"].path),
               "new": _serial_sensor(SerialAdcSensor, ptys["new"].path)}
    times: dict[str, list[int]] = {"old": [], "new": []}
    seq = {"old": 0, "new": 0}
    try:
        for s in sensors.values():
            s.open()
        blocks = max(2, int(seconds / 0.5))
        for _ in range(blocks):
            for name in ("old", "new"):
                sensor, pty = sensors[name], ptys[name]
                for _ in range(500):
                    seq[name] += 1
                    pty.write(codec.encode_sample(seq[name], COUNTS_BASE + seq[name] % 100))
                    time.sleep(0.0005)
                    t0 = time.perf_counter_ns()
                    sensor.read()
                    times[name].append(time.perf_counter_ns() - t0)
    finally:
        for s in sensors.values():
            s.close()
        for p in ptys.values():
            p.close()
    out: dict[str, Any] = {k: stats_us(v) for k, v in times.items()}
    out["ratio_p50_new_over_old"] = round(out["new"]["p50"] / out["old"]["p50"], 3)
    return out


def checks_cost_can(seconds: float, old: dict[str, Any]) -> dict[str, Any]:
    """CAN read() with one PDO per cycle on a virtual bus, old and new, interleaved."""
    out: dict[str, Any] = {}
    for rx in ("notifier", "poll"):
        times: dict[str, list[int]] = {"old": [], "new": []}
        for _ in range(max(2, int(seconds / 1.0))):
            for name, cls in (("old", old["can_position"].CanPositionSensor),
                              ("new", CanPositionSensor)):
                channel = f"bench-cost-{os.getpid()}-{name}-{rx}"
                opts = _validate(cls.OPTIONS, {"interface": "virtual", "channel": channel,
                                               "bitrate": 0, "rx": rx, "nmt_start": False,
                                               "heartbeat_timeout_ms": 0.0,
                                               "open_timeout_s": 0.0}, "sensor")
                node = can.Bus(interface="virtual", channel=channel)
                try:
                    with cls(opts, {}) as sensor:
                        for k in range(500):
                            node.send(can.Message(arbitration_id=cb.TPDO1 + 1,
                                                  is_extended_id=False,
                                                  data=encode_position(k, 4, False, "little")))
                            time.sleep(0.0005)
                            t0 = time.perf_counter_ns()
                            sensor.read()
                            times[name].append(time.perf_counter_ns() - t0)
                finally:
                    node.shutdown()
        res: dict[str, Any] = {k: stats_us(v) for k, v in times.items()}
        res["ratio_p50_new_over_old"] = round(res["new"]["p50"] / res["old"]["p50"], 3)
        out[rx] = res
    return out


def backlog_age(old: dict[str, Any], repeats: int = 5) -> dict[str, Any]:
    """A 1 kHz stream, the reader stalls 600 ms, then one read(): its time and its honesty."""
    out: dict[str, Any] = {}
    for name, cls in (("old", old["serial_adc"].SerialAdcSensor), ("new", SerialAdcSensor)):
        first_read_us: list[float] = []
        reported_ms: list[float] = []
        true_ms: list[float] = []
        ok = 0
        for _ in range(repeats):
            pty = _Pty()
            sensor = _serial_sensor(cls, pty.path, stream_rate_hz=1000.0)
            try:
                sensor.open()
                taken: list[int] = []
                k0 = 0
                # 100 ms live, read each ms
                for k in range(100):
                    taken.append(time.monotonic_ns())
                    pty.write(codec.encode_sample(k, COUNTS_BASE + k))
                    time.sleep(0.001)
                    sensor.read()
                k0 = 100
                # 600 ms stall of the reader; the board goes on (frames written on its clock)
                for k in range(k0, k0 + 600):
                    taken.append(time.monotonic_ns())
                    pty.write(codec.encode_sample(k, COUNTS_BASE + k))
                    time.sleep(0.001)
                t0 = time.perf_counter_ns()
                sample = sensor.read()
                first_read_us.append((time.perf_counter_ns() - t0) * 1e-3)
                now = time.monotonic_ns()
                cal = sensor.cal
                counts = cal.counts_for_signal(cal.signal_for_position(sample.position_m))
                k = counts - COUNTS_BASE
                if sample.status == OK:
                    ok += 1
                if 0 <= k < len(taken):
                    reported_ms.append((now - sample.stamp_ns) * 1e-6)
                    true_ms.append((now - taken[k]) * 1e-6)
            finally:
                sensor.close()
                pty.close()
        out[name] = {"first_read_us_p50": round(pct(first_read_us, 0.5), 1),
                     "first_read_us_max": round(max(first_read_us), 1),
                     "first_read_ok": f"{ok}/{repeats}",
                     "reported_age_ms_p50": round(pct(reported_ms, 0.5), 2),
                     "true_age_ms_p50": round(pct(true_ms, 0.5), 2)}
    return out


def worst_case_blocking(seconds: float) -> dict[str, Any]:
    """The longest driver call per hostile peer behaviour, beside the call's own budget."""
    behaviours = {
        "silence": lambda k: b"",
        "trickle": lambda k: codec.encode_sample(k, COUNTS_BASE)[k % 10:k % 10 + 1],
        "half-frames": lambda k: codec.encode_sample(k, COUNTS_BASE)[:5],
        "flood": lambda k: codec.encode_sample(k, COUNTS_BASE) * 400,
    }
    out: dict[str, Any] = {}
    per = max(0.2, seconds / 8)
    for mode, budget_us in (("stream", 0.0), ("poll", 2000.0)):
        for bname, make in behaviours.items():
            pty = _Pty()
            sensor = _serial_sensor(SerialAdcSensor, pty.path, mode=mode,
                                    poll_wait_us=budget_us, reply_timeout_ms=1.0)
            from ehss_rt.drivers.serial_dac import SerialDacOutput

            dac = SerialDacOutput(_validate(SerialDacOutput.OPTIONS, {"port": pty.path},
                                            "valve.serial"), {})
            worst_r = worst_w = cpu_r = cpu_w = 0
            reads: list[int] = []
            cpu = time.thread_time_ns
            try:
                sensor.open()
                dac.open()
                end = time.monotonic() + per
                k = 0
                while time.monotonic() < end:
                    k += 1
                    pty.drain()
                    pty.write(make(k))
                    c0 = cpu()
                    t0 = time.perf_counter_ns()
                    sensor.read()
                    t1 = time.perf_counter_ns()
                    c1 = cpu()
                    dac.write_volts(0.0)
                    t2 = time.perf_counter_ns()
                    c2 = cpu()
                    reads.append(t1 - t0)
                    worst_r = max(worst_r, t1 - t0)
                    worst_w = max(worst_w, t2 - t1)
                    cpu_r = max(cpu_r, c1 - c0)
                    cpu_w = max(cpu_w, c2 - c1)
                    time.sleep(0.0003)
            finally:
                dac.close()
                sensor.close()
                pty.close()
            # wall time includes the preemptions of a shared machine; CPU time is the call's own
            out[f"serial-{mode}-{bname}"] = {
                "read_budget_us": budget_us, "read_p99_us": round(pct(reads, 0.99) * 1e-3, 1),
                "read_max_us": round(worst_r * 1e-3, 1),
                "read_max_cpu_us": round(cpu_r * 1e-3, 1),
                "dac_write_budget_us": 0.0, "dac_write_max_us": round(worst_w * 1e-3, 1),
                "dac_write_max_cpu_us": round(cpu_w * 1e-3, 1)}
    for rx in ("notifier", "poll"):
        channel = f"bench-flood-{os.getpid()}-{rx}"
        opts = _validate(CanPositionSensor.OPTIONS,
                         {"interface": "virtual", "channel": channel, "bitrate": 0, "rx": rx,
                          "nmt_start": False, "heartbeat_timeout_ms": 0.0,
                          "open_timeout_s": 0.0}, "sensor")
        node = can.Bus(interface="virtual", channel=channel)
        worst = worst_cpu = 0
        try:
            with CanPositionSensor(opts, {}) as sensor:
                end = time.monotonic() + per
                while time.monotonic() < end:
                    for k in range(300):
                        node.send(can.Message(arbitration_id=cb.TPDO1 + 1, is_extended_id=False,
                                              data=encode_position(k, 4, False, "little")))
                    c0 = time.thread_time_ns()
                    t0 = time.perf_counter_ns()
                    sensor.read()
                    worst = max(worst, time.perf_counter_ns() - t0)
                    worst_cpu = max(worst_cpu, time.thread_time_ns() - c0)
                    time.sleep(0.001)
        finally:
            node.shutdown()
        out[f"can-{rx}-flood"] = {"read_max_us": round(worst * 1e-3, 1),
                                  "read_max_cpu_us": round(worst_cpu * 1e-3, 1),
                                  "read_budget_us": opts["rx_budget_us"] if rx == "poll"
                                  else f"deque of {opts['rx_buffer']} frames"}
    return out


def canopen_master(n: int = 20000) -> dict[str, Any]:
    """python-canopen as the master, beside this project's: per-frame dispatch cost, and what
    each takes for node 1's TPDO among error, extended and remote frames with its id."""
    import canopen

    data = encode_position(1234, 4, False, "little")
    msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=data)
    # canopen: its MessageListener + Network.notify -> the TPDO subscription (what a
    # canopen TPDO object's callback hangs off)
    net = canopen.Network()
    got: list[int] = []
    net.subscribe(0x181, lambda can_id, d, ts: got.append(1))
    listener = canopen.network.MessageListener(net)
    t0 = time.perf_counter_ns()
    for _ in range(n):
        listener.on_message_received(msg)
    canopen_ns = (time.perf_counter_ns() - t0) / n
    # this project: the notifier side (classify, stamp, enqueue) + the cycle side (dispatch)
    opts = _validate(CanPositionSensor.OPTIONS,
                     {"interface": "virtual", "channel": f"bench-co-{os.getpid()}", "bitrate": 0,
                      "rx": "notifier", "nmt_start": False, "heartbeat_timeout_ms": 0.0,
                      "open_timeout_s": 0.0, "rx_buffer": n + 10}, "sensor")
    with CanPositionSensor(opts, {}) as sensor:
        shared = sensor.shared
        assert shared is not None
        t0 = time.perf_counter_ns()
        for _ in range(n):
            shared.enqueue(msg)
        shared.service()
        ours_ns = (time.perf_counter_ns() - t0) / n
        odd = {"error": can.Message(arbitration_id=0x181, is_error_frame=True, data=bytes(8)),
               "extended": can.Message(arbitration_id=0x181, is_extended_id=True, data=data),
               "remote": can.Message(arbitration_id=0x181, is_extended_id=False,
                                     is_remote_frame=True, dlc=4)}
        taken: dict[str, dict[str, bool]] = {}
        for name, m in odd.items():
            got.clear()
            listener.on_message_received(m)
            before = sensor.pdos
            shared.enqueue(m)
            shared.service()
            taken[name] = {"canopen_takes_it_as_the_tpdo": bool(got),
                           "this_driver_takes_it": sensor.pdos != before}
    return {"frames": n, "dispatch_us_per_frame": {"canopen": round(canopen_ns * 1e-3, 2),
                                                   "this_driver": round(ours_ns * 1e-3, 2)},
            "odd_frames_with_id_0x181": taken,
            "canopen_version": canopen.__version__}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="loop length per case")
    ap.add_argument("--priority", type=int, default=80,
                    help="SCHED_FIFO priority for this process (0 = leave it)")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    ap.add_argument("--old-rev", default=OLD_REV,
                    help="git revision of the drivers to compare against (checks-cost-*, "
                         "backlog-age)")
    args = ap.parse_args()
    sched = "not requested"
    if args.priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            sched = f"SCHED_FIFO {args.priority}"
        except (OSError, AttributeError) as exc:
            sched = f"not obtained: {exc}"
    results: dict[str, Any] = {"seconds_per_case": args.seconds, "scheduling": sched,
                               "cpus": os.cpu_count(), "cases": {}}
    old: dict[str, Any] | None = None
    for name in [c.strip() for c in args.cases.split(",") if c.strip()]:
        config, sets = CASES[name]
        try:
            if config == "@":
                if old is None and name in ("checks-cost-serial", "checks-cost-can",
                                            "backlog-age"):
                    old = legacy_drivers(args.old_rev)
                    results["old_rev"] = args.old_rev
                if name == "checks-cost-serial":
                    results["cases"][name] = checks_cost_serial(args.seconds, old)
                elif name == "checks-cost-can":
                    results["cases"][name] = checks_cost_can(args.seconds, old)
                elif name == "backlog-age":
                    results["cases"][name] = backlog_age(old)
                elif name == "canopen-master":
                    results["cases"][name] = canopen_master()
                else:
                    results["cases"][name] = worst_case_blocking(args.seconds)
            elif config:
                results["cases"][name] = hil_case(config, sets, args.seconds)
            else:
                results["cases"][name] = virtual_case(sets, args.seconds)
        except Exception as exc:  # one broken case must not hide the others
            results["cases"][name] = {"error": f"{type(exc).__name__}: {exc}"}
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
