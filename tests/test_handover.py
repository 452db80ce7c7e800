"""The hand-over to a conventional law where the energy laws' map back is singular: a
start-up from rest, the energy law untouched far from the singularity, the refusals."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax.experiments.configs import TuneConfig

MODEL = ej.InverterRLC()
V, P = 80.0, 1000.0
#: from rest: no inductor current, the capacitor charged to the reference
REST = jnp.array([0.0, V])
U_REST = V  # the input that holds the charged capacitor without current
#: gains `energyjax tune` finds on the deployable problem (high enough to settle in 3 s)
FAST = ej.FeedbackLinearization(58071.0, 3032.0)
TS = jnp.array([0.0, 1.0, 3.0])
HAND = ej.Handover(ej.Proportional(), 0.05)


@pytest.fixture(scope="module")
def run():
    @jax.jit
    def solve(plant, controller, x0, u0, handover):
        return ej.simulate(plant, ej.ConstantLoad(P), controller, x0, 3.0, y_ref=V, u0=u0,
                           ts=TS, model=MODEL, handover=handover)

    return solve


def test_the_energy_law_cannot_start_from_rest_without_a_handover(run):
    sol = run(MODEL, FAST, REST, U_REST, None)
    assert int(sol.status) == ej.Status.SINGULAR_CONTROL_MAP
    assert float(sol.t_final) == 0.0


def test_a_start_from_rest_settles_with_the_handover(run):
    sol = run(MODEL, FAST, REST, U_REST, HAND)
    assert int(sol.status) == ej.Status.OK
    assert abs(float(sol.y[-1]) - V) < 1e-3
    # the inductor current has risen to the load's, where the energy law steers alone
    assert float(sol.x[-1, 0]) == pytest.approx(float(MODEL.equilibrium(V, P)[0]), rel=1e-3)
    assert float(HAND.weight(sol.x[-1, :1])) > 0.999


def test_integral_action_corrects_a_wrong_model_after_a_start_from_rest(run):
    plant = ej.InverterRLC(R=MODEL.R * 1.1, L=MODEL.L, C=MODEL.C)
    law = ej.IntegralAction(FAST, 1.0)
    sol = run(plant, law, REST, U_REST, HAND)
    bare = run(plant, FAST, REST, U_REST, HAND)
    assert int(sol.status) == int(bare.status) == ej.Status.OK
    assert abs(float(bare.y[-1]) - V) > 0.3  # the model error's offset, off the 0.1 V band
    assert abs(float(sol.y[-1]) - V) < 0.05  # removed by the integral


def test_far_from_the_singularity_the_handover_leaves_the_law_as_it_was(run):
    x0 = MODEL.equilibrium(V, P) * jnp.array([1.0, 0.99])
    u0 = MODEL.steady_input(V, P)
    bare = run(MODEL, FAST, x0, u0, None)
    # 1 mA against 12.5 A: the map back off by (1e-3/12.5)^2 = 6e-9
    thin = run(MODEL, FAST, x0, u0, ej.Handover(ej.Proportional(), 1e-3))
    assert int(bare.status) == int(thin.status) == ej.Status.OK
    np.testing.assert_allclose(np.asarray(thin.x), np.asarray(bare.x), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(thin.u), np.asarray(bare.u), rtol=1e-6)


def test_the_handover_blends_as_its_formula_says():
    h = ej.Handover(ej.Proportional(), 0.5, tau=1e-2)
    a, b, u, u_f = jnp.array([2.0]), jnp.array([3.0]), 70.0, 80.0
    want = (2.0 * 3.0 + 0.25 * (80.0 - 70.0) / 1e-2) / (4.0 + 0.25)
    assert float(h.rate(a, b, u, u_f)[0]) == pytest.approx(want)
    assert float(h.weight(a)) == pytest.approx(4.0 / 4.25)
    # one-sided (the default): a reversed current counts as none, the fallback steers
    assert float(h.rate(-a, b, u, u_f)[0]) == pytest.approx((80.0 - 70.0) / 1e-2)
    assert float(h.weight(-a)) == 0.0
    two = ej.Handover(ej.Proportional(), 0.5, tau=1e-2, one_sided=False)
    assert float(two.weight(-a)) == pytest.approx(4.0 / 4.25)


class _Stateful(ej.AbstractController):
    def init_state(self, loop, x0, u0):
        return jnp.zeros((1,))

    def input_and_rate(self, t, x, c, loop):
        return c[0], jnp.zeros((1,))


@pytest.mark.parametrize("make, error, match", [
    (lambda: ej.Handover(object(), 0.05), TypeError, "fallback must be a controller"),
    (lambda: ej.Handover(FAST, 0.05), TypeError, "not an energy law"),
    (lambda: ej.Handover(ej.Proportional(), 0.0), ValueError, "width"),
    (lambda: ej.Handover(ej.Proportional(), float("nan")), ValueError, "width"),
    (lambda: ej.Handover(ej.Proportional(), 0.05, tau=-1.0), ValueError, "tau"),
    (lambda: ej.Handover(ej.Proportional(), 0.05, one_sided="yes"), TypeError, "one_sided"),
])
def test_a_bad_handover_is_refused(make, error, match):
    with pytest.raises(error, match=match):
        make()


@pytest.mark.parametrize("plant, controller, handover, error, match", [
    (MODEL, ej.Proportional(), HAND, TypeError, "no map back to hand over"),
    (MODEL, FAST, "proportional", TypeError, "must be energyjax.Handover"),
    (MODEL, ej.SlidingMode(10.0, 10.0), HAND, NotImplementedError, "exact-sign"),
    (ej.SynchronousGenerator(), ej.FeedbackLinearization(10.0, 10.0), HAND,
     NotImplementedError, "map_back_equation"),
    (MODEL, FAST, ej.Handover(_Stateful(), 0.05), TypeError, "without a state"),
])
def test_a_handover_the_loop_cannot_take_is_refused(plant, controller, handover, error,
                                                    match):
    with pytest.raises(error, match=match):
        ej.simulate(plant, ej.ConstantLoad(P), controller, REST, 1.0, y_ref=V, u0=U_REST,
                    handover=handover)


def test_tune_takes_a_handover_width_for_the_rlc_fblc_only():
    assert TuneConfig(experiment="rlc-timevarying", handover=0.05).handover == 0.05
    for bad in (dict(handover=0.0), dict(handover=0.05, controller="smc"),
                dict(handover=0.05, experiment="generator")):
        with pytest.raises(ValueError, match="handover"):
            TuneConfig(**bad)


def test_the_start_up_is_differentiable_in_the_gains():
    """Forward-mode derivative of the output and input 20 ms into a start from rest
    (through the hand-over, which is over in about 100 µs at these gains) against
    central differences."""

    def y_early(k):
        sol = ej.simulate(MODEL, ej.ConstantLoad(P), ej.FeedbackLinearization(k[0], k[1]),
                          REST, 0.02, y_ref=V, u0=U_REST, ts=jnp.array([0.02]),
                          handover=HAND, adjoint=dfx.ForwardMode())
        return jnp.stack([sol.y[-1], sol.u[-1]])

    k = jnp.array([58071.0, 3032.0])
    jac = jax.jit(jax.jacfwd(y_early))(k)
    f = jax.jit(y_early)
    h = 1e-3 * k
    fd = jnp.stack([(f(k + h[j] * jnp.eye(2)[j]) - f(k - h[j] * jnp.eye(2)[j])) / (2 * h[j])
                    for j in range(2)], axis=1)
    assert bool(jnp.all(jnp.isfinite(jac))) and float(jnp.max(jnp.abs(jac))) > 0
    np.testing.assert_allclose(np.asarray(jac), np.asarray(fd), rtol=1e-3,
                               atol=1e-3 * float(jnp.max(jnp.abs(fd))))
