"""DC networks: Kirchhoff and Tellegen at every node along simulated trajectories, the
energy balance of the whole network, the cases (ring4, the Baran-Wu feeder through
pandapower) and the refusal of networks that cannot be built."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej
from energyjax.network import NodeLoads


def _solve(net, t1):
    y0 = net.initial_state()
    sol = ej.simulate(net, y0, t1, ts=jnp.linspace(0.0, t1, 41))
    assert sol.result == dfx.RESULTS.successful, sol.result
    return sol


@pytest.fixture(scope="module")
def ring():
    net = ej.ring4()
    return net, _solve(net, 0.3)


@eqx.filter_jit
def _over(name, net, *args):
    """`net.<name>` vmapped over the saved points, compiled once per network structure
    (a `jax.jit` of a fresh lambda retraces on every call)."""
    return jax.vmap(getattr(net, name))(*args)


def _at(sol, k):
    return jax.tree.map(lambda a: a[k], sol.ys)


def test_ring4_port_powers_and_their_rates_sum_to_zero_at_every_node(ring):
    """At every saved point and node, the powers into every port at the node (source,
    lines, load), their reactive-power rates Q̇ = e ḟ − f ė and tangent powers, each from
    its component's own effort and flow by jvp along the network's dynamics, sum to zero:
    the paper's interconnection condition ż_i^r = −Σ_j ż_j^r."""
    net, sol = ring
    bal = np.asarray(_over("node_balance", net, sol.ts, sol.ys))  # (time, 3, nodes)
    pp = _over("port_powers", net, sol.ts, sol.ys)
    scale = [float(jnp.max(jnp.abs(pp["source"].P))), float(jnp.max(jnp.abs(pp["source"].Qdot))),
             float(jnp.max(jnp.abs(pp["source"].Pt)))]
    for k in range(3):
        assert scale[k] > 0
        assert np.max(np.abs(bal[:, k])) <= 1e-12 * scale[k] * 10, (k, np.max(np.abs(bal[:, k])))
    # the sources' ports are the plants' own: power into the source is -r = -v i_net
    y = _at(sol, 20)
    v = net.voltages(y)
    i_net = net.net_currents(sol.ts[20], y)
    np.testing.assert_allclose(pp["source"].P[20], -(v * i_net)[np.asarray(net.source_index)],
                               rtol=1e-13)


def test_ring4_lines_carry_power_between_sources_at_different_references(ring):
    net, sol = ring
    y = _at(sol, -1)
    assert np.max(np.abs(np.asarray(y["i"]))) > 0.5
    v = np.asarray(net.voltages(y))
    assert v.max() - v.min() > 0.05  # the references 79.6 .. 80.4 V pull the nodes apart
    # a line's two port powers differ by what it dissipates and stores
    pp = net.port_powers(sol.ts[-1], y)
    d = net.vector_field(sol.ts[-1], y)["i"]
    np.testing.assert_allclose(pp["line_a"].P + pp["line_b"].P,
                               net.line_R * y["i"] ** 2 + net.line_L * y["i"] * d, rtol=1e-9,
                               atol=1e-9)


def test_the_network_stored_energy_changes_by_supplied_minus_lost_minus_consumed(ring):
    """Ė of the whole network (sources, buses, lines) by jvp along its vector field equals
    the sources' input power − the sources' and lines' losses − the loads' power."""
    net, sol = ring
    for k in (0, 10, 40):
        t, y = sol.ts[k], _at(sol, k)
        _, e_dot = jax.jvp(net.stored_energy, (y,), (net.vector_field(t, y),))
        sup, diss, cons = net.power_terms(t, y)
        np.testing.assert_allclose(e_dot, sup - diss - cons, rtol=1e-11, atol=1e-8 * float(sup))


def test_case33bw_is_read_through_pandapower_and_recast_as_documented():
    pn = pytest.importorskip("pandapower.networks")
    feeder = pn.case33bw()
    opts = ej.Case33bwOptions()
    net = ej.case33bw(opts)
    assert len(net.nodes) == 33 and len(net.line_ends) == int(feeder.line.in_service.sum()) == 32
    assert net.source_nodes == tuple(str(s) for s in sorted(opts.sources))
    assert len(net.bus_nodes) == 33 - len(opts.sources)
    np.testing.assert_allclose(sum(float(ld.power(0.0)) for ld in net.loads), opts.total_load,
                               rtol=1e-12)
    # per-unit impedance scaling and L = X / omega, for the first line
    p_ac = float(feeder.load.p_mw.sum()) * 1e6
    z = (opts.v_dc**2 / opts.total_load) / ((12.66e3) ** 2 / p_ac)
    line = feeder.line.iloc[0]
    np.testing.assert_allclose(net.line_R[0], line.r_ohm_per_km * line.length_km * z, rtol=1e-12)
    np.testing.assert_allclose(net.line_L[0], line.x_ohm_per_km * line.length_km * z
                               / (2 * np.pi * opts.frequency), rtol=1e-12)
    sol = _solve(net, 0.05)
    bal = np.asarray(_over("node_balance", net, sol.ts, sol.ys))
    assert np.max(np.abs(bal[:, 0])) < 1e-9 * opts.total_load
    v = np.asarray(net.voltages(_at(sol, -1)))
    assert 75.0 < v.min() and v.max() < 85.0
    with pytest.raises(ej.NetworkError, match="source bus 40 is not a bus"):
        ej.case33bw(ej.Case33bwOptions(sources=(0, 40)))


