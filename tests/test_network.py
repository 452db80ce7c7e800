"""DC networks: Kirchhoff and Tellegen at every node along simulated trajectories, the
energy balance of the whole network, the cases (ring4, the Baran-Wu feeder through
pandapower) and the refusal of networks that cannot be built."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import energyjax as ej


def _solve(net, t1):
    y0 = net.initial_state()
    sol = ej.simulate_network(net, y0, t1, ts=jnp.linspace(0.0, t1, 41))
    assert sol.result == dfx.RESULTS.successful, sol.result
    return sol


@pytest.fixture(scope="module")
def ring():
    net = ej.ring4()
    return net, _solve(net, 0.3)


def _at(sol, k):
    return jax.tree.map(lambda a: a[k], sol.ys)


def test_ring4_port_powers_and_their_rates_sum_to_zero_at_every_node(ring):
    """At every saved point and node, the powers into every port at the node (source,
    lines, load), their reactive-power rates Q̇ = e ḟ − f ė and tangent powers, each from
    its component's own effort and flow by jvp along the network's dynamics, sum to zero:
    the paper's interconnection condition ż_i^r = −Σ_j ż_j^r."""
    net, sol = ring
    bal = np.asarray(jax.vmap(net.node_balance)(sol.ts, sol.ys))  # (time, 3, nodes)
    pp = jax.vmap(net.port_powers)(sol.ts, sol.ys)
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
    bal = np.asarray(jax.vmap(net.node_balance)(sol.ts, sol.ys))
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
    sol = ej.simulate_network(net, y0, t1, ts=jnp.linspace(0.0, t1, 31))
    assert sol.result == dfx.RESULTS.successful
    return net, sol


def _energy_errors_follow_the_closed_form(net, sol):
    import scipy.linalg

    q = jax.vmap(net.control_quantities)(sol.ts, sol.ys)
    e, de = np.asarray(q.E - q.E_ref), np.asarray(q.p - q.p_ref)
    A = np.array([[0.0, 1.0], [-K1, -K2]])
    for k in range(4):
        assert abs(e[0, k]) > 0.01  # started off the reference
        expect = np.stack([scipy.linalg.expm(A * t) @ np.array([e[0, k], de[0, k]])
                           for t in np.asarray(sol.ts)])
        # e is a difference of energies of about 22 J, integrated at rtol 1e-8
        np.testing.assert_allclose(e[:, k], expect[:, 0], atol=1e-7 * float(np.max(q.E)))
        np.testing.assert_allclose(de[:, k], expect[:, 1], atol=1e-5 * np.max(np.abs(de[:, k])))
    bal = np.asarray(jax.vmap(net.node_balance)(sol.ts, sol.ys))
    assert np.max(np.abs(bal[:, 0])) < 1e-9 * float(np.max(np.abs(jax.vmap(net.draws)(sol.ts, sol.ys))))


def test_fblc_at_every_source_gives_each_node_the_designed_linear_energy_error():
    """With ideal communication (each source's controller receives its node's draw and
    its rates, what its neighbours' port powers sum to) every node's energy error obeys
    ë = −K1 e − K2 ė: the closed form from e(0), ė(0), as in the single loop (to 1e-7 of
    the stored energy; at rtol 1e-8 they differ from it by about 5e-6 relative). Started
    0.1 V below the references, the nodes settle at them."""
    net, sol = _ring_fblc_from(-0.1)
    _energy_errors_follow_the_closed_form(net, sol)
    v = np.asarray(net.voltages(_at(sol, -1)))
    np.testing.assert_allclose(v, [80.0, 79.6, 80.4, 80.0], atol=0.02)


def test_the_energy_reference_from_the_node_draw_has_a_second_steady_state():
    """The energy law regulates E, not v. At a steady state i1 = r/v, and E = E_ref(r) =
    L1 (r/y)²/2 + C1 y²/2 holds at v = y and also at v* = |r| sqrt(L1/C1)/y. Started 0.5 V
    below the references, ring4 under FBLC goes there within a second: every energy error
    still follows the designed closed form, but n2 sits at v* ≈ 59 V and absorbs more than
    10 kW that circulates through 100 A line currents."""
    net, sol = _ring_fblc_from(-0.5)
    _energy_errors_follow_the_closed_form(net, sol)
    y = _at(sol, -1)
    v, r = np.asarray(net.voltages(y)), np.asarray(net.draws(sol.ts[-1], y))
    plant = ej.InverterRLC()
    v_star = abs(r[1]) * np.sqrt(float(plant.L) / float(plant.C)) / 79.6
    np.testing.assert_allclose(v[1], v_star, rtol=5e-3)  # still settling at 1.13/s
    assert v[1] < 60.0 and r[1] < -1e4 and np.max(np.abs(np.asarray(y["i"]))) > 100.0
    np.testing.assert_allclose(np.delete(v, 1), [80.0, 80.4, 80.0], atol=0.05)


def test_a_one_node_network_is_the_single_loop():
    """A source with its load at its own node and no lines: the network's closed loop is
    `simulate`'s, state and cost integrals."""
    load = ej.ConstantLoad(1000.0) + ej.SigmoidStep(300.0, 1.0, 5.0)
    src = ej.Source(ej.InverterRLC(), v_ref=80.0, controller=ej.FeedbackLinearization(K1, K2))
    net = ej.Network(("a",), {"a": src}, {}, [], {"a": load})
    y0 = net.initial_state()
    y0 = dict(y0, x=y0["x"].at[0, 1].set(79.0))
    ts = jnp.linspace(0.0, 3.0, 31)
    sol = ej.simulate_network(net, y0, 3.0, ts=ts)
    ref = ej.simulate(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2), y0["x"][0], 3.0,
                      y_ref=80.0, u0=y0["c"][0, 0], ts=ts, interactions=False)
    assert ej.status_name(ref.status) == "ok"
    np.testing.assert_allclose(sol.ys["x"][:, 0], ref.x, rtol=1e-7, atol=1e-7)
    names = ej.ClosedLoop(ej.InverterRLC(), load, ej.FeedbackLinearization(K1, K2),
                          ej.ConstantLoad(0.0), jnp.asarray(80.0)).quadrature_names
    for j, name in enumerate(names):
        np.testing.assert_allclose(sol.ys["q"][:, 0, j], ref.quadratures[name], rtol=1e-6,
                                   atol=1e-9)


def _jacobian_eigenvalues(net):
    from jax.flatten_util import ravel_pytree

    y = net.initial_state()
    z0, unravel = ravel_pytree({k: y[k] for k in ("x", "c", "i")})

    def f(z):
        out = net.vector_field(0.0, dict(y, **unravel(z)))
        return ravel_pytree({k: out[k] for k in ("x", "c", "i")})[0]

    return np.linalg.eigvals(np.asarray(jax.jacfwd(f)(z0))), y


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
