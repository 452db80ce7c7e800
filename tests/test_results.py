"""Labelled results: units as plant metadata, `Solution.to_dataframe`/`to_xarray`, the
Monte Carlo CSV headers, histogram notes and failure ranking, tuning plot limits."""

import csv
import sys

import dataclasses

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_check_plant import DCMotor
from test_custom_component import SeriesRLFeeder

import energyjax as ej
from energyjax.experiments import montecarlo as mc
from energyjax.experiments import tune

pd = pytest.importorskip("pandas")
xr = pytest.importorskip("xarray")

RLC = ej.InverterRLC()
X0 = jnp.array([[12.8, 79.0], [11.0, 78.5]])


@pytest.fixture(scope="module")
def sol():
    """A short run on the RLC (the cheapest loop to compile: a proportional law, Tsit5)."""
    out = ej.simulate(RLC, ej.ConstantLoad(1000.0), ej.Proportional(5.0, 0.5), X0[0], 0.05,
                      y_ref=80.0, n_save=6, solver=dfx.Tsit5(), quadratures=True)
    assert ej.status_name(out.status) == "ok"
    return out


@pytest.fixture(scope="module")
def batch(sol):
    """A batch of two, as `jax.vmap(simulate)` returns it (every leaf with a leading
    axis), without a second compile: the run and a copy with other states."""
    stacked = jax.tree.map(lambda a: np.stack([a, a]), sol)
    x = stacked.x.copy()
    x[1] *= 1.5
    return eqx.tree_at(lambda s: s.x, stacked, x)


# -- units as component metadata --------------------------------------------------


def test_both_plants_declare_units_for_every_state_input_and_parameter():
    assert ej.InverterRLC.state_units == ("A", "V")
    assert (ej.InverterRLC.input_unit, ej.InverterRLC.output_unit) == ("V", "V")
    assert ej.InverterRLC.exogenous_unit == "A"
    assert dict(ej.InverterRLC.parameter_units) == {"R": "ohm", "L": "H", "C": "F"}
    gen = ej.SynchronousGenerator
    assert gen.state_units == ("rad/s", "W")
    assert (gen.input_unit, gen.output_unit, gen.exogenous_unit) == ("cm", "rad/s", "W")
    assert dict(gen.parameter_units) == {"J": "kg m^2", "D": "N m s/rad", "T_t": "s",
                                         "K_t": "W/cm"}
    for plant in (ej.InverterRLC(), ej.SynchronousGenerator()):
        fields = {f.name for f in dataclasses.fields(plant)}
        assert set(plant.parameter_units) == fields  # every parameter, no other name
        assert len(plant.state_units) == len(plant.state_names)


def test_user_plants_without_units_get_empty_defaults_and_label_by_name():
    for cls in (SeriesRLFeeder, DCMotor):
        assert cls.state_units == () and cls.input_unit == cls.output_unit == ""
        assert cls.exogenous_unit == "" and dict(cls.parameter_units) == {}
    # a results row of such a plant: names alone, no empty brackets
    assert ej.state_labels(DCMotor) == (("i", ""), ("omega", ""))
    assert mc.column_unit("param_R", SeriesRLFeeder) == ""
    assert mc.column_unit("x0_i", SeriesRLFeeder) == ""
    assert mc.column_unit("settling_time", SeriesRLFeeder) == "s"  # plant-independent

    class Misdeclared(SeriesRLFeeder):
        state_units = ("A", "V")  # two units for one state

    with pytest.raises(ValueError, match=r"Misdeclared.state_units must have one unit per "
                                         r"state \('i',\)"):
        ej.state_labels(Misdeclared)


# -- Solution -> pandas / xarray ---------------------------------------------------