def _line(a, b):
    return ej.Line(a, b, 0.05, 2e-6)


SRC = ej.Source(ej.InverterRLC())

BAD = {
    "no capacitance": (dict(nodes=("a", "b"), sources={"a": SRC}, buses={}, lines=[_line("a", "b")]),
                       "node 'b' has no capacitance"),
    "two holders": (dict(nodes=("a",), sources={"a": SRC}, buses={"a": 1e-3}, lines=[]),
                    "node 'a' has a source and a bus capacitor"),
    "unknown end": (dict(nodes=("a",), sources={"a": SRC}, buses={}, lines=[_line("a", "z")]),
                    "line a-z ends at unknown node 'z'"),
    "self loop": (dict(nodes=("a",), sources={"a": SRC}, buses={}, lines=[_line("a", "a")]),
                  "connects node 'a' to itself"),
    "parallel": (dict(nodes=("a", "b"), sources={"a": SRC}, buses={"b": 1e-3},
                      lines=[_line("a", "b"), _line("b", "a")]), "two lines between 'b' and 'a'"),
    "island": (dict(nodes=("a", "b", "c"), sources={"a": SRC}, buses={"b": 1e-3, "c": 1e-3},
                    lines=[_line("a", "b")]), "node 'c' has no path to a source"),
    "no source": (dict(nodes=("b",), sources={}, buses={"b": 1e-3}, lines=[]),
                  "at least one source"),
    "bad capacitance": (dict(nodes=("a", "b"), sources={"a": SRC}, buses={"b": -1.0},
                             lines=[_line("a", "b")]), "bus capacitor at node 'b' must be > 0"),
    "unknown load node": (dict(nodes=("a",), sources={"a": SRC}, buses={}, lines=[],
                               loads={"q": ej.ConstantLoad(1.0)}), "load at unknown node 'q'"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_a_network_that_cannot_be_built_is_refused_naming_the_node_or_line(name):
    kw, message = BAD[name]
    with pytest.raises(ej.NetworkError, match=message):
        ej.Network(**kw)


def test_a_component_that_cannot_sit_at_a_dc_node_is_refused():
    """The generator shares its port flow (a speed), not a voltage: it cannot hold a DC
    node's voltage."""
    with pytest.raises(ej.NetworkError, match="SynchronousGenerator shares its flow"):
        ej.Source(ej.SynchronousGenerator())


def test_loads_are_stacked_by_kind_and_come_back_in_node_order():
    # Constant loads, sums and a sinusoid among six nodes: three kinds, each evaluated by
    # one vmap; the powers and the loads come back in node order.
    loads = [ej.ConstantLoad(100.0), ej.ConstantLoad(50.0) + ej.SigmoidStep(10.0, 0.1, 200.0),
             ej.Sinusoid(5.0, 50.0), ej.ConstantLoad(300.0),
             ej.ConstantLoad(20.0) + ej.SigmoidStep(30.0, 0.2, 100.0), ej.ConstantLoad(0.0)]
    table = NodeLoads(loads)
    assert len(table.groups) == 3 and all(table.stacked)
    t = 0.123
    np.testing.assert_allclose(table.power(t), [float(ld.power(t)) for ld in loads], rtol=1e-14)
    assert [type(ld) for ld in table.loads] == [type(ld) for ld in loads]
    with pytest.raises(ej.NetworkError, match="must be a scalar"):
        NodeLoads([ej.ConstantLoad(jnp.ones(2)), ej.ConstantLoad(1.0)]).power(0.0)


def test_a_line_with_a_bad_impedance_is_refused():
    with pytest.raises(ValueError, match="Line a-b R"):
        ej.Line("a", "b", -0.1, 1e-6)


# -- energy laws at every source ------------------------------------------------------

K1, K2 = 10.0, 10.0


def _ring_fblc(**kw):
    nodes = ("n1", "n2", "n3", "n4")
    loads = {n: ej.ConstantLoad(p) for n, p in zip(nodes, (800.0, 1000.0, 1200.0, 900.0))}
    loads["n3"] = loads["n3"] + ej.SigmoidStep(300.0, 0.5, 20.0)
    return ej.ring4(controller=ej.FeedbackLinearization(K1, K2), loads=loads, **kw)


def _ring_fblc_from(offset, t1=3.0):
    """ring4 with FBLC at every source, started `offset` [V] off every reference, a 300 W
    load step at n3 at 0.5 s."""
    net = _ring_fblc()
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(offset))
    sol = ej.simulate(net, y0, t1, ts=jnp.linspace(0.0, t1, 31))
    assert sol.result == dfx.RESULTS.successful
    return net, sol


def _energy_errors_follow_the_closed_form(net, sol, kept=None):
    """On the saved points (those in `kept`, default all; the quantities are computed on
    every point, so that runs saved on the same grid share the compiled functions)."""
    import scipy.linalg

    kept = np.ones(sol.ts.shape[0], bool) if kept is None else kept
    q = _over("control_quantities", net, sol.ts, sol.ys)
    e, de = np.asarray(q.E - q.E_ref)[kept], np.asarray(q.p - q.p_ref)[kept]
    E_max = float(np.max(np.asarray(q.E)[kept]))
    A = np.array([[0.0, 1.0], [-K1, -K2]])
    for k in range(4):
        assert abs(e[0, k]) > 0.01  # started off the reference
        expect = np.stack([scipy.linalg.expm(A * t) @ np.array([e[0, k], de[0, k]])
                           for t in np.asarray(sol.ts)[kept]])
        # e is a difference of energies of about 22 J, integrated at rtol 1e-8
        np.testing.assert_allclose(e[:, k], expect[:, 0], atol=1e-7 * E_max)
        np.testing.assert_allclose(de[:, k], expect[:, 1], atol=1e-5 * np.max(np.abs(de[:, k])))
    bal = np.asarray(_over("node_balance", net, sol.ts, sol.ys))[kept]
    r = np.asarray(jax.vmap(net.draws)(sol.ts, sol.ys))[kept]
    assert np.max(np.abs(bal[:, 0])) < 1e-9 * float(np.max(np.abs(r)))


def test_fblc_at_every_source_gives_each_node_the_designed_linear_energy_error():
    """With ideal communication (each source's controller receives its node's draw and
    its rates, what its neighbours' port powers sum to) every node's energy error obeys
    ë = −K1 e − K2 ė: the closed form from e(0), ė(0), as in the single loop (to 1e-7 of
    the stored energy; at rtol 1e-8 they differ from it by about 5e-6 relative). Started
    0.1 V below the references, the nodes settle at them."""
    net, sol = _ring_fblc_from(-0.1)
    _energy_errors_follow_the_closed_form(net, sol)
    # the law's residual, ë + K1 e + K2 ė from the true draw, is round-off
    q = _over("control_quantities", net, sol.ts, sol.ys)
    res = np.asarray(_over("law_residual", net, sol.ts, sol.ys))
    assert np.max(np.abs(res)) < 1e-9 * float(np.max(np.abs(q.p)))
    v = np.asarray(net.voltages(_at(sol, -1)))
    np.testing.assert_allclose(v, [80.0, 79.6, 80.4, 80.0], atol=0.02)


def test_from_half_a_volt_below_the_map_back_of_a_source_turns_singular():
    """The energy law regulates E, not v. Started 0.5 V below the references, ring4 under
    FBLC keeps every energy error on the designed closed form, yet n2's inductor current
    falls to zero, where the map back u̇ = (u di1/dt − u_z)/i1 is singular: the run stops
    there with a status that names the node and the time. (An earlier solve without
    this event stepped over it, as round-off decided, to the energy reference's second
    steady state v* = |r| sqrt(L1/C1)/y_ref, n2 near 59 V absorbing 11.5 kW: E(v*) =
    E_ref(r), checked here.)"""
    net = _ring_fblc()
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.5))
    sol = ej.simulate(net, y0, 0.3, ts=jnp.linspace(0.0, 0.3, 31))
    assert int(sol.status) == ej.Status.SINGULAR_CONTROL_MAP and net.nodes[int(sol.node)] == "n2"
    assert 0.1 < float(sol.t_end) < 0.2 and sol.describe(net).startswith(
        "singular_control_map at node n2, t = 0.1")
    kept = np.asarray(sol.ts) < float(sol.t_end)
    _energy_errors_follow_the_closed_form(net, sol, kept)
    assert abs(float(sol.ys["x"][np.argmax(~kept) - 1, 1, 0])) < 0.5  # i1 at n2 near zero
    plant, y, r = ej.InverterRLC(), 79.6, -11.5e3
    v_star = abs(r) * np.sqrt(float(plant.L) / float(plant.C)) / y
    np.testing.assert_allclose(ej.stored_energy(plant, jnp.array([r / v_star, v_star])),
                               plant.energy_reference(jnp.asarray(y), jnp.asarray(r)), rtol=1e-12)


