"""The run configuration: one default per setting, layers in order, clear errors, flags derived."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import pytest

from shared import config, keys
from shared.config import DEFAULTS, RunConfig, add_run_arguments, run_config_from_args
from shared.errors import ConfigError

pytestmark = pytest.mark.unit


def _parse(argv: list[str], consumer: str | None = None) -> RunConfig:
    p = argparse.ArgumentParser()
    add_run_arguments(p, consumer)
    return run_config_from_args(p.parse_args(argv))


def test_layers_defaults_file_scenario_inline_later_wins(tmp_path: Path):
    f = tmp_path / "run.toml"
    f.write_text('seed = 4\nscenario = "moving"\ntip_latency_s = 0.03\ninitial_theta_rad = [0.01, 0.005]\n')
    assert _parse([]) == DEFAULTS
    got = _parse(["--run-config", str(f)])
    assert (got.seed, got.scenario, got.tip_latency_s, got.initial_theta_rad) == (4, "moving", 0.03, (0.01, 0.005))
    got = _parse(["--run-config", str(f), "--scenario", "stopped", "--set", "seed=7", "--tip-latency-s", "0.05"])
    assert (got.seed, got.scenario, got.tip_latency_s) == (7, "stopped", 0.05)
    # a field's own flag is applied after --set
    assert _parse(["--set", "seed=1", "--seed", "2"]).seed == 2


def test_an_inline_override_beats_the_scenario_which_beats_the_file(tmp_path: Path):
    """The layers of :func:`config.load` on one field, ``scenario``, set in every layer: the file's
    value loses to ``--scenario``'s, which loses to ``--set scenario=...``; the scenario's time budget
    loses to an inline ``max_duration_s``."""
    f = tmp_path / "run.json"
    f.write_text(json.dumps({"scenario": "moving", "seed": 4}))
    assert config.load(f).scenario == "moving"
    assert config.load(f, "stopped").scenario == "stopped"
    assert config.load(f, "stopped", {"scenario": "moving"}).scenario == "moving"
    assert config.load(None, "moving", {"scenario": "stopped"}).scenario == "stopped"
    assert _parse(["--run-config", str(f), "--scenario", "stopped", "--set", "scenario=moving"]).scenario == "moving"
    assert _parse(["--set", "scenario=stopped", "--scenario", "moving"]).scenario == "stopped"
    budget = config.load(None, "moving").scenario_spec.max_duration_s
    assert budget > 5.0 and config.load(None, "moving", {"max_duration_s": 5.0}).scenario_spec.max_duration_s == 5.0


def test_written_file_reads_back_equal(tmp_path: Path):
    cfg = replace(DEFAULTS, seed=3, lockstep=True, initial_theta_rad=(0.0, 0.01), design="redesign", period_s=0.004)
    path = cfg.write(tmp_path / "run.json")
    assert json.loads(path.read_text())["initial_theta_rad"] == [0.0, 0.01]
    assert config.load(path) == cfg


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--set", "foo=1"], "unknown setting"),
        (["--set", "seed"], "FIELD=VALUE"),
        (["--set", "lockstep=maybe"], "true or false"),
        (["--seed", "-1"], "seed must be >= 0"),
        (["--scenario", "nowhere"], "unknown scenario"),
        (["--switching", "x"], "switching must be one of"),
        (["--period-s", "0.0025"], "whole number of 1 ms"),
        (["--period-s", "0.004"], "printed K, discrete-time at T = 3 ms"),
        (["--camera-rate-hz", "1000"], "one frame per control period"),
        (["--watchdog-s", "0"], "watchdog_s"),
    ],
)
def test_bad_settings_raise_config_error_saying_what_to_fix(argv, match):
    with pytest.raises(ConfigError, match=match):
        _parse(argv)


def test_bad_file_names_the_file(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = \n")
    with pytest.raises(ConfigError, match="bad.toml is not valid toml"):
        config.load(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "missing.json")
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ConfigError, match="must hold a table"):
        config.load(tmp_path / "list.json")


def test_each_command_offers_only_the_fields_it_reads():
    p = argparse.ArgumentParser()
    add_run_arguments(p, "vision")
    flags = {a.dest for a in p._actions}
    assert "run_seed" in flags and "run_camera_rate_hz" in flags
    assert "run_switching" not in flags and "run_watchdog_s" not in flags
    assert set(config.field_names()) == {f for c in config.CONSUMERS for f in config.field_names(c)}


def test_derived_quantities_follow_the_period():
    cfg = replace(DEFAULTS, design="redesign", period_s=0.004)
    assert cfg.steps_per_period == 4
    assert cfg.camera_every_periods == 4  # 16.7 ms / 4 ms
    assert keys.row("torque_cmd").rate_hz(cfg) == pytest.approx(250.0)
    assert keys.row("controller_state").rate_hz(cfg) == pytest.approx(1.0 / (keys.STATE_EVERY_TICKS * 0.004))
    assert DEFAULTS.steps_per_period == 3 and DEFAULTS.camera_every_periods == 6
    assert replace(DEFAULTS, max_duration_s=1.5).scenario_spec.max_duration_s == 1.5
    assert DEFAULTS.scenario_spec.max_duration_s == 40.0


def test_the_docs_show_the_settings_of_the_code():
    """docs/configuration.md's settings table is ``config.markdown_table()`` verbatim (when a field changes,
    paste ``python -c 'from shared import config; print(config.markdown_table())'`` over it)."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    assert config.markdown_table() in page
