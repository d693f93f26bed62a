"""``ehss-rt doctor``: fake kernel trees (a PREEMPT_RT rig PC, a stock desktop, an FTDI adapter
at its 16 ms default, a bus-off CAN interface), the Modbus check against the HIL server and
an independent coupler that refuses, and this machine."""

from __future__ import annotations

import functools
import json
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_rt.config import load_config
from ehss_rt.doctor import FAIL, NA, OK, WARN, Host, doctor

sys.path.insert(0, str(Path(__file__).parent / "drivers"))
from refusing_modbus import RefusingCoupler  # noqa: E402 - the independent coupler peer

# /proc/self/limits as the kernel prints it (fs/proc/base.c: name, soft, hard, units)
LIMITS = """Limit                     Soft Limit           Hard Limit           Units
Max locked memory         {memlock:<20} {memlock:<20} bytes
Max realtime priority     {rtprio:<20} {rtprio:<20}
"""
# `ip -details link show dev can0` of a SocketCAN interface (iproute2's iplink_can.c text)
IP_LINK_CAN = (
    "3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode DEFAULT group "
    "default qlen 10\n"
    "    link/can  promiscuity 0 allmulti 0 minmtu 0 maxmtu 0 \n"
    "    can state {state} (berr-counter tx {tx} rx 0) restart-ms 0 \n"
    "\t  bitrate {bitrate} sample-point 0.875 \n"
    "\t  tq 125 prop-seg 6 phase-seg1 7 phase-seg2 2 sjw 1 brp 1\n"
    "\t  sja1000: tseg1 1..16 tseg2 1..8 sjw 1..4 brp 1..64 brp-inc 1\n"
    "\t  clock 8000000 numtxqueues 1 numrxqueues 1\n")


def tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name.lstrip("/")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
    return root


def rt_rig_pc(root: Path) -> Path:
    """A rig PC set up as docs/rig-pc.md says: RT kernel, CPU 1 isolated, a non-root user
    with the rights in limits.d."""
    return tree(root, {
        "/proc/version": "Linux version 6.12.57+deb13-rt-amd64 (debian-kernel@lists.debian.org)"
                         " #1 SMP PREEMPT_RT Debian 6.12.57-1 (2025-11-05)",
        "/sys/kernel/realtime": "1",
        "/proc/cmdline": "BOOT_IMAGE=/vmlinuz root=/dev/sda1 isolcpus=managed_irq,domain,1 "
                         "nohz_full=1 rcu_nocbs=1",
        "/sys/devices/system/cpu/isolated": "1",
        "/sys/devices/system/cpu/nohz_full": "1",
        "/sys/devices/system/cpu/online": "0-3",
        "/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor": "performance",
        "/sys/devices/system/cpu/smt/active": "0",
        "/sys/kernel/mm/transparent_hugepage/enabled": "always madvise [never]",
        "/proc/sys/kernel/sched_rt_runtime_us": "950000",
        "/proc/sys/kernel/sched_rt_period_us": "1000000",
        "/proc/swaps": "Filename\t\t\t\tType\t\tSize\t\tUsed\t\tPriority",
        "/proc/self/status": "Name:\tehss-rt\nUid:\t1000\t1000\t1000\t1000\nCapEff:\t"
                             "0000000000000000",
        "/proc/self/limits": LIMITS.format(memlock="unlimited", rtprio="90"),
    })


def stock_desktop(root: Path) -> Path:
    return tree(root, {
        "/proc/version": "Linux version 6.12.57+deb13-amd64 #1 SMP PREEMPT_DYNAMIC Debian",
        "/proc/cmdline": "BOOT_IMAGE=/vmlinuz root=/dev/sda1 quiet",
        "/sys/devices/system/cpu/isolated": "",
        "/sys/devices/system/cpu/online": "0-3",
        "/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor": "powersave",
        "/sys/devices/system/cpu/smt/active": "1",
        "/sys/kernel/mm/transparent_hugepage/enabled": "[always] madvise never",
        "/proc/sys/kernel/sched_rt_runtime_us": "950000",
        "/proc/swaps": "Filename\tType\tSize\tUsed\tPriority\n/dev/sda2  partition\t999420\t0\t-2",
        "/proc/self/status": "Name:\tehss-rt\nUid:\t1000\t1000\t1000\t1000\nCapEff:\t"
                             "0000000000000000",
        "/proc/self/limits": LIMITS.format(memlock="8388608", rtprio="0"),
    })


