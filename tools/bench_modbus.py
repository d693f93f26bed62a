#!/usr/bin/env python3
"""Modbus driver latency: what one control cycle's I/O costs, and the loop rate it allows.

For Modbus TCP on loopback and Modbus RTU on a pty, against the HIL plant server (the
config's own register map): ModbusPositionSensor.read() and AtosDhzoValve.write() latency
p50 / p99, back to back, beside the floor the protocol sets --

* RTU: the bytes on the wire x 11 bits / baud + 2 x 1.75 ms (the t3.5 silence before each
  frame, fixed above 19200 baud); a pty moves bytes at memory speed, so the measured figure
  can sit below the wire's floor -- the floor is what a real RS-485 line adds back;
* TCP: a bare pymodbus client/server request pair on loopback (no plant, no driver),
  measured in the same run --

and the highest loop rate (from a list) that a paced read + write loop holds with under 1 %
overruns. In the same run, beside the drivers:

* ``new_vs_old_pymodbus``: the same read and write through the drivers' request/reply path
  and through pymodbus's sync client (what the drivers used before), interleaved one by one
  against the same server -- the end-to-end cost of the added checks is
  ``ratio_new_over_old``; ``check_cost`` is their CPU time alone;
* ``fc23`` (TCP): config/hil-modbus-tcp-fc23.toml, one FC 23 request per cycle;
* ``blocking``: the worst time one call blocked against a server that stops answering,
  answers late, trickles its answer or garbles it (``--fault``), driver and pymodbus client
  side by side, as a multiple of the timeout.

Prints one JSON document. Figures from a shared, loaded VM are noisy: compare within a run.

    .venv/bin/python tools/bench_modbus.py [--n 2000] [--seconds 2] [--priority 0]
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import logging
import math
import multiprocessing as mp
import os
import platform
import socket
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

from ehss_rt.drivers.atos_dhzo import AtosDhzoValve  # noqa: E402
from ehss_rt.drivers.base import OK  # noqa: E402
from ehss_rt.drivers.modbus_io import ModbusPositionSensor  # noqa: E402

from ehss_rt.config import load_config  # noqa: E402
from ehss_rt.hil.launch import _substitute  # noqa: E402

RATES_HZ = (1000.0, 500.0, 250.0, 200.0, 100.0, 50.0, 25.0)
T35_S = 1.75e-3  # Modbus RTU inter-frame silence above 19200 baud
BITS_PER_CHAR = 11  # start + 8 data + parity + stop (or 2 stop bits): the spec's frame


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))] if s else math.nan


def stats_us(ns: list[int]) -> dict[str, float]:
    us = [v * 1e-3 for v in ns]
    return {"p50": round(pct(us, 0.5), 1), "p99": round(pct(us, 0.99), 1),
            "max": round(max(us), 1) if us else math.nan}


# -- the HIL server as a child process ----------------------------------------------------


class Server:
    def __init__(self, protocol: str, config: Path, *args: str) -> None:
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ehss_rt.cli", "plant-server", "--protocol", protocol,
             str(config), *args], stdout=subprocess.PIPE, text=True, cwd=REPO)
        assert self.proc.stdout is not None
        self.endpoint = json.loads(self.proc.stdout.readline())["endpoint"]

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


def drivers_for(config: Path, endpoint: str, sets: tuple[str, ...] = ()
                ) -> tuple[dict[str, Any], Any, Any]:
    cfg = load_config(config, list(sets))
    cfg["sensor"] = _substitute(cfg["sensor"], endpoint)
    cfg["valve"] = _substitute(cfg["valve"], endpoint)
    return cfg, ModbusPositionSensor(cfg["sensor"], cfg), AtosDhzoValve(cfg["valve"], cfg)


def measure_driver(sensor: Any, valve: Any, n: int) -> dict[str, Any]:
    perf = time.perf_counter_ns
    reads, writes, cycles, faults = [], [], [], 0
    for i in range(n):
        t0 = perf()
        sample = sensor.read()
        t1 = perf()
        ok = valve.write(0.5 * math.sin(i * 0.01))  # small: the load barely moves
        t2 = perf()
        faults += (sample.status != OK) + (not ok)
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        cycles.append(t2 - t0)
    return {"sensor_read_us": stats_us(reads), "valve_write_us": stats_us(writes),
            "cycle_us": stats_us(cycles), "faults": faults}


def sustained_rate(sensor: Any, valve: Any, seconds: float) -> dict[str, Any]:
    """Pace read + write at absolute deadlines (sleep, then spin the last 200 us)."""
    perf = time.perf_counter_ns
    results: dict[str, Any] = {}
    best = None
    for rate in RATES_HZ:
        period = int(1e9 / rate)
        n = max(50, int(seconds * rate))
        overruns = 0
        start = perf() + period
        for k in range(n):
            deadline = start + k * period
            remaining = deadline - perf() - 200_000
            if remaining > 0:
                time.sleep(remaining * 1e-9)
            while perf() < deadline:
                pass
            sensor.read()
            valve.write(0.0)
            if perf() > deadline + period:
                overruns += 1
        share = 100.0 * overruns / n
        results[f"{rate:g}"] = {"cycles": n, "overrun_pct": round(share, 2)}
        if share < 1.0 and best is None:
            best = rate
    return {"sustained_hz": best, "rates": results}


# -- the floors -----------------------------------------------------------------------------


def rtu_floor(cfg: dict[str, Any]) -> dict[str, Any]:
    baud = cfg["sensor"]["baudrate"]
    count = ModbusPositionSensor(cfg["sensor"], cfg).count
    read_bytes = 8 + (5 + 2 * count)  # request + response (unit, fc, n, data, CRC)
    write_bytes = 8 + 8  # FC 6 request and its echo
    def wire_ms(nbytes: int) -> float:
        return (nbytes * BITS_PER_CHAR / baud + 2 * T35_S) * 1e3

    read_ms, write_ms = wire_ms(read_bytes), wire_ms(write_bytes)
    return {"baud": baud, "read_bytes": read_bytes, "write_bytes": write_bytes,
            "read_ms": round(read_ms, 3), "write_ms": round(write_ms, 3),
            "cycle_ms": round(read_ms + write_ms, 3),
            "max_rate_hz": round(1e3 / (read_ms + write_ms), 1)}


def _bare_server(port_out: Any) -> None:
    from pymodbus.server import ModbusTcpServer
    from pymodbus.simulator import DataType, SimData, SimDevice

    async def main() -> None:
        bits = [SimData(0, values=[False] * 16, datatype=DataType.BITS)]
        regs = [SimData(0, values=[0] * 8, datatype=DataType.REGISTERS)]
        dev = SimDevice(1, simdata=(bits, list(bits), regs, list(regs)))
        server = ModbusTcpServer(dev, address=("127.0.0.1", 0))
        await server.serve_forever(background=True)
        port_out.put(server.transport.sockets[0].getsockname()[1])
        await asyncio.Event().wait()

    asyncio.run(main())


def tcp_floor(n: int) -> dict[str, Any]:
    from pymodbus.client import ModbusTcpClient

    q: Any = mp.Queue()
    proc = mp.Process(target=_bare_server, args=(q,), daemon=True)
    proc.start()
    try:
        port = q.get(timeout=20)
        client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
        client.connect()
        client.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        perf = time.perf_counter_ns
        reads, writes = [], []
        for i in range(n):
            t0 = perf()
            client.read_input_registers(0, count=1, device_id=1)
            t1 = perf()
            client.write_register(0, i & 0xFFFF, device_id=1)
            writes.append(perf() - t1)
            reads.append(t1 - t0)
        client.close()
        return {"bare_read_us": stats_us(reads), "bare_write_us": stats_us(writes)}
    finally:
        proc.terminate()
        proc.join(timeout=5)


# -- the old path: pymodbus's sync client, the same requests -------------------------------


def pymodbus_client(cfg: dict[str, Any], endpoint: str, timeout_s: float) -> Any:
    from pymodbus.client import ModbusSerialClient, ModbusTcpClient

    logging.getLogger("pymodbus.logging").setLevel(logging.CRITICAL)  # its timeouts, on stderr
    s = cfg["sensor"]
    if s["mode"] == "tcp":
        host, port = endpoint.rsplit(":", 1)
        client: Any = ModbusTcpClient(host, port=int(port), timeout=timeout_s, retries=0)
        client.connect()
        client.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    else:
        client = ModbusSerialClient(endpoint, baudrate=s["baudrate"], bytesize=s["bytesize"],
                                    parity=s["parity"], stopbits=s["stopbits"],
                                    timeout=timeout_s, retries=0)
        client.connect()
    return client


def old_requests(cfg: dict[str, Any], client: Any) -> tuple[Any, Any]:
    """read(), write() as the drivers made them through pymodbus (one request each)."""
    s, ao = cfg["sensor"], cfg["valve"]["modbus"]
    count = ModbusPositionSensor(s, cfg).count
    read_fn = getattr(client, f"read_{s['table']}_registers")

    def read() -> bool:
        try:
            return not read_fn(s["address"], count=count, device_id=s["unit"]).isError()
        except Exception:  # noqa: BLE001 - pymodbus raises on timeouts
            return False

    def write(word: int) -> bool:
        try:
            return not client.write_register(ao["address"], word & 0xFFFF,
                                             device_id=ao["unit"]).isError()
        except Exception:  # noqa: BLE001
            return False

    return read, write


def measure_old(cfg: dict[str, Any], endpoint: str, n: int) -> dict[str, Any]:
    """The same read and write through the drivers' own path and through pymodbus, against
    the same server, so that the machine's drift hits both alike: TCP one of each in turn
    (two connections); RTU in alternating blocks of 100 (each side locks the port)."""
    from ehss_rt.drivers.modbus_io import ModbusAnalogOutput

    perf = time.perf_counter_ns
    rows: dict[str, list[int]] = {"new_read": [], "old_read": [], "new_write": [],
                                  "old_write": []}
    faults = {"new": 0, "old": 0}
    timeout_s = cfg["sensor"]["timeout_ms"] * 1e-3
    tcp = cfg["sensor"]["mode"] == "tcp"
    block = 1 if tcp else 100
    sensor = ModbusPositionSensor(cfg["sensor"], cfg)
    ao = ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)
    client = None

    def new_side(count: int, keep: bool) -> None:
        for _ in range(count):
            t0 = perf()
            ok_r = sensor.read().status == OK
            t1 = perf()
            ok_w = ao.write_volts(0.0)
            t2 = perf()
            if keep:
                rows["new_read"].append(t1 - t0)
                rows["new_write"].append(t2 - t1)
                faults["new"] += (not ok_r) + (not ok_w)

    def old_side(read: Any, write: Any, count: int, keep: bool) -> None:
        for _ in range(count):
            t0 = perf()
            ok_r = read()
            t1 = perf()
            ok_w = write(ao.last_raw)
            t2 = perf()
            if keep:
                rows["old_read"].append(t1 - t0)
                rows["old_write"].append(t2 - t1)
                faults["old"] += (not ok_r) + (not ok_w)

    warm = 2 if tcp else 1  # blocks (of `block` requests) not kept
    for k in range(-warm * (200 // block if tcp else 1), n // block):
        keep = k >= 0
        if tcp:
            if client is None:
                sensor.open()
                ao.open()
                client = pymodbus_client(cfg, endpoint, timeout_s)
                old_rw = old_requests(cfg, client)
            new_side(block, keep)
            old_side(*old_rw, block, keep)
            continue
        with sensor, ao:
            new_side(block, keep)
        client = pymodbus_client(cfg, endpoint, timeout_s)
        old_side(*old_requests(cfg, client), block, keep)
        client.close()
        client = None
    if client is not None:
        client.close()
        sensor.close()
        ao.close()
    out: dict[str, Any] = {k: stats_us(v) for k, v in rows.items()}
    out["faults"] = faults
    out["ratio_new_over_old"] = {
        "read_p50": round(out["new_read"]["p50"] / out["old_read"]["p50"], 3),
        "write_p50": round(out["new_write"]["p50"] / out["old_write"]["p50"], 3),
        "read_p99": round(out["new_read"]["p99"] / out["old_read"]["p99"], 3),
        "write_p99": round(out["new_write"]["p99"] / out["old_write"]["p99"], 3)}
    return out


def check_cost() -> dict[str, float]:
    """CPU time of the reply checks alone (no I/O): scanning a valid reply to a 3-register
    read, TCP (MBAP + transaction id) and RTU (unit, length, CRC), and the PDU check."""
    import struct as _struct
    import timeit

    from ehss_rt.drivers.crc16 import crc16_modbus
    from ehss_rt.drivers.modbus_wire import READ_HOLDING, Request, parse_rtu, parse_tcp

    req = Request(1, READ_HOLDING, 0, 3)
    pdu = b"\x03\x06" + _struct.pack(">3H", 1, 2, 3)
    tcp = _struct.pack(">HHHB", 7, 0, len(pdu) + 1, 1) + pdu
    rtu = b"\x01" + pdu
    rtu += _struct.pack("<H", crc16_modbus(rtu))
    n = 20000
    return {
        "pdu_check_us": round(timeit.timeit(lambda: req.check(pdu, 0, len(pdu)), number=n)
                              / n * 1e6, 2),
        "tcp_scan_us": round(timeit.timeit(lambda: parse_tcp(req, 7, tcp, len(tcp)),
                                           number=n) / n * 1e6, 2),
        "rtu_scan_us": round(timeit.timeit(lambda: parse_rtu(req, rtu, len(rtu)), number=n)
                             / n * 1e6, 2)}


BLOCKING_FAULTS = ("stop", "late", "trickle", "garbage")
BLOCKING_TIMEOUT_MS = 20.0


def blocking(mode: str, calls: int) -> dict[str, Any]:
    """Worst blocking time of each call against a misbehaving server, / its timeout."""
    from ehss_rt.drivers.modbus_io import ModbusAnalogOutput

    config = REPO / "config" / f"hil-modbus-{mode}.toml"
    t = BLOCKING_TIMEOUT_MS
    sets = (f"sensor.timeout_ms={t}", f"valve.modbus.timeout_ms={t}",
            "valve.modbus.watchdog.address=-1")
    out: dict[str, Any] = {"timeout_ms": t, "calls": calls}
    for fault in BLOCKING_FAULTS:
        args = ["--fault", f"{fault}@0"]
        for s in sets:
            args += ["--set", s]
        server = Server(f"modbus-{mode}", config, *args)
        row: dict[str, Any] = {}
        try:
            cfg, sensor, _ = drivers_for(config, server.endpoint, sets)
            ao = ModbusAnalogOutput(cfg["valve"]["modbus"], cfg)
            calls_of = [("read", sensor.read),
                        ("write_volts", functools.partial(ao.write_volts, 0.0)),
                        ("set_enable", functools.partial(ao.set_enable, False))]
            if ao.monitor_req is not None:  # (not wired on the RTU map)
                calls_of.append(("read_monitor_volts", ao.read_monitor_volts))
            took: dict[str, list[int]] = {name: [] for name, _ in calls_of}
            with sensor, ao:
                for _ in range(calls):
                    for name, call in calls_of:
                        t0 = time.perf_counter_ns()
                        call()
                        took[name].append(time.perf_counter_ns() - t0)
            for name, ns in took.items():
                row[f"{name}_ms"] = {"p50": round(pct(ns, 0.5) * 1e-6, 2),
                                     "max": round(max(ns) * 1e-6, 2)}
            every = [v for ns in took.values() for v in ns]
            row["p50_over_timeout"] = round(pct(every, 0.5) * 1e-6 / t, 2)
            row["max_over_timeout"] = round(max(every) * 1e-6 / t, 2)
            client = pymodbus_client(cfg, server.endpoint, t * 1e-3)
            read, write = old_requests(cfg, client)
            old: list[int] = []
            for _ in range(calls):
                for call in (read, functools.partial(write, 0)):
                    t0 = time.perf_counter_ns()
                    call()
                    old.append(time.perf_counter_ns() - t0)
            client.close()
            row["old_pymodbus_ms"] = {"p50": round(pct(old, 0.5) * 1e-6, 2),
                                      "max": round(max(old) * 1e-6, 2)}
            row["old_pymodbus_p50_over_timeout"] = round(pct(old, 0.5) * 1e-6 / t, 2)
            row["old_pymodbus_max_over_timeout"] = round(max(old) * 1e-6 / t, 2)
        finally:
            server.stop()
        out[fault] = row
    return out


# -- main -----------------------------------------------------------------------------------


def bench_path(mode: str, n: int, seconds: float, config: Path | None = None,
               old: bool = True) -> dict[str, Any]:
    config = config or REPO / "config" / f"hil-modbus-{mode}.toml"
    server = Server(f"modbus-{mode}", config)
    try:
        cfg, sensor, valve = drivers_for(config, server.endpoint)
        with sensor, valve:
            valve.enable()
            measure_driver(sensor, valve, min(n, 200))  # warm up
            out: dict[str, Any] = {"endpoint": server.endpoint, "n": n,
                                   "config_rate_hz": cfg["loop"]["rate_hz"]}
            out.update(measure_driver(sensor, valve, n))
            out.update(sustained_rate(sensor, valve, seconds))
        if old:
            out["new_vs_old_pymodbus"] = measure_old(cfg, server.endpoint, n)
            out["floor"] = rtu_floor(cfg) if mode == "rtu" else tcp_floor(n)
        return out
    finally:
        server.stop()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=2000, help="requests per figure")
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="paced-loop run per candidate rate")
    parser.add_argument("--priority", type=int, default=0,
                        help="SCHED_FIFO priority for this process (0 = none)")
    parser.add_argument("--paths", default="tcp,rtu")
    parser.add_argument("--blocking-calls", type=int, default=10,
                        help="calls per fault in the blocking figures (0 = skip them)")
    args = parser.parse_args(argv)
    if args.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
        except OSError as exc:
            print(f"bench_modbus: SCHED_FIFO not granted: {exc}", file=sys.stderr)
    from importlib import metadata

    result: dict[str, Any] = {"host": platform.node(), "cpus": os.cpu_count(),
                              "python": platform.python_version(),
                              "pymodbus": metadata.version("pymodbus"),
                              "priority": args.priority, "check_cost": check_cost()}
    for mode in [p.strip() for p in args.paths.split(",") if p.strip()]:
        result[mode] = bench_path(mode, args.n, args.seconds)
        if mode == "tcp":
            fc23 = bench_path(mode, args.n, args.seconds,
                              REPO / "config" / "hil-modbus-tcp-fc23.toml", old=False)
            fc23["cycle_over_two_requests_p50"] = round(
                fc23["cycle_us"]["p50"] / result[mode]["cycle_us"]["p50"], 3)
            result["tcp_fc23"] = fc23
        if args.blocking_calls:
            result[f"{mode}_blocking"] = blocking(mode, args.blocking_calls)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
