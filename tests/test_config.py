"""Config validation: every bad input is one clear line on stderr and exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from ehss_rt.config import ConfigError, load_config, parse_override
from ehss_rt.resources import config_path

BAD_SETS = [
    ("loop.rate_hz=0", "loop.rate_hz"),
    ("loop.rate_hz=-5", "loop.rate_hz"),
    ("loop.rate_hz=\"fast\"", "expected float"),
    ("loop.clock=wall", "loop.clock"),
    ("loop.duration_s=0", "loop.duration_s"),
    ("loop.duration_s=nan", "finite"),
    ("loop.duration_s=inf", "finite"),
    ("loop.priority=120", "loop.priority"),
    ("loop.priority=1.5", "expected int"),
    ("loop.mlockall=1", "expected bool"),
    ("loop.rate_hzz=1000", "did you mean 'loop.rate_hz'"),
    ("loops.rate_hz=1000", "did you mean 'loop'"),
    ("plant.model=linear", "plant.model"),
    ("plant.front_end=coils", "plant.front_end"),
    ("plant.substeps=0", "plant.substeps"),
    ("plant.initial_position_m=0.5", "plant.initial_position_m"),
    ("plant.coefficients=\"corner:lhx\"", "plant.coefficients"),
    ("plant.tau_s=0", "plant.tau_s"),
    ("plant.parameters=\"nope.toml\"", "nope.toml"),
    ("controller.kind=lqr", "controller.kind"),
    ("controller.preset=lab", "controller.preset"),
    ("controller.sta.k1=-1", "controller.sta.k1"),
    ("controller.sta.discretization=rk4", "controller.sta.discretization"),
    ("controller.do.form=paperish", "controller.do.form"),
    ("controller.do.b00=1", "did you mean 'controller.do.b0'"),
    ("safety.u_max_v=12", "safety.u_max_v"),
    ("safety.position_min_m=0.296", "position_min_m must be below"),
    ("safety.stale_cycles=0", "safety.stale_cycles"),
    ("reference.kind=square", "reference.kind"),
    ("reference.kind=csv", "reference.file"),
    ("reference.width_pct=150", "reference.width_pct"),
    ("disturbance.kind=noise", "disturbance.kind"),
    ("sensor.driver=canbus", "did you mean 'can'"),
    ("valve.driver=atos", "valve.driver"),
    ("record.enabled=\"yes\"", "expected bool"),
    ("hil.server=profibus", "hil.server"),
    ("loop=1", "expected section.key=value"),
    ("loop.rate_hz.x=1", "is not a table"),
    ("novalue", "expected section.key=value"),
    ("loop.=3", "expected section.key=value"),
]


@pytest.mark.parametrize(("override", "expected"), BAD_SETS)
def test_bad_set_is_one_line_and_exit_2(cli, override: str, expected: str):
    proc = cli("run", "--clock", "virtual", "--duration", "0.1", "--set", override)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert expected in lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize("text", [
    "[loop\nrate_hz = 1",  # not TOML
    "[loop]\nrate_hz = \"x\"",
    "[unknown]\na = 1",
    "[safety]\nposition_max_m = 0.4",
])
def test_bad_config_file_is_one_line_and_exit_2(cli, tmp_path: Path, text: str):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    proc = cli("run", str(path))
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1


def test_missing_config_file(cli):
    proc = cli("run", "no-such-file.toml")
    assert proc.returncode == 2
    assert "no-such-file.toml" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_bad_command_line_flag_is_exit_2(cli):
    proc = cli("run", "--duration", "soon")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1


def test_every_shipped_config_loads():
    from ehss_rt.sweep import load_spec

    folder = config_path("bench-sim.toml").parent
    names = sorted(p.name for p in folder.glob("*.toml") if p.name != "plant-paper.toml")
    assert "bench-sim.toml" in names
    for name in names:
        if name.startswith(("sweep-", "tune-")):  # `ehss-rt sweep` / `tune` specs
            load_spec(name)
        else:
            load_config(name)


def test_overrides_parse_toml_values_and_bare_words():
    assert parse_override("loop.rate_hz=500") == (["loop", "rate_hz"], 500)
    assert parse_override("controller.kind=sta") == (["controller", "kind"], "sta")
    assert parse_override("controller.sta.k1=2.5") == (["controller", "sta", "k1"], 2.5)


def test_defaults_resolve_the_paper_scenario():
    cfg = load_config(None)
    assert cfg["loop"]["rate_hz"] == 1000.0 and cfg["loop"]["clock"] == "real"
    assert cfg["reference"]["amplitude_m"] == 0.1
    assert cfg["disturbance"]["amplitude_v"] == 0.1 and cfg["disturbance"]["frequency_hz"] == 2.0
    assert cfg["controller"]["kind"] == "sta_do"
    with pytest.raises(ConfigError):
        load_config(None, ["loop.clock=sundial"])


@pytest.mark.parametrize(("override", "section", "key", "expected"), [
    ("controller.ntsm.velocity=true", "controller", "ntsm", {"velocity": "true"}),
    ("controller.ntsm.velocity=\"true\"", "controller", "ntsm", {"velocity": "true"}),
    ("record.path=2026", "record", "path", "2026"),
])
def test_bare_word_for_a_string_key_is_the_string(override: str, section: str, key: str,
                                                   expected: object):
    # issue 12 item 11: a bare word TOML reads as bool/int is the word for a str-typed key
    cfg = load_config(None, [override])
    got = cfg[section][key]
    if isinstance(expected, dict):
        assert {k: got[k] for k in expected} == expected
    else:
        assert got == expected


def test_a_bare_word_does_not_become_a_string_for_other_types():
    with pytest.raises(ConfigError, match="expected bool"):
        load_config(None, ["record.enabled=1"])
    assert load_config(None, ["record.enabled=false"])["record"]["enabled"] is False