def _one_node(digital):
    load = ej.ConstantLoad(1000.0) + ej.SigmoidStep(300.0, 1.0, 5.0)
    src = ej.Source(ej.InverterRLC(), v_ref=80.0, controller=ej.FeedbackLinearization(K1, K2))
    return ej.Network(("a",), {"a": src}, {}, [], {"a": load}).with_digital(digital), load


def test_integral_action_on_the_node_voltage_brings_ring4_back_from_half_a_volt():
    """From 0.5 V below its references the paper's law takes a source's inductor current
    to zero (the test above); with integral action on each source's node voltage
    (`IntegralAction`, K_I = 10/s) the ring comes back to within 10 mV in 3 s. The law
    residual, the paper's law's, is refused there."""
    law = ej.IntegralAction(ej.FeedbackLinearization(K1, K2), 10.0)
    net = ej.ring4(controller=law)
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.5))
    sol = ej.simulate(net, y0, 3.0, ts=jnp.array([0.0, 3.0]))
    assert sol.describe(net) == "ok"
    v = np.asarray(net.voltages(jax.tree.map(lambda a: a[-1], sol.ys)))
    assert np.max(np.abs(v - net.reference_voltages())) < 0.01
    with pytest.raises(NotImplementedError, match="law_residual with IntegralAction"):
        net.law_residual(0.0, y0)


