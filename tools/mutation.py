"""Mutation score of the safety-critical modules, each against its own test files (mutmut 3).

    python tools/mutation.py                          # every module in MODULES
    python tools/mutation.py ehss_rt/core/safety.py   # one module
    python tools/mutation.py drivers/sample_age.py --survivors   # + the diff of each survivor
    python tools/mutation.py ehss_rt/control/sta.py --tests tests/control/test_sta.py

Slow (minutes per module) and CPU-heavy, so not part of CI; the scores and the equivalent
survivors are in docs/mutation.md. Needs the dev extra (``pip install -e ".[dev]"``).

Why a temporary copy: mutmut 3 copies the source paths into ``mutants/`` and imports them from
there, which only works when the import tree is the file tree. Here ``drivers/`` and ``config/``
are installed as ``ehss_rt.drivers`` and ``ehss_rt.config_data`` (pyproject's package-dir), so
each module is run in a scratch directory that holds ``ehss_rt/`` with ``drivers/`` and
``config/`` copied into it where the import names say, plus ``tests/`` and a pyproject.toml with
only the ``[tool.mutmut]`` and pytest settings. The checkout itself is never touched.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# Each module and the test files that own it (a module is run against these only: a narrow
# selection keeps a run to minutes, and a score says what the module's own tests catch).
MODULES: dict[str, list[str]] = {
    "ehss_rt/core/safety.py": ["tests/core/test_safety.py"],
    "drivers/sample_age.py": ["tests/drivers/test_sample_age.py"],
    "drivers/device_clock.py": ["tests/drivers/test_device_clock.py"],
    "drivers/modbus_wire.py": ["tests/drivers/test_modbus_hostile.py"],
    "ehss_rt/console/tunables.py": ["tests/console/test_mailbox_tunables.py"],
    "ehss_rt/core/mailbox.py": ["tests/core/test_mailbox.py",
                                "tests/console/test_mailbox_tunables.py"],
    "ehss_rt/control/sta.py": ["tests/control/test_sta.py"],
    "ehss_rt/control/sta_do.py": ["tests/control/test_sta_do.py"],
    "ehss_rt/control/differentiator.py": ["tests/control/test_differentiator.py"],
}

# Where a checkout folder lives in the import tree (pyproject.toml's package-dir).
PACKAGE_DIR = {"drivers": "ehss_rt/drivers", "config": "ehss_rt/config_data"}

CAUGHT = ("killed", "timeout")

IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis", "*.egg-info")


def import_path(module: str) -> str:
    """The module's path in the import tree: drivers/x.py -> ehss_rt/drivers/x.py."""
    head, _, rest = module.partition("/")
    return f"{PACKAGE_DIR[head]}/{rest}" if head in PACKAGE_DIR else module


def scratch_project(root: Path, module: str, tests: list[str]) -> None:
    """A project in ``root`` whose file tree is the installed import tree."""
    shutil.copytree(REPO / "ehss_rt", root / "ehss_rt", ignore=IGNORE)
    for folder, target in PACKAGE_DIR.items():
        shutil.copytree(REPO / folder, root / target, ignore=IGNORE)
    shutil.copytree(REPO / "tests", root / "tests", ignore=IGNORE)
    (root / "pyproject.toml").write_text(
        "[tool.mutmut]\n"
        'source_paths = ["ehss_rt"]\n'
        f"only_mutate = [{json.dumps(import_path(module))}]\n"
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}\n"
        # -p no:cacheprovider: no .pytest_cache; hypothesis keeps its database in the copy.
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]\n'
        # The tests need no git, and the copy is no repository.
        "use_git_change_detection = false\n"
        "\n[tool.pytest.ini_options]\n"
        'testpaths = ["tests"]\n'
        "timeout = 300\n",
        encoding="utf-8",
    )


def mutant_results(root: Path, module: str) -> dict[str, str]:
    """Mutant name -> mutmut's status (killed, survived, timeout, no tests, ...)."""
    from mutmut.stats import status_by_exit_code

    meta = root / "mutants" / (import_path(module) + ".meta")
    exit_codes = json.loads(meta.read_text(encoding="utf-8"))["exit_code_by_key"]
    return {name: status_by_exit_code[code] for name, code in exit_codes.items()}


def run_module(module: str, tests: list[str], max_children: int, survivors: bool,
               keep: Path | None) -> dict[str, object]:
    root = Path(tempfile.mkdtemp(prefix="ehss-mutation-")) if keep is None else keep
    if keep is not None:
        shutil.rmtree(keep, ignore_errors=True)
        keep.mkdir(parents=True)
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # the copy, not the checkout, must be what the tests import
    try:
        scratch_project(root, module, tests)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "mutmut", "run",
                               "--max-children", str(max_children)],
                              cwd=root, env=env, capture_output=True, text=True)
        seconds = time.monotonic() - t0
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
            raise SystemExit(f"mutmut failed on {module} (exit {proc.returncode})")
        status = mutant_results(root, module)
        # A mutant counts as caught when a test failed or it hung (timeout); everything else
        # (survived, no tests, suspicious, ...) counts against the score.
        surviving = sorted(n for n, s in status.items() if s not in CAUGHT)
        if survivors:
            for name in surviving:
                diff = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=root,
                                      env=env, capture_output=True, text=True).stdout
                print(diff.rstrip(), flush=True)
        total = len(status)
        counts: dict[str, int] = {}
        for s in status.values():
            counts[s] = counts.get(s, 0) + 1
        return {"module": module, "tests": tests, "total": total,
                "surviving_count": len(surviving), "counts": counts,
                "survive_pct": 100.0 * len(surviving) / total if total else 0.0,
                "seconds": round(seconds, 1), "surviving": surviving}
    finally:
        if keep is None:
            shutil.rmtree(root, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("modules", nargs="*", help=f"default: all of {', '.join(MODULES)}")
    ap.add_argument("--tests", nargs="+", help="test files instead of the module's own")
    ap.add_argument("--max-children", type=int, default=2,
                    help="mutants tested at once (default 2: the machine is shared)")
    ap.add_argument("--survivors", action="store_true", help="print each survivor's diff")
    ap.add_argument("--keep", type=Path, help="run in this folder and keep it (one module)")
    ap.add_argument("--json", action="store_true", help="one JSON object per module")
    args = ap.parse_args(argv)
    modules = args.modules or list(MODULES)
    for module in modules:
        if not (REPO / module).is_file():
            ap.error(f"{module}: no such file in the checkout")
        if args.tests is None and module not in MODULES:
            ap.error(f"{module}: no test files known for it; give --tests")
    if args.keep is not None and len(modules) > 1:
        ap.error("--keep takes one module")
    for module in modules:  # one after the other: one mutmut at a time
        tests = args.tests or MODULES[module]
        r = run_module(module, tests, args.max_children, args.survivors, args.keep)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            others = ", ".join(f"{k} {v}" for k, v in sorted(r["counts"].items())
                               if k not in CAUGHT)
            print(f"{module}: {r['surviving_count']} of {r['total']} surviving "
                  f"({r['survive_pct']:.1f} %; {others or 'none'}) against {' '.join(tests)} "
                  f"in {r['seconds']} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
