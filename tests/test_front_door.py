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
    (dict(quadratures="no"), TypeError, "quadratures must be True or False"),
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
    with pytest.raises(TypeError, match="cost integrals are part of its state"):
        ej.simulate(net, y0, 0.01, quadratures=True)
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


_RING = ej.ring4(controller=FBLC)
_Y0 = _RING.initial_state()


def _with(key, fn):
    return {**_Y0, key: fn(_Y0[key])}


@pytest.mark.parametrize("args, kw, error, match", [
    ((_Y0, -0.01), {}, ValueError, r"t0 must be < t1, got t0 = 0.0 and t1 = -0.01"),
    ((_Y0, 0.01), dict(t0=0.01), ValueError, "t0 must be < t1"),
    ((_Y0, float("nan")), {}, ValueError, r"t1 \(horizon\) must be finite"),
    ((_Y0, 0.01), dict(dt0=0.0), ValueError, r"dt0 \(initial step\)"),
    ((_Y0, 0.01), dict(ts=jnp.array([0.0, 0.02])), ValueError, "ts must lie inside"),
    ((_Y0, 0.01), dict(n_save=1), ValueError, "n_save must be an int >= 2"),
    ((_Y0, 0.01), dict(stepsize_controller=ej.default_stepsize_controller(-1e-6, 1e-8)),
     ValueError, "rtol must be finite and >= 0"),
    ((_with("x", lambda a: a.at[1, 0].set(jnp.nan)), 0.01), {}, ValueError,
     r"y0\['x'\] must be finite, got nan at index \(1, 0\)"),
    (({k: v for k, v in _Y0.items() if k != "c"}, 0.01), {}, ValueError,
     r"missing \['c'\]\): start from Network.initial_state"),
    (({**_Y0, "z": jnp.zeros(3)}, 0.01), {}, ValueError, r"unknown \['z'\]"),
    ((_with("x", lambda a: a[:, :1]), 0.01), {}, ValueError,
     r"y0\['x'\] must have shape \(4, 2\), got \(4, 1\)"),
    (([1.0, 2.0], 0.01), {}, TypeError, "y0 must be the network's state dict"),
])
def test_a_network_run_with_bad_arguments_is_refused_before_it_starts(args, kw, error, match):
    """The single loop's checks of the grid and the solve, and the state checked against
    `Network.state_shapes` (entries, shapes, finite), all before anything is traced."""
    with pytest.raises(error, match=match):
        ej.simulate(_RING, *args, **kw)


def test_a_network_state_that_turns_nan_inside_a_trace_ends_nonfinite_at_once():
    """Traced values pass the front door; a NaN state or load then ends its sample
    `nonfinite` within a few steps (not after max_steps as `out_of_steps`), and the
    batch's other samples run on."""
    import jax

    net = ej.ring4()  # constant voltage commands: the cheapest network to compile
    y0 = net.initial_state()

    def run(v, p):
        y = {**y0, "x": y0["x"].at[0, 1].set(v)}
        return ej.simulate(net.with_load("n2", ej.ConstantLoad(p)), y, 0.01, n_save=3)

    sol = jax.jit(jax.vmap(run))(jnp.array([jnp.nan, 80.0, 80.0]),
                                 jnp.array([1000.0, jnp.nan, 1000.0]))
    assert [ej.status_name(s) for s in sol.status] == ["nonfinite", "nonfinite", "ok"]
    assert int(jnp.max(sol.stats["num_steps"][:2])) < 20


@pytest.mark.parametrize("make, match", [
    (lambda: ej.Source(ej.InverterRLC(), v_ref=float("nan")), r"Source.v_ref .* finite and > 0"),
    (lambda: ej.Source(ej.InverterRLC(), v_ref=0.0), r"Source.v_ref .* finite and > 0"),
    (lambda: ej.Source(ej.InverterRLC(), nominal_load=float("nan")),
     r"Source.nominal_load \[W\] must be finite"),
    (lambda: _RING.with_trip("n1", "n2", 0.1).with_trip("n1", "n2", 0.2),
     "line n1-n2 already has a trip window"),
    (lambda: _RING.with_trip("n1", "n2", 0.1).unplug("n2", 0.2), "already has a trip window"),
    (lambda: ej.Network(_RING.nodes, {n: ej.Source(ej.InverterRLC()) for n in _RING.nodes}, {},
                        [ej.Line(a, b, 0.2, 2e-6) for a, b in _RING.line_ends],
                        trips=[ej.Trip("n1", "n2", 0.1), ej.Trip("n2", "n1", 0.2)]),
     "two trips of line n2-n1"),
])
def test_a_source_or_trip_that_cannot_be_is_refused_where_it_is_made(make, match):
    with pytest.raises(ValueError, match=match):
        make()
