"""The one front door's checks: strategy objects of the wrong type or with tolerances no
step can meet fail at the call, naming the argument, before anything is traced."""

import jax.numpy as jnp
import pytest

import energyjax as ej

PLANT, LOAD, FBLC = ej.InverterRLC(), ej.ConstantLoad(1000.0), ej.FeedbackLinearization(10., 10.)
X0 = jnp.array([12.8, 79.0])


def _simulate(**kw):
    kw.setdefault("y_ref", 80.0)
    return ej.simulate(PLANT, LOAD, FBLC, X0, 1.0, **kw)


@pytest.mark.parametrize("kw, error, match", [
    (dict(stepsize_controller="pid"), TypeError, "stepsize_controller must be a diffrax"),
    (dict(solver="rodas5"), TypeError, "solver must be a diffrax solver object"),
    (dict(stepsize_controller=ej.default_stepsize_controller(float("nan"), 1e-8)), ValueError,
     "rtol must be finite and >= 0"),
    (dict(stepsize_controller=ej.default_stepsize_controller(-1e-6, 1e-8)), ValueError,
     "rtol must be finite and >= 0"),
    (dict(stepsize_controller=ej.default_stepsize_controller(0.0, 0.0)), ValueError,
     "rtol and atol are both 0"),
    (dict(y_ref=None), TypeError, r"y_ref \(the output reference"),
    (dict(communication=ej.Sampled(1e-3)), TypeError, "belong to a network"),
])
def test_bad_strategies_and_missing_arguments_are_named(kw, error, match):
    with pytest.raises(error, match=match):
        _simulate(**kw)


def test_a_missing_layer_is_named():
    with pytest.raises(TypeError, match="controller is missing"):
        ej.simulate(PLANT, LOAD, x0=X0, t1=1.0, y_ref=80.0)


def test_a_network_goes_through_the_same_door():
    net = ej.ring4()
    y0 = net.initial_state()
    with pytest.raises(TypeError, match="y_ref, limits belong to a single closed loop"):
        ej.simulate(net, y0, 0.01, y_ref=80.0, limits=ej.Limits(u_max=100.0))
    with pytest.raises(TypeError, match="t1 is missing"):
        ej.simulate(net, y0)
    with pytest.raises(NotImplementedError, match="use batching=ej.Chunks"):
        ej.simulate(net, y0, 0.01, batching=ej.Pooled())
    with pytest.raises(TypeError, match="stepsize_controller must be a diffrax"):
        ej.simulate(net, y0, 0.01, stepsize_controller="pid")


def test_a_batch_of_network_states_is_each_state_solved_alone():
    import jax

    net = ej.ring4()
    y0 = net.initial_state()
    ys = jax.tree.map(lambda a: jnp.stack([a, a * 0.999]), y0)
    kw = dict(ts=jnp.array([0.0, 0.002]))
    batch = ej.simulate(net, ys, 0.002, batching=ej.Chunks(size=2), **kw)
    second = ej.simulate(net, jax.tree.map(lambda a: a[1], ys), 0.002, **kw)
    assert [int(s) for s in batch.status] == [0, 0]
    assert batch.ys["x"].shape[0] == 2
    assert jnp.max(jnp.abs(batch.ys["x"][1] - second.ys["x"])) <= 1e-9 * 80.0