def test_a_handover_at_the_sources_runs_ring4_through_where_the_map_back_was_singular():
    """The same start, the paper's law with the single loop's `Handover` at every source
    (the proportional law as its fallback, 0.5 A wide): the run goes on where the map
    back stopped it, and the ring settles within 10 mV of its references in 3 s;
    `energy_share` says how much of each source's map back was the energy law's."""
    net = ej.ring4(controller=ej.FeedbackLinearization(K1, K2)).with_handover(
        ej.Handover(ej.Proportional(), 0.5))
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.5))
    sol = ej.simulate(net, y0, 3.0, ts=jnp.linspace(0.0, 3.0, 31))
    assert sol.describe(net) == "ok"
    v = np.asarray(net.voltages(jax.tree.map(lambda a: a[-1], sol.ys)))
    assert np.max(np.abs(v - net.reference_voltages())) < 0.01
    share = np.asarray(jax.vmap(net.energy_share)(sol.ts, sol.ys))
    assert np.all((share > 0.0) & (share <= 1.0)) and share.min() < 0.999
    np.testing.assert_allclose(ej.ring4(controller=ej.FeedbackLinearization(K1, K2))
                               .energy_share(0.0, y0), 1.0)
    with pytest.raises(ej.NetworkError, match="no energy law"):
        ej.ring4(controller=ej.VoltageDroop(0.1)).with_handover(
            ej.Handover(ej.Proportional(), 0.5))
    with pytest.raises(TypeError, match="energyjax.Handover or None"):
        net.with_handover(0.5)


def test_a_one_node_network_is_the_single_loop():
    """A source with its load at its own node and no lines: the network's closed loop is
    `simulate`'s, state and cost integrals."""
    net, load = _one_node(None)
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[0, 1].set(79.0))
    ts = jnp.linspace(0.0, 3.0, 31)
    sol = ej.simulate(net, y0, 3.0, ts=ts)
    ref = ej.simulate(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2), y0["x"][0], 3.0,
                      y_ref=80.0, u0=y0["c"][0, 0], ts=ts, interactions=False, quadratures=True)
    assert ej.status_name(ref.status) == "ok"
    np.testing.assert_allclose(sol.ys["x"][:, 0], ref.x, rtol=1e-7, atol=1e-7)
    names = ej.ClosedLoop(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2),
                          ej.ConstantLoad(0.0), jnp.asarray(80.0)).quadrature_names
    for j, name in enumerate(names):
        np.testing.assert_allclose(sol.ys["q"][:, 0, j], ref.quadratures[name], rtol=1e-6,
                                   atol=1e-9)


