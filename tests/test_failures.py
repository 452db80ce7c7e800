"""Bad input and failures: front-door errors for concrete arguments, true statuses
at once for what only the solve can see (NaN loads, gains, inputs, a zero step)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax import tuning as tn

PLANT = ej.InverterRLC()
X0 = jnp.array([12.8, 79.0])
FBLC = ej.FeedbackLinearization(10.0, 10.0)
MAX_STEPS = 2_000  # before the fail-fast guard, the NaN samples ran to this: out_of_steps


def _one(P, K1, u0, dt0):
    return ej.simulate(PLANT, ej.ConstantLoad(P), ej.FeedbackLinearization(K1, 10.0), X0, 0.5,
                       y_ref=80.0, u0=u0, n_save=6, interactions=False, dt0=dt0,
                       max_steps=MAX_STEPS)


@functools.cache
def _batch():
    return jax.jit(jax.vmap(_one))


CLEAN = dict(P=[1000.0, 900.0, 1100.0, 1000.0, 1050.0], K1=[10.0] * 5, u0=[79.0] * 5,
             dt0=[1e-6] * 5)


def _run(**bad):
    args = {k: np.array(v) for k, v in CLEAN.items()}
    for k, (i, value) in bad.items():
        args[k][i] = value
    return _batch()(*(jnp.asarray(args[k]) for k in ("P", "K1", "u0", "dt0")))


@functools.cache
def _clean():
    return _run()


@pytest.mark.parametrize("bad, expect", [
    (dict(P=(1, np.nan)), "nonfinite"),
    (dict(K1=(2, np.nan)), "nonfinite"),
    (dict(u0=(3, np.nan)), "nonfinite"),
    (dict(P=(1, np.inf)), "nonfinite"),
    (dict(dt0=(4, 0.0)), "solver_failed"),
])
def test_a_bad_traced_input_ends_its_sample_at_once_and_leaves_the_batch_alone(bad, expect):
    sol, clean = _run(**bad), _clean()
    (i,) = {i for i, _ in bad.values()}
    assert ej.status_name(sol.status[i]) == expect
    assert int(sol.num_steps[i]) <= 12  # not MAX_STEPS
    assert float(sol.t_final[i]) == 0.0
    # the failure row at t = 0 holds the initial state, later rows are nan
    np.testing.assert_array_equal(sol.x[i, 0], X0)
    assert np.all(np.isnan(sol.x[i, 1:]))
    others = np.array([j for j in range(5) if j != i])
    assert [ej.status_name(s) for s in sol.status[others]] == ["ok"] * 4
    for field in ("x", "u", "E", "num_steps"):  # the same batch width: bit-identical
        np.testing.assert_array_equal(getattr(sol, field)[others], getattr(clean, field)[others])


def test_the_healthy_samples_of_a_batch_match_their_unbatched_runs():
    clean = _clean()
    for i in (0, 2):
        one = _one(CLEAN["P"][i], 10.0, 79.0, 1e-6)
        assert int(one.num_steps) == int(clean.num_steps[i])
        # batch widths differ in round-off only (see the Monte Carlo tests for the bound)
        np.testing.assert_allclose(clean.x[i], one.x, rtol=1e-11, atol=0)


class _BrokenLoad(ej.AbstractLoad):
    """A user's load that is undefined (nan) from t = 1.25 s on."""

    def power(self, t):
        return jnp.where(t < 1.25, 1000.0, jnp.nan)


def test_a_nan_appearing_mid_run_ends_the_solve_where_it_appears():
    sol = ej.simulate(PLANT, _BrokenLoad(), FBLC, X0, 2.0, y_ref=80.0, u0=79.0, n_save=21,
                      interactions=False, max_steps=MAX_STEPS)
    assert ej.status_name(sol.status) == "nonfinite"
    assert 1.25 - 1e-9 <= float(sol.t_final) <= 1.25
    assert int(sol.num_steps) <= 300  # not MAX_STEPS
    valid = np.asarray(sol.ts) <= float(sol.t_final)
    assert np.all(np.isfinite(np.asarray(sol.y)[valid])) and np.all(np.isnan(np.asarray(sol.y)[~valid]))


# -- the front door: concrete arguments are checked before anything is traced --------

def _sim(**kw):
    args = dict(plant=PLANT, load=ej.ConstantLoad(1000.0), controller=FBLC, x0=X0, t1=1.0,
                y_ref=80.0, u0=79.0)
    args.update(kw)
    return ej.simulate(args.pop("plant"), args.pop("load"), args.pop("controller"),
                       args.pop("x0"), args.pop("t1"), **args)


@pytest.mark.parametrize("kw, error, match", [
    (dict(t0=2.0), ValueError, "t0 must be < t1"),
    (dict(t1=0.0), ValueError, "t0 must be < t1"),
    (dict(dt0=-1e-6), ValueError, "dt0"),
    (dict(dt0=0.0), ValueError, "dt0"),
    (dict(ts=jnp.array([0.0, 0.5, 0.4, 1.0])), ValueError, "strictly increasing; ts\\[1\\]"),
    (dict(ts=jnp.array([1.0, 0.5, 0.0])), ValueError, "strictly increasing"),
    (dict(ts=jnp.array([0.0, jnp.nan, 1.0])), ValueError, "ts must be finite"),
    (dict(ts=jnp.array([0.0, 2.0])), ValueError, "inside \\[t0, t1\\]"),
    (dict(ts=jnp.array([0.5])), ValueError, "at least two"),
    (dict(n_save=1), ValueError, "n_save must be an int >= 2"),
    (dict(map_tol=-1e-3), ValueError, "map_tol"),
    (dict(map_tol=0.0), ValueError, "map_tol"),
    (dict(exogenous=0.5), TypeError, "exogenous must be an AbstractLoad"),
    (dict(y_ref=-80.0), ValueError, "y_ref"),
    (dict(y_ref=[80.0, 81.0]), TypeError, "y_ref must be a real scalar"),
    (dict(u0=jnp.nan), ValueError, "u0 must be finite"),
    (dict(max_steps=0), ValueError, "max_steps"),
    (dict(plant=ej.InverterRLC(R=[0.1, 0.2])), TypeError, "InverterRLC.R must be a scalar"),
    (dict(controller=ej.FeedbackLinearization([10.0, 20.0], 10.0)), TypeError,
     "FeedbackLinearization.K1 must be a scalar"),
    (dict(x0=jnp.array([12.8, 79.0, 1.0])), ValueError, "x0 must have shape"),
])
def test_simulate_refuses_bad_concrete_arguments_by_name(kw, error, match):
    with pytest.raises(error, match=match):
        _sim(**kw)


def test_metrics_and_problems_refuse_nonpositive_bands_and_references():
    with pytest.raises(ValueError, match="band"):
        ej.metrics(None, -1.0)
    with pytest.raises(ValueError, match="band"):
        ej.settling_time(None, 0.0)
    kw = dict(horizon=1.0, y_ref=80.0, band=0.1, nominal_load=1000.0)
    for name, value in (("y_ref", -80.0), ("horizon", 0.0), ("band", np.nan)):
        with pytest.raises(ValueError, match=f"make_problem: {name}"):
            tn.make_problem(PLANT, FBLC, **dict(kw, **{name: value}))
    with pytest.raises(TypeError, match="make_problem: y_ref must be a real scalar"):
        tn.make_problem(PLANT, FBLC, **dict(kw, y_ref=[80.0]))