def verdicts(out: dict[str, Any]) -> dict[str, str]:
    return {c["what"]: c["verdict"] for c in out["checks"]}


def find(out: dict[str, Any], prefix: str) -> dict[str, Any]:
    return next(c for c in out["checks"] if c["what"].startswith(prefix))


def bench(*sets: str) -> dict[str, Any]:
    return load_config(None, ["loop.cpu=1", "loop.mlockall=false", *sets])


def test_rt_rig_pc_passes_every_machine_check(tmp_path: Path) -> None:
    out = doctor(bench(), Host(rt_rig_pc(tmp_path)), probe=False)
    v = verdicts(out)
    for what in ("kernel preemption", "isolated CPU for the loop", "CPU frequency governor",
                 "SMT (hyper-threading)", "transparent hugepages", "RT throttling", "swap",
                 "real-time priority right"):
        assert v[what] == OK, (what, find(out, what))
    assert "PREEMPT_RT" in find(out, "kernel preemption")["found"]
    assert out["ok"] is True
    # A BIOS SMI is beyond any file: said as such
    assert v["BIOS SMIs (system management interrupts)"] == NA


def test_stock_desktop_warns_and_fails_with_the_fix(tmp_path: Path) -> None:
    out = doctor(bench("loop.mlockall=true"), Host(stock_desktop(tmp_path)), probe=False)
    v = verdicts(out)
    assert v["kernel preemption"] == WARN
    assert "PREEMPT_DYNAMIC" in find(out, "kernel preemption")["found"]
    assert v["isolated CPU for the loop"] == WARN
    assert v["CPU frequency governor"] == WARN
    assert v["SMT (hyper-threading)"] == WARN
    assert v["transparent hugepages"] == WARN
    assert v["swap"] == OK  # swap on, but loop.mlockall locks the loop's memory
    # uid 1000, RLIMIT_RTPRIO 0, no CAP_SYS_NICE: SCHED_FIFO 80 will be refused
    assert v["real-time priority right"] == FAIL
    assert "rtprio 80" in find(out, "real-time priority right")["fix"]
    assert v["locked-memory right"] == FAIL
    assert out["ok"] is False
    unlocked = doctor(bench(), Host(tmp_path), probe=False)
    assert verdicts(unlocked)["swap"] == WARN


def serial_tree(root: Path, latency_ms: int) -> Path:
    tree(root, {"/dev/ttyUSB0": "",
                "/sys/bus/usb-serial/devices/ttyUSB0/latency_timer": str(latency_ms)})
    by_id = root / "dev/serial/by-id"
    by_id.mkdir(parents=True)
    (by_id / "usb-FTDI_FT232R_USB_UART_A10K1234-if00-port0").symlink_to("../../ttyUSB0")
    return root


@pytest.mark.parametrize(("latency_ms", "rate_hz", "verdict"),
                         [(16, 1000.0, FAIL), (16, 50.0, WARN), (1, 1000.0, OK)])
def test_ftdi_latency_timer(tmp_path: Path, latency_ms: int, rate_hz: float, verdict: str
                            ) -> None:
    # The port is a real path (here a file in the tree standing for the device node); the
    # kernel's files about it are read under the root.
    port = str(tmp_path / "dev/serial/by-id/usb-FTDI_FT232R_USB_UART_A10K1234-if00-port0")
    cfg = load_config("rig-serial.toml", [f'sensor.port="{port}"', f'valve.serial.port="{port}"',
                                          f"loop.rate_hz={rate_hz}"])
    out = doctor(cfg, Host(serial_tree(tmp_path, latency_ms)), probe=False)
    assert find(out, "serial port")["verdict"] == OK  # one row: both roles share the port
    assert sum(c["what"].startswith("serial port") for c in out["checks"]) == 1
    timer = find(out, "latency timer of")
    assert timer["what"].endswith("/dev/ttyUSB0")  # found through the by-id link
    assert timer["verdict"] == verdict
    if verdict != OK:
        assert 'ATTR{latency_timer}="1"' in timer["fix"]


def test_missing_serial_port_fails(tmp_path: Path) -> None:
    cfg = load_config("rig-serial.toml")
    out = doctor(cfg, Host(tree(tmp_path, {})), probe=False)
    assert not Path("/dev/ttyUSB0").exists()  # this machine has no such adapter
    assert find(out, "serial port /dev/ttyUSB0")["verdict"] == FAIL


