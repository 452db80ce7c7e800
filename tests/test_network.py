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
    assert np.all(np.abs(np.asarray(y["i"])) > 0.05)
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
