"""Batches: a failing sample is reported and leaves the others untouched, and
gradients through a vmapped Rosenbrock solve stay finite."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej

# Issue-3 load profiles (P0, a1, a2, t1, t2, A). From the paper's fixed initial
# state (12.8 A, 79 V, 79 V) the second loses the operating point.
PROFILES = jnp.array([
    [1063.981, 137.698, 26.175, 3.805, 7.448, 0.274],
    [1214.443, -279.849, 137.793, 1.527, 7.590, 54.146],
    [879.827, -46.388, -283.008, 1.373, 7.012, 64.719],
])


def _run(prof):
    P0, a1, a2, t1, t2, A = prof
    load = (ej.ConstantLoad(P0) + ej.SigmoidStep(a1, t1, 10.0) + ej.SigmoidStep(a2, t2, 10.0)
            + ej.Sinusoid(A, 0.5, 0.0))
    sol = ej.simulate(
        ej.InverterRLC(), load, ej.FeedbackLinearization(10.0, 10.0), jnp.array([12.8, 79.0]),
        10.0, y_ref=80.0, u0=79.0, n_save=201, interactions=False,
        stepsize_controller=ej.default_stepsize_controller(1e-6, 1e-8),
    )
    return dict(v=sol.y, status=sol.status, t_final=sol.t_final)


def test_a_collapsing_sample_is_reported_and_does_not_touch_the_others():
    run = jax.jit(ej.chunked_vmap(_run, 2))
    with_bad = run(PROFILES)
    without = run(PROFILES[jnp.array([0, 2])])
    status = [ej.status_name(s) for s in with_bad["status"]]
    assert status[0] == status[2] == "ok"
    assert status[1] in ("port_collapse", "singular_control_map"), status
    assert float(with_bad["t_final"][1]) < 1.0  # it collapses within the first second
    assert np.all(np.isnan(np.asarray(with_bad["v"][1])[-10:]))  # masked after the failure
    np.testing.assert_allclose(with_bad["v"][jnp.array([0, 2])], without["v"], rtol=1e-12)
    assert np.all(np.abs(np.asarray(without["v"])[:, -1] - 80.0) < 0.01)


def test_vmapped_gradients_are_finite_when_samples_finish_at_different_steps():
    # Under vmap, finished samples take zero-length steps; 1/h there once gave NaN.
    def cost(k):
        def f(t, y, args):
            return {"s": -k * y["s"] + jnp.sin(t), "q": jnp.sum(y["s"] ** 2, keepdims=True)}

        sol = dfx.diffeqsolve(
            dfx.ODETerm(f), ej.Rodas5(passive=("q",)), 0.0, 2.0, 1e-3,
            {"s": jnp.array([1.0]), "q": jnp.zeros(1)}, saveat=dfx.SaveAt(t1=True),
            stepsize_controller=dfx.PIDController(rtol=1e-8, atol=1e-10),
        )
        return sol.ys["q"][-1, 0]

    ks = jnp.array([0.5, 5.0, 500.0])
    batched = jax.jit(jax.vmap(jax.grad(cost)))(ks)
    grad = jax.jit(jax.grad(cost))
    single = jnp.stack([grad(k) for k in ks])
    assert np.all(np.isfinite(np.asarray(batched)))
    np.testing.assert_allclose(batched, single, rtol=1e-9)