@pytest.mark.parametrize(("state", "rate", "bus_verdict", "rate_verdict"), [
    ("BUS-OFF", 500000, FAIL, OK), ("ERROR-PASSIVE", 500000, WARN, OK),
    ("ERROR-ACTIVE", 500000, OK, OK), ("ERROR-ACTIVE", 250000, OK, FAIL)])
def test_can_interface_state_and_bitrate(tmp_path: Path, state: str, rate: int,
                                         bus_verdict: str, rate_verdict: str) -> None:
    tree(tmp_path, {"/sys/class/net/can0/operstate": "up",
                    "/ip-link/can0": IP_LINK_CAN.format(state=state, tx=248, bitrate=rate)})
    cfg = load_config("rig-can.toml", ["sensor.bitrate=500000", "valve.can.bitrate=500000"])
    out = doctor(cfg, Host(tmp_path), probe=False)
    assert find(out, "CAN interface can0")["verdict"] == OK
    bus = find(out, "CAN can0 bus state")
    assert bus["found"] == state and bus["verdict"] == bus_verdict
    assert find(out, "CAN can0 bitrate")["verdict"] == rate_verdict


def test_can_interface_down_or_absent(tmp_path: Path) -> None:
    cfg = load_config("rig-can.toml")
    out = doctor(cfg, Host(tree(tmp_path, {})), probe=False)
    assert find(out, "CAN interface can0")["verdict"] == FAIL
    tree(tmp_path, {"/sys/class/net/can0/operstate": "down"})
    out = doctor(cfg, Host(tmp_path), probe=False)
    down = find(out, "CAN interface can0")
    assert down["verdict"] == FAIL and "ip link set can0 up" in down["fix"]


def rig_modbus(endpoint: str) -> dict[str, Any]:
    # The rig's 10 ms per request is for a coupler on its own link; a peer thread on this
    # shared host gets the HIL configs' 100 ms.
    return load_config("rig-modbus.toml", [f'sensor.endpoint="{endpoint}"',
                                           f'valve.modbus.endpoint="{endpoint}"',
                                           "sensor.timeout_ms=100", "valve.modbus.timeout_ms=100"])


def test_modbus_reads_every_register_and_writes_nothing(tmp_path: Path) -> None:
    with RefusingCoupler(position_code=13824) as coupler:
        coupler.holding[0] = 1234  # the AO's present code; the monitor mirrors it
        out = doctor(rig_modbus(coupler.endpoint), Host(tree(tmp_path, {})), probe=False)
    rows = [c for c in out["checks"] if c["what"].startswith("Modbus")]
    found = {c["what"].split(": ", 1)[1]: c for c in rows}
    assert all(c["verdict"] == OK for c in rows), rows
    # The config's scaling: 0..27648 counts = 0..0.3 m; -32767..32767 = -10..+10 V
    assert found["position, input register 0"]["found"] == "answered: [13824] = 0.1500 m"
    ao_v = 1234 / 32767 * 10.0  # 0.377 V
    assert found["valve reference (AO), holding register 0"]["found"] == (
        f"answered: [1234] = {ao_v:+.3f} V")
    assert found["valve monitor, input register 1"]["found"] == f"answered: [1234] = {ao_v:+.3f} V"
    assert {"valve enable, coil 0", "valve fault, discrete input 0",
            "valve estop, discrete input 1"} <= set(found)
    assert coupler.writes == []  # nothing enabled, centred or armed


def test_modbus_refusing_peer_and_closed_port_fail(tmp_path: Path) -> None:
    with RefusingCoupler(position_code=13824, refuse=True) as coupler:
        out = doctor(rig_modbus(coupler.endpoint), Host(tree(tmp_path, {})), probe=False)
    rows = [c for c in out["checks"] if c["what"].startswith("Modbus")]
    assert rows and all(c["verdict"] == FAIL for c in rows)
    assert all("server device failure" in c["found"] for c in rows)
    assert coupler.writes == []
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    closed = doctor(rig_modbus(f"127.0.0.1:{port}"), Host(tmp_path), probe=False)
    rows = [c for c in closed["checks"] if c["what"].startswith("Modbus")]
    assert len(rows) == 1 and rows[0]["verdict"] == FAIL and "connect" in rows[0]["found"]


def test_cli_doctor_on_the_hil_modbus_config(cli, tmp_path: Path) -> None:
    rt_rig_pc(tmp_path / "root")
    proc = cli("doctor", "hil-modbus-tcp.toml", "--root", "root", "--latency-s", "0",
               "--json")
    out = json.loads(proc.stdout)
    rows = [c for c in out["checks"] if c["what"].startswith("Modbus TCP 127.0.0.1:")]
    assert len(rows) == 6 and all(c["verdict"] == OK for c in rows), rows
    assert proc.returncode == (0 if out["ok"] else 1)