def test_to_dataframe_columns_units_and_values_equal_the_solution(sol):
    df = sol.to_dataframe(RLC)
    assert list(df.columns[:8]) == ["t [s]", "i1 [A]", "v1 [V]", "u1 [V]", "u1_dot [V/s]",
                                    "y [V]", "y_ref [V]", "P_load [W]"]
    for col in ("E [J]", "p [W]", "Et [W/s]", "E_ref [J]", "p_ref [W]", "Et_ref [W/s]",
                "sigma [W]", "Qdot_m [W/s]", "effort [V^2 s]", "wear [(V/s)^2 s]",
                "tracking [V^2 s]", "energy [J^2 s]", "z_port_P [J]", "z_control_Qdot [W]"):
        assert col in df.columns, col
    assert len(df) == 6
    np.testing.assert_array_equal(df["t [s]"], sol.ts)
    np.testing.assert_array_equal(df["i1 [A]"], sol.x[:, 0])
    np.testing.assert_array_equal(df["v1 [V]"], sol.x[:, 1])
    np.testing.assert_array_equal(df["u1 [V]"], sol.u)
    np.testing.assert_array_equal(df["y [V]"], sol.y)
    np.testing.assert_array_equal(df["P_load [W]"], sol.load_power)
    np.testing.assert_array_equal(df["E [J]"], sol.E)
    np.testing.assert_array_equal(df["sigma [W]"], sol.sigma)  # nan: not SMC
    np.testing.assert_array_equal(df["effort [V^2 s]"], sol.quadratures["effort"])
    np.testing.assert_array_equal(df["z_port_P [J]"], sol.interactions["port"][:, 0])
    assert (df["y_ref [V]"] == 80.0).all()
    # a Solution that does not know its plant: generic names, no plant units, the SI
    # quantities keep theirs (one from simulate knows it: the columns above by default)
    assert list(sol.to_dataframe().columns) == list(df.columns)
    plain = dataclasses.replace(sol, plant_type=None).to_dataframe()
    assert list(plain.columns[:6]) == ["t [s]", "x0", "x1", "u", "u_dot", "y"]
    assert "E [J]" in plain.columns and "effort" in plain.columns
    with pytest.raises(ValueError, match=r"has 2 states, SeriesRLFeeder has 1 \('i',\): "
                                         "pass the plant"):
        sol.to_dataframe(SeriesRLFeeder)
    with pytest.raises(TypeError, match="AbstractPlant"):
        sol.to_dataframe("InverterRLC")


def test_batched_to_dataframe_is_long_with_a_sample_column(batch):
    df = batch.to_dataframe(ej.InverterRLC)  # the class is enough: units are ClassVars
    assert list(df.columns[:3]) == ["sample", "t [s]", "i1 [A]"]
    assert len(df) == 2 * 6 and list(df["sample"]) == [0] * 6 + [1] * 6
    for k in range(2):
        rows = df[df["sample"] == k]
        np.testing.assert_array_equal(rows["v1 [V]"], batch.x[k, :, 1])
        np.testing.assert_array_equal(rows["E [J]"], batch.E[k])
    assert df.loc[df["sample"] == 1, "i1 [A]"].iloc[0] == 1.5 * X0[0, 0]
    deeper = jax.tree.map(lambda a: a[None], batch)
    with pytest.raises(ValueError, match=r"batch shape \(1, 2\)"):
        deeper.to_dataframe(RLC)


