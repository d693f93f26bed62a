"""``ehss-rt report REC --mf4``: the file read back with asammdf, every channel compared with
the recording bit for bit, units, the header comment, the events; and without asammdf."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ehss_rt.core.recorder import read_recording

asammdf = pytest.importorskip("asammdf")

# The unit each recorded column should carry (the recording format's names: docs and
# ehss_rt/core/loop.py's column list), written out here rather than derived.
UNITS = {
    "cycle": "", "reference_m": "m", "position_m": "m", "error_m": "m", "u_cmd_v": "V",
    "u_out_v": "V", "u_applied_v": "V", "s": "", "velocity_est_mps": "m/s", "rho_hat": "",
    "read_us": "us", "control_us": "us", "safety_us": "us", "write_us": "us",
    "record_us": "us", "tet_us": "us", "wake_latency_us": "us", "sample_age_us": "us",
    "sensor_status": "", "state": "", "flags": "", "overruns": "", "skipped": "",
}
EVENTS = [
    {"kind": "param", "cycle": 120, "t_s": 0.12, "name": "controller.k1", "old": 4.7,
     "new": 5.0, "who": "operator", "detail": ""},
    {"kind": "state", "cycle": 700, "t_s": 0.7, "name": "state", "old": "running",
     "new": "tripped", "who": "loop", "detail": "position above 0.295 m"},
]


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<f8").view("<u8")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real bench run (1 s, virtual clock), its event stream written here by hand in the
    documented format (one JSON object per line), one sample set to values a careless
    conversion would change (NaN, -0.0, inf, a subnormal, 2**53 + 1 as float64)."""
    d = tmp_path_factory.mktemp("mf4")
    subprocess.run([sys.executable, "-m", "ehss_rt.cli", "run", "--clock", "virtual",
                    "--duration", "1", "--record", "r.ehrec", "--no-plot", "--quiet"],
                   cwd=d, check=True, capture_output=True, timeout=240)
    path = d / "r.ehrec"
    header, data = read_recording(path)
    specials = np.array([np.nan, -0.0, np.inf, 5e-324, float(2**53)])
    col = header["columns"].index("rho_hat")
    raw = bytearray(path.read_bytes())
    for k, value in enumerate(specials):  # rows 10..14 of rho_hat, in place
        at = header["data_offset"] + ((10 + k) * len(header["columns"]) + col) * 8
        raw[at:at + 8] = np.float64(value).tobytes()
    path.write_bytes(bytes(raw))
    (d / "r.ehrec.events").write_text("".join(json.dumps(e) + "\n" for e in EVENTS))
    return path


def test_every_channel_bit_for_bit_with_units(cli, tmp_path: Path, recording: Path) -> None:
    out = json.loads(cli("report", str(recording), "--mf4", "r.mf4", "--json",
                         check=True).stdout)
    header, data = read_recording(recording)
    mdf = asammdf.MDF(tmp_path / out["mf4"])
    try:
        assert mdf.version.startswith("4.")
        names = [c for c in header["columns"] if c != "t_s"]
        assert set(names) <= set(mdf.channels_db)
        for i, name in enumerate(header["columns"]):
            if name == "t_s":
                continue
            sig = mdf.get(name, raw=True)
            assert sig.samples.dtype == np.float64, name
            assert np.array_equal(bits(sig.samples), bits(data[:, i])), name
            # the time base is the recording's own t_s, bit for bit
            assert np.array_equal(bits(sig.timestamps), bits(data[:, 0])), name
            assert sig.unit == UNITS[name], name
        assert np.isnan(mdf.get("rho_hat").samples[10])
        assert bits(mdf.get("rho_hat").samples[11:12])[0] == 1 << 63  # -0.0 kept
        meta = json.loads(mdf.header.description)
        assert meta["config"] == header["config"]
        assert meta["versions"] == header["versions"]
        assert meta["rate_hz"] == header["rate_hz"]
        events = list(mdf.events)
        assert [e.name for e in events] == ["controller.k1 4.7 -> 5.0",
                                            "state running -> tripped"]
        for e, want in zip(events, EVENTS, strict=True):
            assert e.sync_base * e.sync_factor == want["t_s"]
            assert json.loads(e.comment) == want
    finally:
        mdf.close()


