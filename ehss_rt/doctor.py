"""``ehss-rt doctor [CONFIG]``: the rig PC and the configured I/O checked before anything moves.

One row per check: what, what was found, a verdict (OK / WARN / FAIL, or N/A for what a
program cannot know), and the command or file that fixes it. Everything the kernel tells is
read through :class:`Host`, the one seam: ``Host("/")`` is this machine, ``Host(tree)`` a
captured or made-up tree (``tree/proc/cmdline``, ``tree/sys/...``, and for a CAN interface
``tree/ip-link/<name>``, the text of ``ip -details link show dev <name>``). The I/O checks
only read: the Modbus check reads each configured register and the valve's monitor, and
never writes, enables or arms anything.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ehss_rt.core import rt

OK, WARN, FAIL, NA = "OK", "WARN", "FAIL", "N/A"

# The one udev rule for FTDI USB-serial adapters: the latency timer at 1 ms (the default,
# 16 ms, holds every short burst of bytes for 16 ms). docs/rig-pc.md ships it.
FTDI_UDEV_RULE = ('ACTION=="add", SUBSYSTEM=="usb-serial", DRIVER=="ftdi_sio", '
                  'ATTR{latency_timer}="1"')
FTDI_UDEV_FILE = "/etc/udev/rules.d/99-ehss-rt-ftdi.rules"
GRUB_FILE = "/etc/default/grub"
LIMITS_FILE = "/etc/security/limits.d/ehss-rt.conf"
CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
CAN_STATES = {"ERROR-ACTIVE": OK, "ERROR-WARNING": WARN, "ERROR-PASSIVE": WARN,
              "BUS-OFF": FAIL, "STOPPED": FAIL, "SLEEPING": FAIL}


@dataclass
class Check:
    what: str
    found: str
    verdict: str
    fix: str = ""


class Host:
    """The machine's kernel files (and ``ip``'s view of a CAN interface) under ``root``."""

    def __init__(self, root: str | Path = "/") -> None:
        self.root = Path(root)
        self.live = self.root == Path("/")

    def path(self, path: str) -> Path:
        return self.root / path.lstrip("/")

    def read(self, path: str) -> str | None:
        """The file's text, stripped; None when absent or unreadable."""
        try:
            return self.path(path).read_text(encoding="utf-8", errors="replace").strip()
        except OSError:
            return None

    def ip_link(self, ifname: str) -> str | None:
        """``ip -details link show dev IFNAME`` (text: stable across iproute2 versions,
        where the JSON form of the CAN state is not); None when there is no such link."""
        if not self.live:
            return self.read(f"/ip-link/{ifname}")
        try:
            proc = subprocess.run(["ip", "-details", "link", "show", "dev", ifname],
                                  capture_output=True, text=True, timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return proc.stdout if proc.returncode == 0 else None


def _int(text: str | None) -> int | None:
    """A kernel file's integer; None when it is not one (a damaged or unexpected file)."""
    try:
        return int((text or "").strip())
    except ValueError:
        return None


MAX_CPUS = 8192  # the kernel's NR_CPUS ceiling: a longer list is not a CPU list


def cpu_list(text: str | None) -> set[int]:
    """"0-2,5" -> {0, 1, 2, 5}; "" or None -> set()."""
    cpus: set[int] = set()
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        first, last = _int(lo), _int(hi or lo)
        if first is None or last is None or not 0 <= first <= last < MAX_CPUS:
            continue
        cpus.update(range(first, last + 1))
    return cpus


# -- the machine --------------------------------------------------------------------------

def kernel_checks(host: Host, loop: dict[str, Any]) -> list[Check]:
    rows = []
    model = rt.preemption_model(host.read)
    release = (host.read(rt.VERSION_PATH) or "").split(" ")[2:3]
    rows.append(Check(
        "kernel preemption", f"{model} ({release[0] if release else 'no /proc/version'})",
        OK if model == "PREEMPT_RT" else WARN,
        "" if model == "PREEMPT_RT" else "boot a PREEMPT_RT kernel: apt-get install "
        "linux-image-rt-amd64 (Debian), then reboot into it"))

    cpu = int(loop.get("cpu", -1))
    isolated = cpu_list(host.read("/sys/devices/system/cpu/isolated"))
    nohz = cpu_list(host.read("/sys/devices/system/cpu/nohz_full"))
    cmdline = host.read("/proc/cmdline") or ""
    for word in cmdline.split():
        key, _, value = word.partition("=")
        # isolcpus=managed_irq,domain,2-3: flags first, then the CPU list
        cpus = cpu_list(",".join(p for p in value.split(",") if p[:1].isdigit()))
        if key == "isolcpus":
            isolated |= cpus
        elif key == "nohz_full":
            nohz |= cpus
    found = (f"isolcpus {sorted(isolated) or 'none'}, nohz_full {sorted(nohz) or 'none'}, "
             f"loop.cpu {cpu}")
    fix_cpu = max(cpu, 1)
    fix = (f"add isolcpus={fix_cpu} nohz_full={fix_cpu} rcu_nocbs={fix_cpu} to "
           f"GRUB_CMDLINE_LINUX in {GRUB_FILE}, update-grub, reboot; set loop.cpu = {fix_cpu}")
    if cpu < 0:
        rows.append(Check("isolated CPU for the loop", found + " (not pinned)", WARN, fix))
    elif cpu in isolated:
        rows.append(Check("isolated CPU for the loop", found, OK if cpu in nohz else WARN,
                          "" if cpu in nohz else fix))
    else:
        rows.append(Check("isolated CPU for the loop", found + " (not isolated)", WARN, fix))

    cpus = [cpu] if cpu >= 0 else sorted(cpu_list(host.read("/sys/devices/system/cpu/online")
                                                  ) or {0})
    governors = {c: host.read(f"/sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor")
                 for c in cpus}
    known = {g for g in governors.values() if g is not None}
    if not known:
        rows.append(Check("CPU frequency governor", "no cpufreq (a VM, or the firmware "
                          "controls it)", NA, "check the BIOS: disable C-states and turbo "
                          "changes for a steady clock"))
    else:
        good = known == {"performance"}
        rows.append(Check("CPU frequency governor", ", ".join(sorted(known)),
                          OK if good else WARN,
                          "" if good else "cpupower frequency-set -g performance (or "
                          "cpufreq.default_governor=performance on the kernel command line)"))

    smt = host.read("/sys/devices/system/cpu/smt/active")
    if smt is None:
        rows.append(Check("SMT (hyper-threading)", "unknown", NA, ""))
    else:
        on = smt == "1"
        rows.append(Check("SMT (hyper-threading)", "on" if on else "off", WARN if on else OK,
                          "the loop's sibling thread shares its core: add nosmt to the kernel "
                          "command line (or disable it in the BIOS)" if on else ""))

    thp = host.read("/sys/kernel/mm/transparent_hugepage/enabled")
    if thp is None:
        rows.append(Check("transparent hugepages", "unknown", NA, ""))
    else:
        m = re.search(r"\[(\w+)\]", thp)
        mode = m.group(1) if m else thp
        rows.append(Check("transparent hugepages", mode, WARN if mode == "always" else OK,
                          "compaction stalls: echo madvise > /sys/kernel/mm/"
                          "transparent_hugepage/enabled (transparent_hugepage=madvise on the "
                          "command line)" if mode == "always" else ""))

    runtime = _int(host.read("/proc/sys/kernel/sched_rt_runtime_us"))
    period = _int(host.read("/proc/sys/kernel/sched_rt_period_us")) or 1_000_000
    if runtime is None:
        rows.append(Check("RT throttling", "unknown", NA, ""))
    elif runtime < 0:
        rows.append(Check("RT throttling", "off (sched_rt_runtime_us = -1)", OK,
                          "a runaway SCHED_FIFO task can hold its CPU: keep loop.cpu isolated"))
    else:
        share = runtime / max(1, period)
        # The loop itself spins spin_us of each period at SCHED_FIFO, plus its work.
        need = min(1.0, float(loop.get("spin_us", 150.0)) * float(loop.get("rate_hz", 1000.0))
                   / 1e6 + 0.1)
        rows.append(Check("RT throttling", f"{share:.0%} of each CPU for SCHED_FIFO "
                          f"(sched_rt_runtime_us = {runtime})", OK if share >= need else WARN,
                          "" if share >= need else "sysctl kernel.sched_rt_runtime_us=950000"))

    swaps = [ln for ln in (host.read("/proc/swaps") or "").splitlines()[1:] if ln.strip()]
    if not swaps:
        rows.append(Check("swap", "none", OK))
    else:
        locked = bool(loop.get("mlockall", False))
        rows.append(Check("swap", f"{len(swaps)} device(s): {swaps[0].split()[0]}"
                          + ("; the loop's memory is locked (loop.mlockall)" if locked else ""),
                          OK if locked else WARN,
                          "" if locked else "set loop.mlockall = true, or swapoff -a and drop "
                          "the swap line from /etc/fstab"))
    return rows


def _limit(limits: str, name: str) -> str | None:
    for line in limits.splitlines():
        if line.startswith(name):
            fields = line[len(name):].split()
            return fields[0] if fields else None
    return None


def rights_checks(host: Host, loop: dict[str, Any]) -> list[Check]:
    """RLIMIT_RTPRIO / RLIMIT_MEMLOCK and the capabilities, as the kernel reports them for
    this process (/proc/self/limits, /proc/self/status)."""
    status = host.read("/proc/self/status") or ""
    limits = host.read("/proc/self/limits") or ""
    m = re.search(r"^CapEff:\s*([0-9a-fA-F]+)", status, re.M)
    caps = int(m.group(1), 16) if m else 0
    uid = re.search(r"^Uid:\s*(\d+)", status, re.M)
    who = "root" if uid and uid.group(1) == "0" else f"uid {uid.group(1) if uid else '?'}"
    rows = []
    priority = int(loop.get("priority", 0))
    rtprio = _limit(limits, "Max realtime priority")
    nice = bool(caps >> CAP_SYS_NICE & 1)
    if priority > 0:
        allowed = nice or rtprio == "unlimited" or (_int(rtprio) or 0) >= priority
        rows.append(Check(
            "real-time priority right", f"{who}, RLIMIT_RTPRIO {rtprio}, CAP_SYS_NICE "
            f"{'yes' if nice else 'no'}; loop.priority {priority}", OK if allowed else FAIL,
            "" if allowed else f"'@ehss-rt - rtprio {priority}' in {LIMITS_FILE} (log in again),"
            " or AmbientCapabilities=CAP_SYS_NICE in the systemd unit (docs/rig-pc.md)"))
    memlock = _limit(limits, "Max locked memory")
    lock = bool(caps >> CAP_IPC_LOCK & 1)
    if loop.get("mlockall", False):
        allowed = lock or memlock == "unlimited"
        rows.append(Check(
            "locked-memory right", f"{who}, RLIMIT_MEMLOCK {memlock}, CAP_IPC_LOCK "
            f"{'yes' if lock else 'no'}", OK if allowed else FAIL,
            "" if allowed else f"'@ehss-rt - memlock unlimited' in {LIMITS_FILE}, or "
            "LimitMEMLOCK=infinity / AmbientCapabilities=CAP_IPC_LOCK in the systemd unit"))
    return rows


def probe_checks(loop: dict[str, Any]) -> list[Check]:
    """Ask for what the loop will ask for (SCHED_FIFO at loop.priority, mlockall,
    /dev/cpu_dma_latency) in this process, and give it back at once."""
    status = rt.setup(int(loop.get("priority", 0)), -1, bool(loop.get("mlockall", False)),
                      False, bool(loop.get("cpu_dma_latency", False)))
    rt.restore(status)
    rows = []
    for step, what, bad in (("sched_fifo", "SCHED_FIFO obtained", FAIL),
                            ("mlockall", "mlockall obtained", FAIL),
                            ("cpu_dma_latency", "/dev/cpu_dma_latency held at 0", WARN)):
        found = status.steps.get(step, "not requested")
        if found == "not requested":
            continue
        good = found.startswith("ok")
        rows.append(Check(what, found, OK if good else bad,
                          "" if good else "see the right above; /dev/cpu_dma_latency: "
                          "a udev rule giving the ehss-rt group write access (docs/rig-pc.md)"))
    return rows


def latency_check(loop: dict[str, Any], seconds: float) -> list[Check]:
    """A short wake-up latency test beside cyclictest, in LinuxCNC's bands (its latency-test
    guidance: max below ~20 us excellent, ~50 us good, ~100 us a 1 ms servo thread only)."""
    if seconds <= 0:
        return [Check("latency test", "not run (--latency-s 0)", NA,
                      "ehss-rt latency --seconds 600 under load")]
    from ehss_rt.latency import measure

    rate = float(loop.get("rate_hz", 1000.0))
    out = measure(rate, seconds, int(loop.get("priority", 0)), float(loop.get("spin_us", 150.0)),
                  dma_latency=bool(loop.get("cpu_dma_latency", False)))
    wake = out["wake_latency_us"]
    worst = float(wake["max"])
    band = ("excellent" if worst <= 20 else "good" if worst <= 50 else
            "servo thread only" if worst <= 100 else "poor")
    period_us = 1e6 / rate
    verdict = OK if worst <= 0.1 * period_us else WARN if worst <= 0.5 * period_us else FAIL
    ct = out["cyclictest"]
    beside = (f"; cyclictest max {ct['max']:.0f} us" if ct.get("max") is not None
              else "; cyclictest not installed (apt-get install rt-tests)"
              if not ct.get("available") else "")
    return [Check(f"wake-up latency, {seconds:g} s at {rate:g} Hz",
                  f"p99 {wake['p99']:.0f} us, max {worst:.0f} us (LinuxCNC: {band}){beside}",
                  verdict, "" if verdict == OK else "the kernel and CPU rows above; then "
                  "ehss-rt latency --seconds 600 under load")]


def unknowable_checks() -> list[Check]:
    return [
        Check("BIOS SMIs (system management interrupts)", "cannot be seen from Linux", NA,
              "hwlatdetect (rt-tests) while the rig idles; disable legacy USB and power "
              "management features in the BIOS"),
        Check("USB hubs and power management", "cannot be seen from here", NA,
              "plug the adapters into root ports, not hubs; usbcore.autosuspend=-1 on the "
              "kernel command line"),
    ]


# -- the configured I/O --------------------------------------------------------------------

def _serial_ports(cfg: dict[str, Any]) -> list[tuple[str, str]]:
    sensor, valve = cfg["sensor"], cfg["valve"]
    ports: list[tuple[str, str]] = []
    if sensor["driver"] == "serial":
        ports.append(("sensor.port", sensor["port"]))
    if sensor["driver"] == "modbus" and sensor["mode"] == "rtu":
        ports.append(("sensor.endpoint", sensor["endpoint"]))
    if sensor["driver"] == "can" and sensor["interface"] == "slcan":
        ports.append(("sensor.channel", sensor["channel"]))
    transport = valve.get("transport")
    sub = valve.get(transport, {}) if transport else {}
    if transport == "serial":
        ports.append(("valve.serial.port", sub["port"]))
    elif transport == "modbus" and sub["mode"] == "rtu":
        ports.append(("valve.modbus.endpoint", sub["endpoint"]))
    elif transport == "can" and sub["interface"] == "slcan":
        ports.append(("valve.can.channel", sub["channel"]))
    seen: set[str] = set()
    return [(k, p) for k, p in ports if p and not (p in seen or seen.add(p))]


def serial_checks(host: Host, cfg: dict[str, Any]) -> list[Check]:
    rows = []
    period_ms = 1000.0 / float(cfg["loop"]["rate_hz"])
    for key, port in _serial_ports(cfg):
        where = Path(port)  # the device itself, as configured; only its kernel files via host
        if not where.exists():
            rows.append(Check(f"serial port {port} ({key})", "absent", FAIL,
                              "plug the adapter in; use its /dev/serial/by-id/... path"))
            continue
        access = os.access(where, os.R_OK | os.W_OK)
        rows.append(Check(f"serial port {port} ({key})", "present, read/write" if access
                          else "present, no read/write access", OK if access else FAIL,
                          "" if access else "usermod -aG dialout USER (log in again)"))
        device = os.path.realpath(where)  # a /dev/serial/by-id/... link names its tty
        name = os.path.basename(device)
        timer = host.read(f"/sys/bus/usb-serial/devices/{name}/latency_timer")
        if timer is None:
            rows.append(Check(f"latency timer of {device}", "none (not a USB-serial adapter "
                              "with one: a native UART, a pty, or CDC-ACM)", OK))
            continue
        ms = _int(timer)
        if ms is None:
            rows.append(Check(f"latency timer of {device}", f"unreadable ({timer!r})", WARN,
                              f"cat /sys/bus/usb-serial/devices/{name}/latency_timer"))
            continue
        verdict = OK if ms <= 1 else FAIL if ms >= period_ms else WARN
        rows.append(Check(
            f"latency timer of {device}", f"{ms} ms (loop period {period_ms:g} ms)", verdict,
            "" if verdict == OK else f"udev rule {FTDI_UDEV_FILE}: {FTDI_UDEV_RULE} "
            f"(now: echo 1 > /sys/bus/usb-serial/devices/{name}/latency_timer)"))
    return rows


def can_checks(host: Host, cfg: dict[str, Any]) -> list[Check]:
    links: dict[str, tuple[str, int]] = {}
    sensor, valve = cfg["sensor"], cfg["valve"]
    if sensor["driver"] == "can":
        links.setdefault(sensor["channel"], (sensor["interface"], int(sensor["bitrate"])))
    if valve.get("transport") == "can":
        sub = valve["can"]
        links.setdefault(sub["channel"], (sub["interface"], int(sub["bitrate"])))
    rows = []
    for channel, (interface, bitrate) in links.items():
        if interface != "socketcan":
            rows.append(Check(f"CAN {interface} {channel}", "bus state is in the adapter, "
                              "not the kernel", NA, ""))
            continue
        up = f"ip link set {channel} up type can bitrate {bitrate or 500000} restart-ms 100"
        operstate = host.read(f"/sys/class/net/{channel}/operstate")
        if operstate is None:
            rows.append(Check(f"CAN interface {channel}", "absent", FAIL,
                              f"load the adapter's driver, then {up}"))
            continue
        details = host.ip_link(channel) or ""
        state = re.search(r"\bcan\s+(?:<[^>]*>\s+)?state\s+([A-Z-]+)", details)
        rate = re.search(r"\bbitrate\s+(\d+)", details)
        found_rate = int(rate.group(1)) if rate else None
        rows.append(Check(f"CAN interface {channel}", f"operstate {operstate}",
                          OK if operstate == "up" else FAIL, "" if operstate == "up" else up))
        can_state = state.group(1) if state else None
        if can_state is None:
            rows.append(Check(f"CAN {channel} bus state", "not reported (a virtual CAN?)",
                              NA, ""))
        else:
            verdict = CAN_STATES.get(can_state, WARN)
            rows.append(Check(f"CAN {channel} bus state", can_state, verdict,
                              "" if verdict == OK else "check wiring, termination (120 ohm "
                              f"each end) and the bitrate; ip link set {channel} type can "
                              "restart (or restart-ms 100 for automatic recovery)"))
        if bitrate and found_rate is not None:
            match = found_rate == bitrate
            rows.append(Check(f"CAN {channel} bitrate", f"{found_rate} bit/s (config "
                              f"{bitrate})", OK if match else FAIL,
                              "" if match else f"ip link set {channel} down; {up}"))
        elif found_rate is not None:
            rows.append(Check(f"CAN {channel} bitrate", f"{found_rate} bit/s (config: as "
                              "set by ip link)", OK, ""))
    return rows


Read = tuple[dict[str, Any], str, int, int, int, Callable[[list[int]], str] | None]


def _modbus_reads(cfg: dict[str, Any]) -> list[Read]:
    """(connection, what, function code, address, count, meaning) of every configured
    register; ``meaning(registers)`` reads the value in units through the drivers' own
    codecs and scales (the drivers are built, not opened)."""
    from ehss_rt.drivers.modbus_io import ModbusAnalogOutput, ModbusPositionSensor
    from ehss_rt.drivers.modbus_wire import (
        READ_COILS,
        READ_DISCRETE_INPUTS,
        READ_HOLDING,
        READ_INPUT,
    )

    tables = {"input": READ_INPUT, "holding": READ_HOLDING, "coil": READ_COILS,
              "discrete_input": READ_DISCRETE_INPUTS}
    reads: list[Read] = []
    sensor, valve = cfg["sensor"], cfg["valve"]
    if sensor["driver"] == "modbus":
        pos = ModbusPositionSensor(sensor, cfg)
        reads.append((sensor, "position", tables[sensor["table"]], sensor["address"],
                      pos.codec.count,
                      lambda regs: f"{pos.scale.to_value(pos.codec.decode(regs)):.4f} m"))
        if sensor["status"]["table"] != "none":
            st = sensor["status"]
            reads.append((sensor, "sensor status", tables[st["table"]], st["address"], 1, None))
    if valve.get("transport") == "modbus":
        vm = valve["modbus"]
        ao = ModbusAnalogOutput(vm, cfg)
        reads.append((vm, "valve reference (AO)", READ_HOLDING, vm["address"], ao.codec.count,
                      lambda regs: f"{ao.scale.raw_to_volts(ao.codec.decode(regs)):+.3f} V"))
        for name in ("enable", "fault", "estop"):
            sig = vm[name]
            if sig["kind"] != "none":
                reads.append((vm, f"valve {name}", tables[sig["kind"]], sig["address"], 1,
                              None))
        if vm["monitor"]["table"] != "none":
            mon = vm["monitor"]

            def monitor_v(regs: list[int]) -> str:
                return f"{ao.monitor_scale.raw_to_volts(ao.monitor_codec.decode(regs)):+.3f} V"

            reads.append((vm, "valve monitor", tables[mon["table"]], mon["address"],
                          ao.monitor_codec.count, monitor_v))
        if vm["watchdog"]["address"] >= 0:
            reads.append((vm, "coupler watchdog", READ_HOLDING, vm["watchdog"]["address"], 1,
                          None))
    return reads


def modbus_checks(cfg: dict[str, Any]) -> list[Check]:
    """One read of each configured register over the configured link: nothing is written."""
    from ehss_rt.drivers.modbus_io import ModbusBus
    from ehss_rt.drivers.modbus_wire import OK as REPLY_OK
    from ehss_rt.drivers.modbus_wire import Request

    rows = []
    buses: dict[tuple[str, str], Any] = {}
    names = {1: "coil", 2: "discrete input", 3: "holding register", 4: "input register"}
    try:
        for conn, what, fc, address, count, meaning in _modbus_reads(cfg):
            key = (conn["mode"], conn["endpoint"])
            where = f"Modbus {conn['mode'].upper()} {conn['endpoint']} unit {conn['unit']}"
            if key not in buses:
                bus = ModbusBus(conn)  # its own link: no registry, closed below
                try:
                    bus.link.open(max(1.0, 2e-3 * conn["timeout_ms"]))
                except ConnectionError as exc:
                    rows.append(Check(where, str(exc), FAIL, "check the endpoint, the "
                                      "cable and the coupler's IP settings"))
                    buses[key] = None
                    continue
                buses[key] = bus
            bus = buses[key]
            if bus is None:
                continue
            req = Request(conn["unit"], fc, address, count)
            deadline = time.monotonic_ns() + int(conn["timeout_ms"] * 1e6)
            label = f"{where}: {what}, {names[fc]} {address}"
            if bus.link.exchange(req, deadline, conn["timeout_ms"]) == REPLY_OK:
                value = req.bits[:count] if req.bits else req.registers[:count]
                shown = f" = {meaning(req.registers)}" if meaning is not None else ""
                rows.append(Check(label, f"answered: {value}{shown}", OK))
            else:
                rows.append(Check(label, req.reason, FAIL, "the coupler's process image "
                                  "and the config's addresses, tables and unit id"))
    finally:
        for bus in buses.values():
            if bus is not None:
                bus.close()
    return rows


def doctor(cfg: dict[str, Any], host: Host | None = None, *, io: bool = True,
           probe: bool = True, latency_s: float = 2.0) -> dict[str, Any]:
    """Every check; ``io`` for the configured drivers (needs a config whose "@hil" endpoints
    are resolved), ``probe`` to try SCHED_FIFO, mlockall and /dev/cpu_dma_latency here."""
    host = host or Host("/")
    loop = cfg["loop"]
    if loop["clock"] == "virtual":  # the runner asks for no real-time rights on it
        loop = {**loop, "priority": 0, "mlockall": False, "cpu_dma_latency": False}
    rows = kernel_checks(host, loop) + rights_checks(host, loop)
    if probe:
        rows += probe_checks(loop)
    if io:
        rows += serial_checks(host, cfg) + can_checks(host, cfg) + modbus_checks(cfg)
    if probe:
        rows += latency_check(loop, latency_s)
    rows += unknowable_checks()
    counts = {v: sum(r.verdict == v for r in rows) for v in (OK, WARN, FAIL, NA)}
    return {"config": cfg.get("_source"), "root": str(host.root),
            "checks": [asdict(r) for r in rows], "counts": counts, "ok": counts[FAIL] == 0}


def format_doctor(out: dict[str, Any]) -> str:
    rows = out["checks"]
    w_what = max(len(r["what"]) for r in rows)
    lines = [f"ehss-rt doctor: {out['config']}"
             + (f" (kernel files under {out['root']})" if out["root"] != "/" else "")]
    for r in rows:
        lines.append(f"  {r['verdict']:<4}  {r['what']:<{w_what}}  {r['found']}")
        if r["fix"]:
            lines.append(f"        {'':<{w_what}}  fix: {r['fix']}")
    c = out["counts"]
    lines.append(f"  {c[OK]} OK, {c[WARN]} WARN, {c[FAIL]} FAIL, {c[NA]} cannot be known here")
    return "\n".join(lines)