def test_a_one_node_network_under_a_digital_implementation_is_the_sampled_single_loop():
    """Every source's law averaged at 10 kHz with a one-period delay: on one node, the
    single loop's `simulate(..., digital=...)`, delay states included."""
    dg = ej.Digital(1e-4, pade=1)
    net, load = _one_node(dg)
    y0 = net.initial_state()
    assert y0["d"].shape == (1, 1)
    y0 = dict(y0, x=y0["x"].at[0, 1].set(79.0))
    ts = jnp.linspace(0.0, 1.0, 11)
    sol = ej.simulate(net, y0, 1.0, ts=ts)
    ref = ej.simulate(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2), y0["x"][0],
                      1.0, y_ref=80.0, u0=y0["c"][0, 0], ts=ts, interactions=False,
                      digital=dg)
    cont = ej.simulate(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2), y0["x"][0],
                       1.0, y_ref=80.0, u0=y0["c"][0, 0], ts=ts, interactions=False)
    assert ej.status_name(ref.status) == "ok" and sol.result == dfx.RESULTS.successful
    np.testing.assert_allclose(sol.ys["x"][:, 0], ref.x, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(sol.ys["c"][:, 0], ref.c, rtol=1e-7, atol=1e-7)
    assert float(jnp.max(jnp.abs(cont.x - ref.x))) > 1e-2  # the delay shows


def test_a_digital_implementation_the_network_cannot_take_is_refused():
    net, _ = _one_node(None)
    with pytest.raises(NotImplementedError, match="exact sampled loop"):
        net.with_digital(ej.Digital(1e-4, exact=True))
    with pytest.raises(NotImplementedError, match="noise"):
        net.with_digital(ej.Digital(1e-4, noise=ej.MeasurementNoise(0.1, 1e4)))
    with pytest.raises(TypeError, match="energyjax.Digital"):
        net.with_digital(1e-4)
    with pytest.raises(ej.NetworkError, match="no controllers"):
        ej.ring4().with_digital(ej.Digital(1e-4))
    dig = net.with_digital(ej.Digital(1e-4))
    y0 = dig.initial_state()
    with pytest.raises(ValueError, match=r"missing \['d'\]\): start from Network.initial_state"):
        ej.simulate(dig, {k: v for k, v in y0.items() if k != "d"}, 1.0)
    coarse = net.with_digital(ej.Digital(1e-2))
    with pytest.raises(ValueError, match="too coarse"):
        ej.simulate(coarse, coarse.initial_state(), 1.0)
    from energyjax.experiments.configs import NetworkConfig

    assert NetworkConfig(sampling=100.0).sampling == 100.0  # `energyjax network --sampling`
    for bad in (dict(sampling=-1.0), dict(sampling=100.0, controller="none")):
        with pytest.raises(ValueError, match="sampling"):
            NetworkConfig(**bad)


def _jacobian_eigenvalues(net):
    from jax.flatten_util import ravel_pytree

    y = net.initial_state()
    z0, unravel = ravel_pytree({k: y[k] for k in ("x", "c", "i")})

    def f(z):
        out = net.vector_field(0.0, dict(y, **unravel(z)))
        return ravel_pytree({k: out[k] for k in ("x", "c", "i")})[0]

    return np.linalg.eigvals(np.asarray(jax.jit(jax.jacfwd(f))(z0))), y


def test_the_map_back_is_unstable_at_a_source_that_absorbs_power():
    """Linearised at ring4's steady state, FBLC at every source has the designed energy
    modes (the roots of s² + K2 s + K1, once per source) and, per source, the map back's
    fast mode λ ≈ −u/(L1 i1). Every source delivers power at the default references and
    the loop is stable; with R = 0.05 Ω the same references make the lines feed n2 more
    than its load takes (i1 < 0 there) and its mode turns unstable: the paper's map back
    u̇ = (u di1/dt − u_z)/i1 needs i1 > 0."""
    designed = np.sort(np.roots([1.0, K2, K1]).real)
    ev, y = _jacobian_eigenvalues(ej.ring4(controller=ej.FeedbackLinearization(K1, K2)))
    assert np.all(y["x"][:, 0] > 0) and np.max(ev.real) < 0
    for root in designed:
        assert np.sum(np.abs(ev - root) < 1e-6 * abs(root)) == 4
    ev, y = _jacobian_eigenvalues(ej.ring4(controller=ej.FeedbackLinearization(K1, K2), R=0.05))
    i1, u = np.asarray(y["x"][:, 0]), np.asarray(y["c"][:, 0])
    assert i1[1] < 0 and np.all(np.delete(i1, 1) > 0)
    unstable = ev.real[ev.real > 0]
    assert len(unstable) == 1
    predicted = -u[1] / (float(ej.InverterRLC().L) * i1[1])
    np.testing.assert_allclose(unstable[0], predicted, rtol=0.05)


def test_synthetic_networks_are_seeded_connected_and_have_a_steady_state():
    radial = ej.synthetic_network(30, "radial", seed=3)
    meshed = ej.synthetic_network(30, "meshed", seed=3)
    assert len(radial.line_ends) == 29 and len(meshed.line_ends) == 29 + 6
    assert radial.line_ends == ej.synthetic_network(30, "radial", seed=3).line_ends
    assert radial.line_ends != ej.synthetic_network(30, "radial", seed=4).line_ends
    assert len(radial.source_nodes) == 6 and radial.source_nodes[0] == "n0"
    for net in (radial, meshed):
        y, r = net.equilibrium()
        bal = np.asarray(net.node_balance(0.0, y))
        assert np.max(np.abs(bal[0])) < 1e-9 * float(np.max(np.abs(r)))
        np.testing.assert_allclose(net.vector_field(0.0, y)["v"], 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="kind must be 'radial' or 'meshed'"):
        ej.synthetic_network(10, "ring")
    with pytest.raises(ValueError, match="n must be an int >= 2"):
        ej.synthetic_network(1)


# -- sampled communication, trips and unplugging, droop, metrics -------------------


def test_sampled_communication_holds_the_draw_and_its_error_enters_the_energy_dynamics():
    """Under a zero-order hold of period T_c each source's controller sees its node's
    draw and rates as sampled at the period's start. At the sample instants they are the
    true ones, so the law's residual (the paper's estimation error absorbed into Q̇^m) is
    round-off there; inside a period it is not."""
    net = _ring_fblc()
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.1))
    T = 1e-3
    sol = ej.simulate(net, y0, 0.02, communication=ej.Sampled(T), saves_per_period=2)
    assert sol.result == dfx.RESULTS.successful
    assert sol.ts.shape == (41,) and np.all(np.isnan(np.asarray(sol.held.t0)))
    np.testing.assert_allclose(sol.ts[::2], np.arange(21) * T, atol=1e-15)
    res = np.abs(np.asarray(_over("law_residual", net, sol.ts, sol.ys, sol.held)))
    held = sol.held
    # at a sample instant (even index > 0 is a period's end; the next one holds it anew)
    for k in (2, 10, 30):
        y = _at(sol, k)
        true = net.draw_rates(sol.ts[k], y, net.source_inputs(sol.ts[k], y))
        nxt = jax.tree.map(lambda a: a[k + 1], held)  # what the next period holds
        np.testing.assert_allclose(nxt.r, true.r, rtol=1e-12)
        np.testing.assert_allclose(nxt.r_dot, true.r_dot, rtol=1e-9, atol=1e-6)
    assert res[0].max() < 1e-6 and res[1::2].max() > 1.0  # mid-period: the held draw is stale
    with pytest.raises(ValueError, match="leave ts=None"):
        ej.simulate(net, y0, 0.02, communication=ej.Sampled(T), ts=sol.ts)
    with pytest.raises(ValueError, match=r"Sampled.period \(communication period, s\)"):
        ej.Sampled(0.0)