def test_to_xarray_has_a_time_coordinate_units_and_a_sample_dimension(sol, batch):
    ds = sol.to_xarray(RLC)
    assert ds["t"].dims == ("t",) and ds["t"].attrs["units"] == "s"
    np.testing.assert_array_equal(ds["t"], sol.ts)
    for name, unit in (("i1", "A"), ("v1", "V"), ("u1", "V"), ("y", "V"), ("P_load", "W"),
                       ("E", "J"), ("p", "W"), ("effort", "V^2 s"), ("t_final", "s")):
        assert ds[name].attrs["units"] == unit, name
    np.testing.assert_array_equal(ds["v1"], sol.x[:, 1])
    np.testing.assert_array_equal(ds["Et_ref"], sol.Et_ref)
    assert ds["status"].item() == ej.Status.OK and ds["y_ref"].item() == 80.0
    assert ds["status"].attrs["flag_meanings"].split()[ej.Status.SINGULAR_CONTROL_MAP] == (
        "singular_control_map")
    assert ds.attrs["plant"] == "InverterRLC"

    dsb = batch.to_xarray(RLC)
    assert dsb["v1"].dims == ("sample", "t") and dsb["status"].dims == ("sample",)
    np.testing.assert_array_equal(dsb["sample"], [0, 1])
    np.testing.assert_array_equal(dsb["i1"].sel(sample=1), batch.x[1, :, 0])
    np.testing.assert_array_equal(dsb["num_steps"], batch.num_steps)
    shifted = eqx.tree_at(lambda s: s.ts, batch, batch.ts + np.array([[0.0], [1.0]]))
    with pytest.raises(ValueError, match="share one save grid"):
        shifted.to_xarray(RLC)


def test_missing_pandas_or_xarray_names_the_extra(sol, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)
    monkeypatch.setitem(sys.modules, "xarray", None)
    with pytest.raises(ImportError, match=r"pandas .*energyjax\[results\]"):
        sol.to_dataframe(RLC)
    with pytest.raises(ImportError, match=r"xarray .*energyjax\[results\]"):
        sol.to_xarray(RLC)


# -- Monte Carlo outputs ------------------------------------------------------------


def test_samples_csv_headers_carry_units_and_read_back(tmp_path):
    params = {"param_R": np.array([0.1, 0.11]), "x0_v1": np.array([79.0, 79.2]),
              "load_min": np.array([500.0, -3.0]), "exo_amplitude": np.array([0.0, 0.05])}
    out = {"status": np.array([ej.Status.OK, ej.Status.SINGULAR_CONTROL_MAP]),
           "settling_time": np.array([1.5, np.inf]), "peak_error": np.array([0.3, 2.0]),
           "wear": np.array([10.0, 20.0]), "num_steps": np.array([120, 40]),
           "y": np.zeros((2, 3))}
    path = tmp_path / "samples.csv"
    mc.write_csv(path, params, out, np.array([True, False]), RLC)
    with open(path, newline="") as f:
        header = next(csv.reader(f))
    assert header == ["sample", "param_R [ohm]", "x0_v1 [V]", "load_min [W]",
                      "exo_amplitude [A]", "status", "settling_time [s]", "peak_error [V]",
                      "wear [(V/s)^2 s]", "num_steps", "meets_spec"]
    df = pd.read_csv(path)
    assert list(df["status"]) == ["ok", "singular_control_map"]
    assert df["settling_time [s]"].iloc[1] == np.inf and df["load_min [W]"].iloc[1] == -3.0
    # the study's own sampler: every sampled input of both plants has a unit
    # the study's own sampler (the generator's, the cheaper): every input has a unit
    _, sampled = mc.sample("generator", mc.default_disturbances("generator"), 2, 0)
    missing = [k for k in sampled if not mc.column_unit(k, ej.SynchronousGenerator)]
    assert not missing
    rlc_keys = ("P0", "step1_rate", "ramp0_duration", "sine0_frequency", "sine0_phase", "y0",
                "x0_i1", "u0", "param_C", "exo_step_time")
    assert [mc.column_unit(k, RLC) for k in rlc_keys] == [
        "W", "1/s", "s", "Hz", "rad", "V", "A", "V", "F", "s"]
    gen = ej.SynchronousGenerator()
    assert [mc.column_unit(k, gen) for k in ("param_K_t", "x0_omega1", "u0", "exo_step")] == [
        "W/cm", "rad/s", "cm", "W"]


