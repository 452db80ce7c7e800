"""One registry of studies (`experiments.presets`), read by the paper reproduction,
tuning, Monte Carlo and the CLI; the CLI's defaults are the configs' defaults."""

import dataclasses

import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn
from energyjax.experiments import configs, montecarlo, paper, tune
from energyjax.experiments.cli import main
from energyjax.experiments.presets import STUDIES, Study, study


def test_every_reader_takes_the_registry():
    assert tune.EXPERIMENTS == montecarlo.EXPERIMENTS == configs.STUDY_NAMES == tuple(STUDIES)
    runs = paper.experiments()
    assert tuple(runs) == tuple(STUDIES)
    for name, spec in runs.items():
        s = STUDIES[name]
        assert spec["plant"] is s.plant and spec["y_ref"] == s.y_ref
        assert spec["horizon"] == s.horizon and spec["band"] == s.band
        fblc, smc = spec["controllers"]["FBLC"][0], spec["controllers"]["SMC"][0]
        assert (float(fblc.K1), float(fblc.K2)) == s.paper_gains["fblc"]
        assert (float(smc.M0), float(smc.M1)) == s.paper_gains["smc"]
        assert s.benchmark[0] in spec["controllers"]
        assert tune.preset(name) is s and s["paper"] == s.paper_gains
    # a study read as the dict it once was: fields by name, the two aliases, KeyError
    st = STUDIES["rlc-constant"]
    assert st["horizon"] == st.horizon and st["bounds"] == st.gain_bounds
    assert st.as_dict()["paper"] == st.paper_gains
    with pytest.raises(KeyError):
        st["K1"]
    assert isinstance(study("generator"), Study)
    with pytest.raises(ValueError, match="experiment must be one of"):
        study("rlc")
    with pytest.raises(dataclasses.FrozenInstanceError):
        STUDIES["rlc-constant"].y_ref = 1.0
    assert isinstance(STUDIES["rlc-constant"].paper_controller("smc").switch, ej.ExactSign)
    assert configs.default(montecarlo.MonteCarloConfig, "chunk_size") == ej.DEFAULT_CHUNK_SIZE


def test_paper_config_takes_the_studies_values_and_its_own():
    gen = STUDIES["generator"]
    resolved = paper.resolve()
    assert resolved.generator_horizon == gen.horizon and resolved.rlc_band == 0.1
    assert resolved.droop_Tg == float(gen.benchmark[1].T_g) and resolved.gen_step == 1000.0
    assert resolved.droop_a0 is None  # the turbine's equilibrium, not a study value
    # the paper run's load is the study's, bit for bit, unless the config changes it
    load = paper.experiments()["generator"]["load"]
    for t in (0.0, 4.0, 5.0, 9.0):
        assert float(load.power(t)) == float(gen.paper_load.power(t))
    changed = paper.experiments(configs.PaperConfig(gen_step=500.0, generator_horizon=3.0))
    assert float(changed["generator"]["load"].power(30.0)) == pytest.approx(1500.0)
    assert changed["generator"]["horizon"] == 3.0
    with pytest.raises(ValueError, match="PaperConfig.generator_band must be a finite number > 0"):
        configs.PaperConfig(generator_band=-1.0)


def _params(command):
    return {p.name: p for p in main.commands[command].params}


@pytest.mark.parametrize("command, config, renamed", [
    ("paper", paper.PaperConfig, {}),
    ("tune", tune.TuneConfig, {}),
    ("montecarlo", montecarlo.MonteCarloConfig, {"devices": None}),  # "one" means None
])
def test_the_cli_defaults_are_the_configs(command, config, renamed):
    params = _params(command)
    fields = {f.name: f.default for f in dataclasses.fields(config)}
    checked = 0
    for name, p in params.items():
        field = renamed.get(name, name)
        if field is not None and field in fields and not p.is_flag:
            assert p.default == fields[field], (command, name, p.default, fields[field])
            if fields[field] is None:  # the study's value: the help says so
                assert "default" in p.help, (command, name)
            checked += 1
    assert checked >= 4
    if "experiment" in params:
        assert tuple(params["experiment"].type.choices) == tuple(STUDIES)