def test_an_event_triggered_link_sends_at_a_trip_windows_edges():
    """`Sampled(T, on_events=True)`: besides every period, the link sends at each edge of
    a trip window and at its ramp's end, so that the neighbours of an unplug receive the
    changed draw then (droop reads it: the source's output current P/v); between samples
    the draw is held as before."""
    T, start, end = 1e-3, 0.0083, 0.0143
    net = ej.ring4(controller=ej.VoltageDroop(0.02)).unplug("n3", start, end)
    y0 = net.initial_state()
    sol = ej.simulate(net, y0, 0.02, communication=ej.Sampled(T, on_events=True))
    assert sol.describe(net) == "ok"
    # n3's two lines, four instants each; the other two lines' windows lie beyond the
    # horizon: empty intervals at its end
    assert sol.ts.shape == (1 + 20 + 16,) and np.all(np.diff(np.asarray(sol.ts)) >= 0)
    ts = np.asarray(sol.ts)
    for e in (start, start + 1e-3, end, end + 1e-3):
        k = int(np.flatnonzero(np.isclose(ts, e, rtol=0, atol=1e-15))[0])
        y = _at(sol, k)
        true = net.draw_rates(ts[k], y, net.source_inputs(ts[k], y))
        held = jax.tree.map(lambda a: a[k + 1], sol.held)  # what the next interval holds
        np.testing.assert_allclose(held.r, true.r, rtol=1e-12)
    np.testing.assert_allclose(ts[-8:], 0.02)
    with pytest.raises(TypeError, match="Sampled.on_events must be a bool"):
        ej.Sampled(T, on_events=1)


def test_fed_the_draws_rates_fblc_loses_a_synthetic_network_that_it_holds_without_them():
    # A 10-node radial network, FBLC at its two sources, 0.05 V below the steady state:
    # with the draw's rates fed forward (ideal communication) the run diverges within
    # 10 ms; with the draw alone (Ideal(rates=False)) the source nodes stay within their
    # initial 0.05 V. What the controllers then leave out is the law residual.
    net = ej.synthetic_network(10, "radial", seed=0,
                               controller=ej.FeedbackLinearization(10.0, 10.0))
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[:, 1].add(-0.05))
    ts = jnp.linspace(0.0, 0.02, 5)
    src = [net.nodes.index(n) for n in net.source_nodes]
    full = ej.simulate(net, y0, 0.02, ts=ts, max_steps=2000)
    assert full.describe(net) != "ok"
    power = ej.simulate(net, y0, 0.02, ts=ts, communication=ej.Ideal(rates=False))
    assert power.describe(net) == "ok"
    err = np.abs(np.asarray(jax.vmap(net.voltages)(power.ys))[:, src] - 80.0)
    assert err.max() <= 0.05 + 1e-9 and err[-1].max() < 0.03
    y = jax.tree.map(lambda a: a[2], power.ys)
    assert float(jnp.max(jnp.abs(net.law_residual(0.01, y, rates=False)))) > 1e-2
    np.testing.assert_allclose(net.law_residual(0.01, y), 0.0, atol=1e-9)
    # without the rates the designed modes are gone: the slowest settles over minutes
    slow = ej.network_modes(net, rates=False)
    assert slow.stable and -0.01 < slow.slowest.real < 0
    with pytest.raises(TypeError, match="Ideal.rates must be a bool"):
        ej.Ideal(rates=1)
    # The draw through a second-order low-pass (1e4 rad/s), its rates the filter's: the
    # network holds, the source nodes within 5 % of the initial 0.05 V.
    filt = net.with_draw_filter(ej.DrawFilter(1e4))
    yf = filt.initial_state()
    np.testing.assert_allclose(yf["f"], np.stack([np.asarray(net.draws(0.0, yf)),
                                                  np.zeros(2)], axis=1), rtol=1e-12)
    low = ej.simulate(filt, dict(yf, x=yf["x"].at[:, 1].add(-0.05)), 0.02, ts=ts)
    assert low.describe(filt) == "ok"
    err = np.abs(np.asarray(jax.vmap(filt.voltages)(low.ys))[:, src] - 80.0)
    assert err.max() <= 0.05 * 1.05


