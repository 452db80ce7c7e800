"""One registry of studies (`experiments.presets`), read by the paper reproduction,
tuning, Monte Carlo and the CLI; the CLI's defaults are the configs' defaults."""

import dataclasses

import pytest

import energyjax as ej
from energyjax.experiments import montecarlo, paper, tune
from energyjax.experiments.cli import main
from energyjax.experiments.presets import STUDIES, Study, study


def test_every_reader_takes_the_registry():
    assert tune.EXPERIMENTS == montecarlo.EXPERIMENTS == tuple(STUDIES)
    runs = paper.experiments()
    for run, name in paper.RUNS.items():
        s, spec = STUDIES[name], runs[run]
        assert spec["plant"] is s.plant and spec["y_ref"] == s.y_ref
        fblc, smc = spec["controllers"]["FBLC"][0], spec["controllers"]["SMC"][0]
        assert (float(fblc.K1), float(fblc.K2)) == s.paper_gains["fblc"]
        assert (float(smc.M0), float(smc.M1)) == s.paper_gains["smc"]
        assert s.benchmark[0] in spec["controllers"]
        assert tune.preset(name)["paper"] == s.paper_gains
    assert isinstance(study("generator"), Study)
    with pytest.raises(ValueError, match="experiment must be one of"):
        study("rlc")
    with pytest.raises(dataclasses.FrozenInstanceError):
        STUDIES["rlc-constant"].y_ref = 1.0
    assert isinstance(STUDIES["rlc-constant"].paper_controller("smc").switch, ej.ExactSign)


def _params(command):
    return {p.name: p for p in main.commands[command].params}


@pytest.mark.parametrize("command, config, renamed", [
    ("paper", paper.PaperConfig, {"droop_tg": "droop_Tg"}),
    ("tune", tune.TuneConfig, {}),
    ("montecarlo", montecarlo.MonteCarloConfig, {"devices": None}),  # "one" means None
])
def test_the_cli_defaults_are_the_configs(command, config, renamed):
    params = _params(command)
    fields = {f.name: f.default for f in dataclasses.fields(config)}
    checked = 0
    for name, p in params.items():
        field = renamed.get(name, name)
        if (field is not None and field in fields and p.default is not None
                and not p.is_flag):
            assert p.default == fields[field], (command, name, p.default, fields[field])
            checked += 1
    assert checked >= 4
    if "experiment" in params:
        assert tuple(params["experiment"].type.choices) == tuple(STUDIES)