def test_histogram_title_counts_the_values_it_leaves_out():
    v = np.r_[np.full(789, np.inf), np.linspace(0.5, 3.0, 192)]
    shown, title = mc.histogram_values("settling_time", v, "s")
    assert title == "settling_time [s] (789 of 981 not settled, not shown)"
    assert len(shown) == 192 and np.all(np.isfinite(shown))
    shown, title = mc.histogram_values("peak_error", [1.0, np.nan, 2.0, np.inf], "V")
    assert title == "peak_error [V] (2 of 4 non-finite, not shown)"
    np.testing.assert_array_equal(shown, [1.0, 2.0])
    assert mc.histogram_values("wear", [1.0, 2.0])[1] == "wear"  # nothing left out


def test_failures_and_specification_misses_are_ranked_apart():
    # failures: the lowest 4 % of load_min (rare); misses among the ok samples: a large
    # exogenous step with a high initial output (frequent). Ranked together, the two
    # causes of the misses are the top two and the failures' cause does not show.
    rng = np.random.default_rng(0)
    n = 1000
    params = {k: rng.random(n) for k in ("load_min", "exo_step", "param_R", "y0")}
    failed = params["load_min"] < 0.04
    missed = ~failed & (params["exo_step"] + params["y0"] > 1.0)
    out = {"status": np.where(failed, ej.Status.SINGULAR_CONTROL_MAP, ej.Status.OK)}
    meets = ~failed & ~missed
    causes = mc.failure_causes(params, out, meets)
    assert causes["failures"][0][0] == "load_min"
    assert {k for k, _ in causes["misses"]} == {"exo_step", "y0"}
    assert causes["failures"][0][1] > 3 * causes["failures"][1][1]
    assert "load_min" not in mc.influential(params, ~meets)  # the mixed ranking hides it
    # nothing to explain
    assert mc.rank_inputs(params, np.zeros(n, bool)) == []

    from matplotlib.figure import Figure
    axes = Figure().subplots(1, 2)
    assert mc.failure_map(axes, out, params, meets, RLC) == causes
    assert axes[0].get_xlabel() == "load_min [W]"
    assert {axes[1].get_xlabel(), axes[1].get_ylabel()} == {"exo_step [A]", "y0 [V]"}
    assert axes[1].get_title() == f"specification misses among the ok: {missed.sum()} of " \
                                  f"{(~failed).sum()}"


# -- tuning plots ---------------------------------------------------------------------


def test_before_after_limits_show_every_curve():
    ts = np.linspace(0.0, 5.0, 11)
    paper = 80.0 - 6.0 * np.exp(-ts)  # down to 74 V: below the old fixed 78 V limit
    tuned = 80.0 + 0.5 * np.exp(-ts) * np.sin(5 * ts)
    failed = np.r_[80.0, 85.0, np.full(9, np.nan)]  # nan past a failure is skipped
    lo, hi = tune.curve_limits([paper, tuned, failed], include=80.0)
    assert lo < 74.0 and hi > 85.0
    assert lo > 74.0 - 0.1 * 11 and hi < 85.0 + 0.1 * 11  # a small margin, no more
    assert tune.curve_limits([np.full(3, np.nan)]) is None
    lo, hi = tune.curve_limits([np.full(3, 80.0)], include=80.0)
    assert lo < 80.0 < hi


def test_a_solution_knows_its_plant_and_gives_floats_and_stats(sol, batch):
    assert sol.plant_type is ej.InverterRLC
    # labelled with the plant's names and units without being told the plant
    assert list(sol.to_dataframe().columns) == list(sol.to_dataframe(RLC).columns)
    assert "i1 [A]" in sol.to_dataframe().columns
    m = ej.metrics(sol, band=0.1)
    assert isinstance(m["num_steps"], int) and all(
        isinstance(v, float) for k, v in m.items() if k != "num_steps")
    assert sol.stats["num_steps"] == sol.num_steps
    batched = jax.vmap(lambda s: ej.metrics(s, band=0.1))(batch)  # traced: arrays
    assert np.shape(batched["peak_error"]) == (2,)