def test_cli_doctor_exit_codes(cli, tmp_path: Path) -> None:
    stock_desktop(tmp_path / "root")
    proc = cli("doctor", "--root", "root", "--latency-s", "0", "--set", "loop.cpu=1")
    assert proc.returncode == 1  # the rights FAIL on a user without them
    assert "FAIL  real-time priority right" in proc.stdout
    assert cli("doctor", "--root", "nothere").returncode == 2


def test_this_machine(cli) -> None:
    """Whatever this machine is, every row has a verdict, and the preemption model is the one
    its version string names."""
    proc = cli("doctor", "--latency-s", "0.5", "--json")
    out = json.loads(proc.stdout)
    assert {c["verdict"] for c in out["checks"]} <= {OK, WARN, FAIL, NA}
    version = Path("/proc/version").read_text()
    model = find(out, "kernel preemption")["found"].split()[0]
    assert model in version or Path("/sys/kernel/realtime").exists()
    assert proc.returncode == (0 if out["ok"] else 1)


@pytest.mark.parametrize(("config", "io_rows"), [
    # the server's pty is the port: present, no latency timer; then the map over RTU
    ("hil-modbus-rtu.toml", ["serial port", "latency timer", "Modbus RTU"]),
    ("hil-serial.toml", ["serial port", "latency timer"]),
    # SLCAN: the adapter (here the server's pty) holds the bus state, not the kernel
    ("hil-can.toml", ["serial port", "latency timer", "CAN slcan"]),
])
def test_cli_doctor_on_the_other_hil_configs(cli, tmp_path: Path, config: str,
                                             io_rows: list[str]) -> None:
    rt_rig_pc(tmp_path / "root")
    out = json.loads(cli("doctor", config, "--root", "root", "--latency-s", "0",
                         "--json").stdout)
    for prefix in io_rows:
        rows = [c for c in out["checks"] if c["what"].startswith(prefix)]
        assert rows, prefix
        want = NA if prefix == "CAN slcan" else OK
        assert all(c["verdict"] == want for c in rows), rows


KERNEL_FILES = ("/proc/version", "/proc/cmdline", "/sys/kernel/realtime",
                "/sys/devices/system/cpu/isolated", "/sys/devices/system/cpu/nohz_full",
                "/sys/devices/system/cpu/online",
                "/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor",
                "/sys/devices/system/cpu/smt/active",
                "/sys/kernel/mm/transparent_hugepage/enabled",
                "/proc/sys/kernel/sched_rt_runtime_us", "/proc/sys/kernel/sched_rt_period_us",
                "/proc/swaps", "/proc/self/status", "/proc/self/limits",
                "/sys/bus/usb-serial/devices/ttyUSB0/latency_timer",
                "/sys/class/net/can0/operstate", "/ip-link/can0")


@functools.cache
def _fuzz_configs(port: str) -> tuple[dict[str, Any], ...]:
    return (load_config("rig-can.toml", ["sensor.bitrate=500000"]),
            load_config("rig-serial.toml", [f'sensor.port="{port}"',
                                            f'valve.serial.port="{port}"']))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.sampled_from(KERNEL_FILES),
                       st.text(st.characters(codec="utf-8"), max_size=80)
                       | st.from_regex(r"\A[0-9,\- ]{0,20}\Z")))
def test_damaged_kernel_files_never_crash_the_doctor(tmp_path: Path, files: dict[str, str]
                                                     ) -> None:
    port = tmp_path / "ttyUSB0"  # the device; its latency timer is in the fuzzed tree
    port.touch()
    with tempfile.TemporaryDirectory(dir=tmp_path) as root:
        tree(Path(root), files)
        for cfg in _fuzz_configs(str(port)):
            out = doctor(cfg, Host(root), probe=False)
            assert {c["verdict"] for c in out["checks"]} <= {OK, WARN, FAIL, NA}


def test_a_reader_that_leaves_is_not_an_error(tmp_path: Path) -> None:
    """`ehss-rt doctor | head`: stdout closed before the table is written; the exit code is
    still the verdict (a FAIL on the stock desktop: its user has no real-time rights)."""
    stock_desktop(tmp_path / "root")
    proc = subprocess.Popen([sys.executable, "-m", "ehss_rt.cli", "doctor", "--root",
                             str(tmp_path / "root"), "--latency-s", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1, err
    assert "Traceback" not in err
