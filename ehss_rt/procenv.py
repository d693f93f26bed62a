"""The environment a side process starts with: this process's, without the secrets.

The console's operator token may arrive in ``EHSS_RT_CONSOLE_TOKEN``; only the console server
needs it, and it gets it through a pipe. Every other process this one starts (the recorder's
writer, the status line, a HIL plant server, the console server itself) starts from
:func:`side_process_env`, so the secret is in no child's ``/proc/PID/environ``. A leaf module:
the core, the console and the HIL launcher all import it, and it imports nothing of theirs.
"""

from __future__ import annotations

import os

CONSOLE_TOKEN_ENV = "EHSS_RT_CONSOLE_TOKEN"
_SECRETS = frozenset({CONSOLE_TOKEN_ENV})


def side_process_env() -> dict[str, str]:
    """A copy of ``os.environ`` without the variables that carry secrets."""
    return {k: v for k, v in os.environ.items() if k not in _SECRETS}
