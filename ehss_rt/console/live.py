"""The live console's side in the loop's process (built by :func:`ehss_rt.runner.run`).

The tunables bound to the live objects, the mailbox the loop polls, the console process, and
the final parameter set written beside the recording when the run ends (also when the
console died: it is the loop's process that knows the live values).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ehss_rt.config import public
from ehss_rt.console import ConsoleOptions, ConsoleProcess, announce
from ehss_rt.console.paramsets import dumps, live_config
from ehss_rt.console.tunables import bind, declared, make_judge
from ehss_rt.core.mailbox import Mailbox
from ehss_rt.log import get_logger

log = get_logger("ehss_rt.console")


class LiveTuning:
    """The console's loop-process side: tunables bound to the live objects, the mailbox,
    the console process, and the final parameter set saved beside the recording."""

    def __init__(self, cfg: dict[str, Any], controller_cfg: dict[str, Any], controller: Any,
                 reference: Any, supervisor: Any, loop: Any) -> None:
        self.cfg, self.controller_cfg = cfg, controller_cfg
        self.tunables = declared(cfg, controller_cfg)
        self.bindings = bind(self.tunables, controller, reference, supervisor, loop)
        self.loop = loop
        self.mailbox = Mailbox(self.bindings, supervisor,
                               *make_judge(self.tunables, reference, loop))
        loop.mailbox = self.mailbox
        self.process: Any = None

    def values(self) -> dict[str, float]:
        return {b.name: b.get() for b in self.bindings}

    def config(self) -> dict[str, Any]:
        return {**public(self.cfg), "controller": {**self.cfg["controller"],
                                                   "do": self.controller_cfg["do"]}}

    def start(self, options: ConsoleOptions, path: Path, dry_run: bool) -> None:
        # the one place audit events enter the recording: its event ring, now that it is open
        self.mailbox.audit = self.loop.recorder.audit
        values = self.values()
        spec = {"mailbox": self.mailbox.name, "recording": str(path.resolve()),
                "rate_hz": self.cfg["loop"]["rate_hz"], "config": self.config(),
                "tunables": [t.describe(values[t.name]) for t in self.tunables],
                "dry_run": dry_run, "clock": self.cfg["loop"]["clock"]}
        self.process = ConsoleProcess(options, spec)
        url = self.process.start()
        log.info("console.start", url=url, stream=options.stream, token_name=options.token_name)
        announce(options, url)

    def autosave(self, path: Path) -> None:
        target = path.with_name(path.stem + ".params.toml")
        try:
            target.write_text(dumps(live_config(self.config(), self.values()),
                                    f"ehss-rt: the live parameter set at the end of {path.name}"
                                    f"\nrun it again with: ehss-rt run {target.name}"))
            log.info("console.autosave", path=str(target))
        except OSError as exc:
            log.warning("console.autosave_failed", path=str(target), error=str(exc))

    def stop(self) -> None:
        if self.process is not None:
            self.process.stop()
            self.process = None
        self.mailbox.close()
