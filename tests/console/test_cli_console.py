"""Command-line errors of the console: one line on stderr, exit code 2, nothing moved."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest


def _run(*args: str, cwd, env: dict[str, str] | None = None
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ehss_rt.cli", "run", "--clock", "virtual",
                           "--duration", "0.5", "--quiet", "--no-plot", *args],
                          capture_output=True, text=True, timeout=120, cwd=cwd,
                          env={**os.environ, **(env or {})})


@pytest.mark.parametrize("args, says", [
    (["--console", "notaport"], "expected [HOST:]PORT"),
    (["--console", "127.0.0.1:70000"], "port must be"),
    (["--stream", "tcp://127.0.0.1:9870"], "expected udp://HOST:PORT"),
    (["--console", "0", "--console-token", "op:long-enough-secret"], "command line"),
    (["--console", "0", "--set", "record.enabled=false"], "need the recording"),
])
def test_bad_console_options_are_one_line_and_exit_2(tmp_path, args, says):
    r = _run(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and says in lines[0], r.stderr


def test_a_short_token_from_the_environment_is_one_line_and_exit_2(tmp_path):
    r = _run("--console", "0", cwd=tmp_path, env={"EHSS_RT_CONSOLE_TOKEN": "op:short"})
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "at least 8 characters" in lines[0], r.stderr


@pytest.mark.parametrize("mode, refused", [(0o644, True), (0o640, True), (0o604, True),
                                           (0o600, False), (0o400, False)], ids=oct)
def test_a_token_file_must_be_readable_by_its_owner_only(tmp_path, mode, refused):
    path = tmp_path / "token"
    path.write_text("alice:a-secret-from-a-file\n")
    os.chmod(path, mode)
    r = _run("--console", "127.0.0.1:0", "--console-token-file", str(path),
             "--record", str(tmp_path / "r.ehrec"), cwd=tmp_path)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    if refused:
        assert r.returncode == 2, r.stderr
        assert len(lines) == 1 and "chmod 600" in lines[0], r.stderr
        assert not (tmp_path / "r.ehrec").exists()  # refused before anything ran
    else:
        assert r.returncode == 0, r.stderr
        assert not any("console token:" in line for line in lines)  # taken, not generated
        assert "a-secret-from-a-file" not in r.stderr


def test_a_port_in_use_is_a_clear_error(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = _run("--console", f"127.0.0.1:{port}", "--record", str(tmp_path / "r.ehrec"),
                 cwd=tmp_path)
    assert r.returncode == 2
    assert "cannot listen on 127.0.0.1:" in r.stderr and "Traceback" not in r.stderr


def test_stream_without_the_console_page(tmp_path):
    import json

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        udp.bind(("127.0.0.1", 0))
        udp.settimeout(0.5)
        port = udp.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "ehss_rt.cli", "run", "--duration", "3",
                            "--set", "loop.rate_hz=200", "--quiet", "--no-plot", "--record",
                            str(tmp_path / "r.ehrec"), "--stream", f"udp://127.0.0.1:{port}"],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
        got = []
        while True:
            try:
                got.append(json.loads(udp.recv(65536)))
            except TimeoutError:
                break
    assert r.returncode == 0, r.stderr
    assert "console: http://" not in r.stderr and f"udp://127.0.0.1:{port}" in r.stderr
    assert len(got) > 20 and all("timestamp" in g for g in got)
