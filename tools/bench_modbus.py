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
overruns. Prints one JSON document.

    .venv/bin/python tools/bench_modbus.py [--n 2000] [--seconds 2] [--priority 0]
"""

from __future__ import annotations

import argparse
import asyncio
import json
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
    def __init__(self, protocol: str, config: Path) -> None:
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ehss_rt.cli", "plant-server", "--protocol", protocol,
             str(config)], stdout=subprocess.PIPE, text=True, cwd=REPO)
        assert self.proc.stdout is not None
        self.endpoint = json.loads(self.proc.stdout.readline())["endpoint"]

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


def drivers_for(config: Path, endpoint: str) -> tuple[dict[str, Any], Any, Any]:
    cfg = load_config(config)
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


# -- main -----------------------------------------------------------------------------------


def bench_path(mode: str, n: int, seconds: float) -> dict[str, Any]:
    config = REPO / "config" / f"hil-modbus-{mode}.toml"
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
                              "priority": args.priority}
    for mode in [p.strip() for p in args.paths.split(",") if p.strip()]:
        result[mode] = bench_path(mode, args.n, args.seconds)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
