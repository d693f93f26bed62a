"""The live console: a web page and an HTTP/WebSocket API beside the running loop.

``ehss-rt run --console [HOST:]PORT`` starts :mod:`ehss_rt.console.server` as a separate
process (fork+exec, like the recorder's writer). It watches the loop by tailing the
recording the writer process produces, and hands parameter changes to the loop through
:mod:`ehss_rt.core.mailbox`, a shared-memory slot the loop polls with one byte compare
per cycle. Nothing the console or a browser does can make the cycle wait.

This module is the loop process's side: options, the launch and the hand-shake.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import select
import stat
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from ehss_rt.core import sidecar
from ehss_rt.schema import ConfigError

TOKEN_ENV = sidecar.CONSOLE_TOKEN_ENV
DEFAULT_STREAM_HZ = 100.0
_START_TIMEOUT_S = 30.0


@dataclass
class ConsoleOptions:
    host: str = "127.0.0.1"
    port: int = 0
    http: bool = True  # False: only the UDP stream (--stream without --console)
    token: str = ""  # the operator's secret
    token_name: str = "operator"  # who, in the audit trail
    token_generated: bool = False
    stream: tuple[str, int] | None = None  # PlotJuggler UDP target
    stream_hz: float = DEFAULT_STREAM_HZ
    allow_hosts: list[str] = field(default_factory=list)  # Host names a browser may use


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host defaults to 127.0.0.1."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"--console {text!r}: expected [HOST:]PORT") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--console {text!r}: port must be 0..65535")
    return host, port


def parse_stream(text: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` -> (host, port)."""
    parts = urlsplit(text)
    if parts.scheme != "udp" or not parts.hostname or parts.port is None:
        raise ConfigError(f"--stream {text!r}: expected udp://HOST:PORT")
    return parts.hostname, parts.port


def _read_token_file(path: str) -> str:
    """The first line of a token file that only its owner can read (mode 0600 or 0400)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as exc:
        raise ConfigError(f"--console-token-file {path}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())  # the file opened, not a name that may change under us
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"--console-token-file {path}: not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(f"--console-token-file {path}: mode {st.st_mode & 0o777:04o} "
                              f"lets others read the secret; chmod 600 {path}")
        first = f.read(4096).split(b"\n", 1)[0]
    try:
        return first.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ConfigError(f"--console-token-file {path}: not UTF-8 text") from None


def make_options(console: str | None, stream: str | None, token_file: str | None = None,
                 allow_hosts: list[str] | None = None) -> ConsoleOptions:
    """The console's options from the command line, the token from ``token_file`` or
    ``EHSS_RT_CONSOLE_TOKEN`` (never from the command line: /proc/PID/cmdline is readable
    by every local user).

    A token is ``SECRET`` or ``NAME:SECRET`` (NAME is what the audit trail shows). Every write
    needs it; one is generated (and printed once) when none is given."""
    opts = ConsoleOptions(http=console is not None)
    if console is not None:
        opts.host, opts.port = parse_address(console)
    if stream is not None:
        opts.stream = parse_stream(stream)
    opts.allow_hosts = [h.strip().strip("[]").lower().rstrip(".") for h in allow_hosts or []]
    given = (_read_token_file(token_file) if token_file is not None
             else os.environ.get(TOKEN_ENV, ""))
    # Out of this process's environment once read: a child started by anything but
    # ehss_rt.core.sidecar (multiprocessing's resource tracker, for one) would inherit it.
    os.environ.pop(TOKEN_ENV, None)
    if given:
        name, sep, secret = given.partition(":")
        if not sep:
            name, secret = "operator", given
        if len(secret) < 8:
            raise ConfigError("console token: the secret must have at least 8 characters")
        opts.token_name, opts.token = (name or "operator")[:40], secret
    else:
        opts.token, opts.token_generated = secrets.token_urlsafe(18), True
    return opts


class ConsoleProcess:
    """The console server, started beside the loop; ``stop()`` ends it (closing its stdin)."""

    def __init__(self, options: ConsoleOptions, spec: dict[str, Any]) -> None:
        self.options = options
        self.spec = spec
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = ""

    def start(self) -> str:
        # Started from the set-up loop: off its CPU, not real-time. The secret goes down the
        # pipe, not through the environment (sidecar drops TOKEN_ENV).
        self.proc = sidecar.start(
            [sys.executable, "-m", "ehss_rt.console.server", "--ppid", str(os.getpid())],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        o = self.options
        spec = {**self.spec, "host": o.host, "port": o.port, "http": o.http, "token": o.token,
                "token_name": o.token_name, "allow_hosts": o.allow_hosts,
                "stream": list(o.stream) if o.stream else None,
                "stream_hz": o.stream_hz, "loop_pid": os.getpid()}
        self.proc.stdin.write(json.dumps(spec).encode() + b"\n")
        self.proc.stdin.flush()
        fd, got, deadline = self.proc.stdout.fileno(), b"", time.monotonic() + _START_TIMEOUT_S
        while not got.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                self.stop()
                raise ConfigError(f"console did not start within {_START_TIMEOUT_S:.0f} s")
            chunk = os.read(fd, 256)
            if not chunk:
                code = self.proc.wait()
                raise ConfigError(f"console failed to start (exit status {code}; its reason "
                                  "is on the line above)")
            got += chunk
        self.proc.stdout.close()
        word, _, url = got.decode().strip().partition(" ")
        if word != "ready":
            self.stop()
            raise ConfigError(f"console: unexpected hand-shake {got!r}")
        self.url = url
        return url

    def stop(self, timeout_s: float = 5.0) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.stdin is not None:
            try:
                proc.stdin.close()  # EOF: the console shuts down
            except OSError:
                pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def announce(options: ConsoleOptions, url: str) -> None:
    """The lines on stderr a user reads: where the console is, and a generated token once."""
    if options.http:
        print(f"console: {url}  (viewing open on localhost; writes need the operator token;"
              f" the stop button is a controlled stop, not an e-stop)", file=sys.stderr)
    if options.stream:
        print(f"console: streaming to udp://{options.stream[0]}:{options.stream[1]} "
              f"(PlotJuggler UDP JSON)", file=sys.stderr)
    if options.http and options.token_generated:
        print(f"console token: {options.token_name}:{options.token}  (generated; give it "
              f"with {TOKEN_ENV} or --console-token-file to choose your own)", file=sys.stderr)
    sys.stderr.flush()