def test_the_help_shows_the_defaults_and_studies_lists_the_registry():
    from click.testing import CliRunner

    runner = CliRunner()
    mc_help = " ".join(runner.invoke(main, ["montecarlo", "--help"]).output.split())
    assert f"Samples per compiled chunk. [default: {ej.DEFAULT_CHUNK_SIZE}" in mc_help
    assert "Disturbance samples. [default: 1000" in mc_help
    paper_help = " ".join(runner.invoke(main, ["paper", "--help"]).output.split())
    assert "Settling band [rad/s]. (default: the study's; see `energyjax studies`)" in paper_help
    r = runner.invoke(main, ["studies"])
    assert r.exit_code == 0, r.output
    for s in STUDIES.values():
        assert f"{s.name}: {s.title}" in r.output
    assert "paper gains FBLC 10 10, SMC 5.4 2.9" in r.output
    assert "--generator-horizon 15" in r.output  # the study values `paper` defaults to


def test_tuning_uses_the_studies_rated_limits_and_names_active_bounds():
    cfg = tune.TuneConfig(n_train=2, n_val=2)
    _, problem, _, _ = tune.build(cfg)
    rated = STUDIES["rlc-constant"].limits
    assert float(problem.limits.u_max) == float(rated.u_max) == 160.0
    assert problem.limits.width == pytest.approx(1.6)  # 1 % of the 0..160 V range
    _, free, _, _ = tune.build(tune.TuneConfig(n_train=2, n_val=2, limits=False))
    assert free.limits is None
    assert tune.active_bounds(problem, [999_000.0, 50.0]) == {"K1": "upper"}
    assert tune.active_bounds(problem, [0.0101, 50.0]) == {"K1": "lower"}
    assert tune.active_bounds(problem, [500.0, 50.0]) == {}
    with pytest.raises(ValueError, match="limit_width must be a finite number > 0"):
        tune.TuneConfig(limit_width=0.0)


def test_the_deployable_problem_is_the_default_and_the_ideal_one_option_away():
    _, problem, train, val = tune.build(tune.TuneConfig(n_train=2, n_val=2))
    dep = STUDIES["rlc-constant"].deployment
    assert float(problem.digital.period) == dep.period == 1e-4
    assert float(problem.digital.delay) == 1e-4 and problem.digital.pade == 1
    lo, hi = STUDIES["rlc-constant"].gain_bounds
    assert (lo, hi) == (1e-2, 1e6)
    # every profile on its own plant, the validation plants not the training plants
    r_train, r_val = np.asarray(train.plant.R), np.asarray(val.plant.R)
    R = float(problem.plant.R)
    assert r_train.shape == (2,) and np.all(np.abs(r_train / R - 1) <= 0.1)
    assert not np.any(np.isin(r_val, r_train))
    lines = tune.deployment_lines(STUDIES["rlc-constant"], problem,
                                  tune.TuneConfig(ideal=False))
    assert "period 0.0001 s" in lines[0] and "±10 %" in lines[1]
    assert "stability guard" in lines[2] and "10-20 kHz" in lines[3]
    assert isinstance(problem.stability, tn.SampledStability)
    _, ideal, itrain, _ = tune.build(tune.TuneConfig(n_train=2, n_val=2, ideal=True))
    assert ideal.digital is None and ideal.stability is None and itrain.plant is None
    _, coarse, same, _ = tune.build(tune.TuneConfig(n_train=2, n_val=2, ideal=False,
                                                    period=2e-4, spread=0))
    assert float(coarse.digital.period) == 2e-4 and same.plant is None
    for kw, match in ((dict(ideal=True, period=1e-4), "ideal .* takes no period"),
                      (dict(ideal=False, spread=1.0), r"spread .* must be a number in \[0, 1\)"),
                      (dict(period=-1e-4), "period must be")):
        with pytest.raises(ValueError, match=match):
            tune.TuneConfig(**kw)


