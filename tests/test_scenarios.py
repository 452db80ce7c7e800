"""The disturbed runs shared by the network Monte Carlo, its benchmarks and the network
tuner (`energyjax.network_scenarios`), and the tuner's extra parameters (integral
action, the draw filter's bandwidth) and its `evaluate`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shared_networks import central_differences, two_node

import energyjax as ej
import energyjax.tuning as tn


def test_scenarios_are_seeded_and_keep_the_monte_carlo_draws():
    """The draws in the order `energyjax network --samples` made them before the
    scenarios existed (a literal copy of that code), so its committed runs reproduce."""
    net = ej.ring4()
    sc = ej.network_scenarios(net, 12, seed=3, horizon=0.5, offset=0.5)
    rng = np.random.default_rng(3)
    nominal = np.asarray(net.load_powers(0.0))
    np.testing.assert_array_equal(sc.amplitude, rng.uniform(-0.3, 0.3, (12, 4)) * nominal)
    np.testing.assert_array_equal(sc.t_step, rng.uniform(0.05, 0.25, (12, 4)))
    np.testing.assert_array_equal(sc.spread, rng.uniform(0.9, 1.1, (12, 3, 4)))
    np.testing.assert_array_equal(sc.kind, rng.integers(0, 3, 12))
    np.testing.assert_array_equal(sc.line, rng.integers(0, 4, 12))
    np.testing.assert_array_equal(sc.node, rng.choice(np.asarray(net.source_index), 12))
    t_event = rng.uniform(0.1, 0.2, 12)
    np.testing.assert_array_equal(sc.t_event, t_event)
    np.testing.assert_allclose(sc.t_clear, t_event + 0.15)
    assert np.all(np.abs(sc.offset) <= 0.5) and np.std(sc.offset) > 0.1
    assert np.all(ej.network_scenarios(net, 12, seed=3, events=False).kind == 0)
    assert len(sc) == 12 and len(sc[2:5]) == 3


def test_a_scenario_sets_its_event_and_its_start():
    net = ej.ring4()
    sc = ej.network_scenarios(net, 9, seed=0, horizon=1.0, offset=0.5)
    trip = int(np.flatnonzero(np.asarray(sc.kind) == 1)[0])
    cut = int(np.flatnonzero(np.asarray(sc.kind) == 2)[0])
    n = sc[trip].network(net)
    line = int(sc.line[trip])
    assert float(n.trip_start[line]) == float(sc.t_event[trip])
    assert float(n.trip_factor[line]) == 100.0 and np.isinf(float(n.trip_end[line]))
    assert np.all(np.isinf(np.delete(np.asarray(n.trip_start), line)))
    n = sc[cut].network(net)
    at = np.asarray(net.incidence)[int(sc.node[cut])]
    np.testing.assert_array_equal(np.asarray(n.trip_factor) == 1e4, at)
    assert sc.describe(net, trip).startswith("trip ")
    assert sc.describe(net, cut).startswith(f"unplug {net.nodes[int(sc.node[cut])]} ")
    # the start: each source's voltage moved by its offset, nothing else
    base = net.initial_state()
    y0 = sc[0].initial_state(net, base)
    np.testing.assert_allclose(net.voltages(y0) - net.voltages(base), sc.offset[0],
                               rtol=0, atol=1e-12)
    # the plant spread on R, L, C
    np.testing.assert_allclose(sc[0].network(net).sources.plant.L,
                               net.sources.plant.L * sc.spread[0, 1])


def test_an_unplug_that_islands_a_load_is_named():
    net = ej.synthetic_network(10, seed=0)
    sc = ej.network_scenarios(net, 30, seed=0)
    islands = sc.islanded(net)
    assert all(isl == () for isl, k in zip(islands, np.asarray(sc.kind)) if k == 0)
    # a radial network: an unplugged source node cuts off every bus behind it that has no
    # other source (its own load keeps its source)
    hit = [i for i, isl in enumerate(islands) if isl and int(sc.kind[i]) == 2]
    assert hit, "a radial network's unplugs island some loads"
    for i in hit:
        assert net.nodes[int(sc.node[i])] not in islands[i]
        assert set(islands[i]) <= set(net.bus_nodes)
    assert all(isl == () for isl in ej.network_scenarios(ej.ring4(), 30).islanded(ej.ring4()))


def test_bad_scenario_input_is_refused():
    net = ej.ring4()
    for kw, match in ((dict(n=0), "n must be >= 1"), (dict(horizon=-1.0), "horizon"),
                      (dict(offset=float("nan")), "offset"), (dict(spread=1.5), "spread")):
        n = kw.pop("n", 4)
        with pytest.raises(ValueError, match=match):
            ej.network_scenarios(net, n, **kw)
    with pytest.raises(TypeError, match="needs an energyjax Network"):
        ej.network_scenarios(ej.InverterRLC(), 4)


def test_the_tuner_takes_integral_action_and_the_filter_bandwidth():
    law = ej.IntegralAction(ej.FeedbackLinearization(10.0, 10.0), 5.0)
    net = ej.ring4(controller=law).with_draw_filter(ej.DrawFilter(1e4))
    per = tn.NetworkTuningProblem(net, tune_filter=True)
    assert per.fields == ("K1", "K2", "KI", "omega")
    assert per.gain_names[:5] == ("n1.K1", "n1.K2", "n1.KI", "n1.omega", "n2.K1")
    np.testing.assert_allclose(per.gain_map.lower[:4], [1e-2, 1e-2, 1e-3, 1e2])
    g = jnp.arange(1.0, 17.0)
    moved = per.network_with(g)
    np.testing.assert_array_equal(moved.sources.controller.law.K2, [2.0, 6.0, 10.0, 14.0])
    np.testing.assert_array_equal(moved.sources.controller.KI, [3.0, 7.0, 11.0, 15.0])
    np.testing.assert_array_equal(moved.draw_filter.omega, [4.0, 8.0, 12.0, 16.0])
    np.testing.assert_array_equal(per.gains(moved), g)
    shared = tn.NetworkTuningProblem(net, shared=True, tune_filter=True)
    assert shared.gain_names == ("K1", "K2", "KI", "omega")
    np.testing.assert_array_equal(shared.gains(), [10.0, 10.0, 5.0, 1e4])
    assert tn.NetworkTuningProblem(net, shared=True).gain_names == ("K1", "K2", "KI")
    with pytest.raises(ValueError, match="give the network one"):
        tn.NetworkTuningProblem(ej.ring4(controller=law), tune_filter=True)
    with pytest.raises(ValueError, match="bounds of omega"):
        tn.NetworkTuningProblem(net, tune_filter=True, filter_bounds=(1e4, 1e2))
    with pytest.raises(TypeError, match="IntegralAction around one"):
        tn.NetworkTuningProblem(ej.ring4(controller=ej.VoltageDroop(0.1)))


def test_network_tuning_gradient_in_KI_the_bandwidth_and_the_handover_matches_differences(tmp_path):
    """Integral action, the filter and a handover (3 A wide, so that its fallback has a
    share at the source's 12 A) at the one source of a two-node network, started 0.5 V off
    on two scenarios: forward mode through the solver in K1, K2, K_I, omega and the
    handover's width against central differences of the same compiled cost; `evaluate`
    gives the batch's per-sample costs, and costs droop on the same samples."""
    import diffrax as dfx

    law = ej.IntegralAction(ej.FeedbackLinearization(10.0, 10.0), 5.0)
    net = two_node(law).with_draw_filter(ej.DrawFilter(2e3)).with_handover(
        ej.Handover(ej.Proportional(), 3.0))
    prob = tn.NetworkTuningProblem(net, horizon=0.01, chunk_size=2, rtol=1e-10, atol=1e-10,
                                   shared=True, tune_filter=True, tune_handover=True,
                                   gradient="forward", solver=dfx.Tsit5())
    assert prob.gain_names == ("K1", "K2", "KI", "omega", "width")
    assert float(prob.network_with(prob.gains()).handover.width) == 3.0
    with pytest.raises(ValueError, match="one width for every source"):
        tn.NetworkTuningProblem(net, tune_handover=True)
    with pytest.raises(ValueError, match="give the network one"):
        tn.NetworkTuningProblem(two_node(law), shared=True, tune_handover=True)
    sc = ej.network_scenarios(net, 2, seed=0, horizon=0.01, offset=0.5, events=False)
    theta = prob.gain_map.to_theta(prob.gains())
    bg = tn.batch_value_and_grad(prob, theta, sc)
    assert int(bg.n_failed) == 0 and float(bg.cost) > 0
    fd = central_differences(prob, theta, sc, h=1e-2)
    np.testing.assert_allclose(np.asarray(bg.grad), fd, rtol=1e-3,
                               atol=1e-4 * float(np.max(np.abs(fd))))
    assert np.all(np.abs(np.asarray(bg.grad)) > 0)
    # with a store (each chunk kept as it finishes) the same costs; a second call loads
    # them (a resumed evaluation), and another network's evaluation is refused the folder
    store, seen = tmp_path / "ev", []
    ev = prob.evaluate(sc, store=store)
    np.testing.assert_allclose(ev["cost"], bg.costs, rtol=1e-9)
    assert np.all(ev["status"] == ej.Status.OK) and np.all(ev["final"] >= 0)
    again = prob.evaluate(sc, store=store, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(2, 2)]  # samples done, of
    for k in ev:
        np.testing.assert_array_equal(again[k], ev[k])
    droop = prob.evaluate(sc, two_node(ej.VoltageDroop(0.05)))  # without a store
    assert np.all(np.isfinite(droop["cost"])) and not np.allclose(droop["cost"], ev["cost"])
    with pytest.raises(ValueError, match="fingerprint"):
        prob.evaluate(sc, two_node(ej.VoltageDroop(0.05)), store=store)
    with pytest.raises(ValueError, match="nodes"):
        prob.evaluate(sc, ej.ring4(controller=ej.VoltageDroop(0.05)))
    with pytest.raises(TypeError, match="solver must be a diffrax solver"):  # passed on
        prob.evaluate(sc, solver="tsit5")
    # a risk measure combines the same per-sample costs: CVaR(0.5) of two is the worse
    worst = eqx.tree_at(lambda p: p.risk, prob, tn.CVaR(0.5))
    assert float(tn.batch_cost(worst, theta, sc).cost) == pytest.approx(
        float(np.max(bg.costs)), rel=1e-9)
    with pytest.raises(TypeError, match="risk must be"):
        tn.NetworkTuningProblem(net, risk="cvar")
    jax.clear_caches()


def test_the_gains_tuned_as_the_error_dynamics_rates():
    """poles=True: p1, p2 with K1 = p1 p2 and K2 = p1 + p2, so a lower bound on the rates
    bounds the designed mode's; design_rates reads the slow one of any FBLC network."""
    law = ej.IntegralAction(ej.FeedbackLinearization(114.0, 3033.0), 700.0)
    net = two_node(law)
    plain = tn.NetworkTuningProblem(net)
    # the tuned ring's gains: the slow root of s^2 + K2 s + K1 is about K1/K2
    np.testing.assert_allclose(plain.design_rates(), [114.0 / 3033.0], rtol=2e-5)
    # a complex pair: its real part
    pair = two_node(ej.FeedbackLinearization(100.0, 1.0))
    np.testing.assert_allclose(plain.design_rates(pair), [0.5])
    prob = tn.NetworkTuningProblem(net, shared=True, poles=True, pole_bounds=(0.01, 1e4))
    assert prob.gain_names == ("p1", "p2", "KI")
    p = np.asarray(prob.gains())
    np.testing.assert_allclose([p[0] * p[1], p[0] + p[1], p[2]], [114.0, 3033.0, 700.0],
                               rtol=1e-12)
    assert p[0] == pytest.approx(float(plain.design_rates()[0]), rel=1e-12) and p[0] < p[1]
    moved = prob.network_with(jnp.array([2.0, 5.0, 3.0]))
    assert (float(moved.sources.controller.law.K1[0]), float(moved.sources.controller.law.K2[0])
            ) == (10.0, 7.0)
    np.testing.assert_allclose(prob.gains(moved), [2.0, 5.0, 3.0], rtol=1e-12)
    # the rates' bounds are checked as every other kind's, by name
    with pytest.raises(ValueError, match="bounds of p1"):
        tn.NetworkTuningProblem(net, poles=True, pole_bounds=(5.0, 1.0))
    with pytest.raises(ValueError, match="complex pair"):
        tn.NetworkTuningProblem(pair, poles=True).gains()
    with pytest.raises(ValueError, match="FBLC's designed error dynamics"):
        tn.NetworkTuningProblem(two_node(ej.SlidingMode(500.0, 1.0, ej.TanhSwitch(100.0))),
                                poles=True)