def test_without_asammdf_one_line_and_exit_2(tmp_path: Path, recording: Path) -> None:
    # None in sys.modules makes `import asammdf` raise ImportError, as if not installed.
    code = ("import sys; sys.modules['asammdf'] = None; from ehss_rt.cli import main; "
            f"sys.exit(main(['report', {str(recording)!r}, '--mf4', 'x.mf4']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install "ehss-rt[mdf]"' in lines[0]
    assert proc.stdout == ""
    assert not (tmp_path / "x.mf4").exists()


def test_console_capture_exports_as_it_is(cli, tmp_path: Path, recording: Path) -> None:
    """A capture window saved by the console's trigger engine is a recording: --mf4 takes it."""
    from ehss_rt.console.capture import Capture, TriggerSpec
    from ehss_rt.console.stream import RowRing

    header, data = read_recording(recording)
    columns = header["columns"]
    ring = RowRing(len(data), len(columns))
    cap = Capture(ring, columns, {"rate_hz": 1000.0, "config": header["config"]}, 1000.0,
                  tmp_path, "run")
    cap.arm(TriggerSpec.parse({"channel": "position_m", "level": float(data[500, 3]),
                               "edge": "rising", "pre_fraction": 0.1, "length_s": 0.2,
                               "mode": "single"}, columns, 1000.0))
    ring.append(data)
    saved = cap.feed()
    assert saved is not None
    out = json.loads(cli("report", saved["path"], "--mf4", "c.mf4", "--json",
                         check=True).stdout)
    _, rows = read_recording(saved["path"])
    mdf = asammdf.MDF(tmp_path / out["mf4"])
    try:
        for i, name in enumerate(columns[1:], start=1):
            assert np.array_equal(bits(mdf.get(name).samples), bits(rows[:, i])), name
        assert json.loads(mdf.header.description)["capture"]["rows"] == len(rows) == 200
    finally:
        mdf.close()


def test_sweep_table_exports(cli, tmp_path: Path) -> None:
    # The columns a sweep writes (ehss_rt/sweep/results.py): ints, names, numbers, flags
    table = {"row": np.arange(4), "point": np.array([0, 0, 1, 1]),
             "controller": np.array(["sta", "sta_do", "sta", "sta_do"]),
             "plant.beta": np.array([1.5e9, 1.5e9, 2.0e9, 2.0e9]),
             "settled": np.array([True, True, False, True]),
             "settling_time_s": np.array([20.3, 13.6, np.nan, 15.1]),
             "overshoot_pct": np.array([0.6, 1.3, 9.0, 2.0]),
             "trip": np.array(["none", "none", "position", "none"])}
    np.savez(tmp_path / "results.npz", **table)
    out = json.loads(cli("report", "results.npz", "--mf4", "t.mf4", "--json",
                         check=True).stdout)
    mdf = asammdf.MDF(tmp_path / out["mf4"])
    try:
        for name in ("plant.beta", "settling_time_s", "overshoot_pct"):
            assert np.array_equal(bits(mdf.get(name).samples), bits(table[name])), name
        assert mdf.get("row").samples.tolist() == [0, 1, 2, 3]
        assert mdf.get("settled").samples.tolist() == [1, 1, 0, 1]
        assert [b.decode() for b in mdf.get("trip").samples] == table["trip"].tolist()
        assert [b.decode() for b in mdf.get("controller").samples] == [
            "sta", "sta_do", "sta", "sta_do"]
        assert mdf.get("settling_time_s").unit == "s"
        assert mdf.get("overshoot_pct").unit == "%"
    finally:
        mdf.close()
    bad = cli("report", "results.npz", "--csv", "x.csv")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