def test_the_priced_band_keeps_the_margin():
    # the priced band is the study's tightened by spec_margin (default half), and the
    # report says so; no pricing, no specification
    spec = STUDIES["rlc-constant"]
    cfg = tune.TuneConfig(n_train=2, n_val=2, spec_weight=100.0)
    _, problem, _, _ = tune.build(cfg)
    assert float(problem.specification.band) == pytest.approx(0.5 * spec.band)
    assert float(problem.specification.settling_time) == 3.0
    line = [x for x in tune.deployment_lines(spec, problem, cfg) if "priced" in x]
    assert line and "±0.05 from 3 s" in line[0] and "--spec-margin 0.5" in line[0]
    _, exact, _, _ = tune.build(dataclasses.replace(cfg, spec_margin=0.0))
    assert float(exact.specification.band) == pytest.approx(spec.band)
    _, plain, _, _ = tune.build(dataclasses.replace(cfg, spec_weight=0.0))
    assert plain.specification is None
    for bad in (1.0, -0.1, float("nan"), True, "0.5"):
        with pytest.raises(ValueError, match=r"spec_margin .* must be a number in \[0, 1\)"):
            tune.TuneConfig(spec_margin=bad)


def test_integral_action_is_one_option_away():
    _, problem, _, _ = tune.build(tune.TuneConfig(n_train=2, n_val=2, integral=True))
    assert isinstance(problem.controller, ej.IntegralAction)
    assert problem.gain_names == ("law.K1", "law.K2", "KI")
    np.testing.assert_allclose(problem.gains(), [10.0, 10.0, 1.0])
    assert problem.gain_map.lower.shape == (3,)
    with pytest.raises(ValueError, match="integral action is tuned with controller 'fblc'"):
        tune.TuneConfig(controller="benchmark", integral=True)


@pytest.mark.parametrize("experiment, names", [
    ("rlc-constant", ("K_i", "K_v")), ("rlc-timevarying", ("N1", "N2", "N3", "Pi")),
    ("generator", ("r", "T_g"))])
def test_the_benchmark_is_tuned_from_its_paper_parameters(experiment, names):
    cfg = tune.TuneConfig(experiment=experiment, controller="benchmark", n_train=2, n_val=2)
    _, problem, _, _ = tune.build(cfg)
    bench = STUDIES[experiment].benchmark[1]
    assert problem.gain_names == names and type(problem.controller) is type(bench)
    paper = [float(getattr(bench, n)) for n in names]
    assert [float(g) for g in problem.gains()] == paper
    assert list(map(float, problem.gain_map.upper)) == pytest.approx([100 * g for g in paper])


def test_every_controller_declares_its_tunable_fields():
    for cls in (ej.FeedbackLinearization, ej.SlidingMode, ej.Proportional, ej.BraytonMoser,
                ej.DroopGovernor):
        fields = {f.name for f in dataclasses.fields(cls)}
        assert cls.tunable and set(cls.tunable_names()) <= fields, cls
        for t in cls.tunable:
            assert isinstance(t, ej.Tunable) and t.unit and 0 < t.bounds[0] < t.bounds[1], t
    # the studies' benchmarks sit inside their declared bounds
    for s in STUDIES.values():
        c = s.benchmark[1]
        for t in type(c).tunable:
            assert t.bounds[0] < float(getattr(c, t.name)) < t.bounds[1], (s.name, t)


def test_a_study_builds_its_controllers_from_gains_by_name():
    s = STUDIES["rlc-constant"]
    by_name = s.controller("fblc", {"K2": 3.0, "K1": 2.0})
    assert (float(by_name.K1), float(by_name.K2)) == (2.0, 3.0)
    assert float(s.controller("fblc", (2.0, 3.0)).K2) == 3.0  # in the declared order
    smc = s.controller("smc", switch="tanh")  # the layer's width: the cost's power scale
    assert float(smc.switch.width) == float(s.cost_scales.p)
    assert isinstance(s.controller("smc").switch, ej.ExactSign)
    bench = s.controller("benchmark", {"K_i": 1.0, "K_v": 2.0})
    assert isinstance(bench, ej.Proportional) and float(bench.K_v) == 2.0
    with pytest.raises(ValueError, match=r"takes the gains \['K1', 'K2'\], got \['K1', 'M1'\]"):
        s.controller("fblc", {"K1": 1.0, "M1": 2.0})
    with pytest.raises(ValueError, match="takes 2 gains"):
        s.controller("smc", (1.0,))
    with pytest.raises(ValueError, match="law must be one of"):
        s.controller("pid")