def test_a_draw_filter_trades_the_laws_exactness_for_its_lag():
    """ring4, FBLC, a 300 W step at n3 (rate 20/s). With the raw draw and rates the law
    is exact and the node voltages move by microvolts; through a 1e4 rad/s filter the
    law sees the draw a lag late and the voltages move by tens of millivolts, settling
    back; through a 2 rad/s filter the lag loses the step and a node collapses. The
    filter's state integrates its own equations on the draw."""
    net, raw = _ring_fblc_from(0.0)
    refs = np.asarray(net.reference_voltages())
    dev_raw = np.max(np.abs(np.asarray(jax.vmap(net.voltages)(raw.ys)) - refs), axis=1)
    assert dev_raw.max() < 1e-4
    fast = net.with_draw_filter(ej.DrawFilter(1e4))
    sol = ej.simulate(fast, fast.initial_state(), 3.0, ts=raw.ts)
    assert sol.describe(fast) == "ok"
    dev = np.max(np.abs(np.asarray(jax.vmap(fast.voltages)(sol.ys)) - refs), axis=1)
    assert 1e-2 < dev.max() < 0.1 and dev[-1] < 0.3 * dev.max()
    slow = net.with_draw_filter(ej.DrawFilter(2.0))
    assert ej.simulate(slow, slow.initial_state(), 3.0, ts=raw.ts).describe(slow) != "ok"
    y = jax.tree.map(lambda a: a[10], sol.ys)
    rates, r, w = fast.vector_field(1.0, y)["f"], fast.draws(1.0, y), 1e4
    np.testing.assert_allclose(rates[:, 0], w * y["f"][:, 1], rtol=1e-12)
    np.testing.assert_allclose(rates[:, 1], w * (r - y["f"][:, 0]) - 2 * w * y["f"][:, 1],
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("make, error, match", [
    (lambda: ej.DrawFilter(0.0), ValueError, r"DrawFilter.omega \(filter bandwidth\)"),
    (lambda: ej.DrawFilter(float("nan")), ValueError, "DrawFilter.omega"),
    (lambda: ej.DrawFilter(1e3, zeta=-1.0), ValueError, r"DrawFilter.zeta \(damping ratio\)"),
    (lambda: ej.ring4().with_draw_filter(ej.DrawFilter(1e3)), ej.NetworkError,
     "no controllers"),
    (lambda: _ring_fblc().with_draw_filter(1e3), TypeError, "energyjax.DrawFilter or None"),
    (lambda: _ring_fblc().with_draw_filter(ej.DrawFilter(jnp.ones(3))), ValueError,
     r"a scalar or one per source \(4\)"),
])
def test_a_draw_filter_that_cannot_be_is_refused(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_an_unplugged_node_runs_islanded_and_is_replugged(ring):
    """`unplug` multiplies the resistance of every line at a node by 1e4 from t_start to
    t_end: meanwhile the node's lines carry almost nothing and its source serves its own
    load alone; the replug restores the lines; a trip with a bad window is refused."""
    net, _ = ring
    cut = net.unplug("n2", 0.02, 0.04)
    at_n2 = [k for k, ends in enumerate(cut.line_ends) if "n2" in ends]
    np.testing.assert_allclose(cut.line_resistance(0.03)[np.asarray(at_n2)], 0.2 * 1e4)
    np.testing.assert_allclose(cut.line_resistance(0.05), net.line_R)
    sol = ej.simulate(cut, net.initial_state(), 0.06, ts=jnp.linspace(0.0, 0.06, 61))
    assert sol.result == dfx.RESULTS.successful
    i = np.abs(np.asarray(sol.ys["i"]))
    assert i[25:40, at_n2].max() < 0.01 and i[5:19, at_n2].max() > 1.0
    r = np.asarray(jax.vmap(cut.draws)(sol.ts, sol.ys))
    np.testing.assert_allclose(r[25:40, 1], 1000.0, rtol=1e-3)  # its own 1 kW load
    assert i[50:, at_n2].max() > 1.0  # replugged
    bal = np.asarray(_over("node_balance", cut, sol.ts, sol.ys))
    assert np.max(np.abs(bal[:, 0])) < 1e-8
    tripped = net.with_trip("n1", "n2", 0.01)
    assert float(tripped.line_resistance(1.0)[0]) == pytest.approx(20.0)
    with pytest.raises(ej.NetworkError, match="needs 0 <= t_start < t_end"):
        net.unplug("n2", 0.04, 0.02)
    with pytest.raises(ej.NetworkError, match="unknown node 'zz'"):
        net.unplug("zz", 0.0)
    with pytest.raises(ej.NetworkError, match="no line between 'n1' and 'n3'"):
        net.with_trip("n1", "n3", 0.0)
    with pytest.raises(ej.NetworkError, match="trip of line n1-n3: no such line"):
        ej.Network(("n1", "n3"), {"n1": SRC, "n3": SRC}, {}, [], trips=[ej.Trip("n1", "n3", 0.1)])


def _max_real_mode(net):
    from jax.flatten_util import ravel_pytree

    y = net.initial_state()
    z0, unravel = ravel_pytree({k: y[k] for k in ("x", "i")})

    def f(z):
        out = net.vector_field(0.0, dict(y, **unravel(z)))
        return ravel_pytree({k: out[k] for k in ("x", "i")})[0]

    return float(np.max(np.linalg.eigvals(np.asarray(jax.jit(jax.jacfwd(f))(z0))).real))


def test_voltage_droop_needs_a_tight_inner_voltage_loop():
    """V–I droop (v* = y_ref − R_d i_o) over the paper's proportional law (K_v = 0.5)
    adds a real unstable mode on ring4; with the default inner law (K_v = 5) it is
    stable. The droop's reference is the inner law's, lowered by R_d i_o."""
    assert _max_real_mode(ej.ring4(controller=ej.VoltageDroop(0.1, ej.Proportional()))) > 1.0
    assert _max_real_mode(ej.ring4(controller=ej.VoltageDroop(0.1))) < -1.0
    assert _max_real_mode(ej.ring4(controller=ej.VoltageDroop(0.0, ej.Proportional()))) < 0.0
    plant, x = ej.InverterRLC(), jnp.array([12.0, 79.0])
    loop = ej.ClosedLoop(plant, ej.ConstantLoad(790.0), ej.VoltageDroop(0.2), ej.ConstantLoad(0.0),
                         jnp.asarray(80.0))
    lowered = ej.ClosedLoop(plant, ej.ConstantLoad(790.0), ej.Proportional(5.0, 5.0),
                            ej.ConstantLoad(0.0), jnp.asarray(80.0 - 0.2 * 10.0))
    np.testing.assert_allclose(loop.applied_input(0.0, x, jnp.zeros(0))[0],
                               lowered.applied_input(0.0, x, jnp.zeros(0))[0], rtol=1e-14)
    with pytest.raises(TypeError, match="VoltageDroop.inner must be a conventional"):
        ej.VoltageDroop(0.1, ej.FeedbackLinearization())
    with pytest.raises(ValueError, match="VoltageDroop.R_d"):
        ej.VoltageDroop(-0.1)


def test_network_metrics_per_node_and_for_the_network(ring):
    net, sol = ring
    m = ej.network_metrics(net, sol, band=0.05)
    v = np.asarray(jax.vmap(net.voltages)(sol.ys))
    refs = np.array([80.0, 79.6, 80.4, 80.0])
    peak = np.abs(v - refs).max(0)
    assert [row["node"] for row in m["nodes"]] == list(net.nodes)
    np.testing.assert_allclose([row["peak_error"] for row in m["nodes"]], peak, rtol=1e-12)
    assert m["network"]["worst_node"] == net.nodes[int(np.argmax(peak))]
    assert m["network"]["result"] == "ok"
    shares = np.array([row["current_share"] for row in m["nodes"]])
    np.testing.assert_allclose(shares.mean(), 1.0, rtol=1e-12)
    np.testing.assert_allclose(m["network"]["sharing_spread"], shares.max() - shares.min())
    assert "effort" not in m["nodes"][0]  # constant commands: no controller integrals


def test_network_modes_read_stability_and_transient_amplification_off_the_model():
    """ring4 under FBLC: stable, the designed modes among its eigenvalues, and far from
    normal, so that a voltage disturbance grows thousands of times before it decays; the
    nonlinear run from a 1 µV disturbance in the worst direction reaches the predicted
    peak at the predicted time. With 0.05 Ω lines the map back's mode at n2 grows."""
    net = ej.ring4(controller=ej.FeedbackLinearization(K1, K2))
    m = ej.network_modes(net)
    assert m.stable and m.slowest == pytest.approx(np.roots([1.0, K2, K1]).real.max())
    assert m.transient_peak > 1e3 and m.eigenvector_condition > 1e4
    y0 = net.initial_state()
    eps = 1e-6
    y = dict(y0, x=y0["x"].at[:, 1].add(eps * jnp.asarray(m.worst_disturbance)))
    sol = ej.simulate(net, y, 2 * m.peak_time, ts=jnp.array([0.0, m.peak_time]))
    dev = np.linalg.norm(np.asarray(net.voltages(jax.tree.map(lambda a: a[1], sol.ys))
                                    - net.voltages(y0)))
    np.testing.assert_allclose(dev, m.transient_peak * eps, rtol=0.02)
    weak = ej.network_modes(ej.ring4(controller=ej.FeedbackLinearization(K1, K2), R=0.05))
    assert not weak.stable and weak.slowest_node == "n2" and weak.slowest.real > 1e3
    assert weak.transient_peak == np.inf
    # the remedies there: n2 absorbs power, its handover's fallback steers and its integral
    # holds: a state the loop neither moves nor reads, named and left out (not a mode 0)
    held = ej.network_modes(ej.ring4(
        controller=ej.IntegralAction(ej.FeedbackLinearization(K1, K2), 10.0), R=0.05)
        .with_draw_filter(ej.DrawFilter(1e4))
        .with_handover(ej.Handover(ej.Proportional(), 0.5)))
    assert held.held_states == (("c", 1, 1),) and ("c", 1, 1) not in held.state_names
    assert held.stable and len(held.eigenvalues) == len(held.state_names)
    assert -1 < held.slowest.real < -0.1 and np.isfinite(held.transient_peak)
