"""The loop broken at the plant's input: its modes, margins and delay (`ej.loop_gain`)."""

import math

import numpy as np
import pytest

import energyjax as ej

control = pytest.importorskip("control")

PLANT = ej.InverterRLC()
LOAD = ej.ConstantLoad(1000.0)
LAW = ej.FeedbackLinearization(9949.0, 3244.0)


@pytest.fixture(scope="module")
def continuous():
    return ej.loop_gain(PLANT, LOAD, LAW, y_ref=80.0)


def _matrices(lg):
    return (np.asarray(a) for a in (lg.A, lg.B, lg.C, lg.D))


def test_closing_the_loop_gives_back_the_closed_loops_modes(continuous):
    lin = ej.linearize(PLANT, LOAD, LAW, y_ref=80.0)
    np.testing.assert_allclose(np.sort_complex(continuous.closed_loop_poles()),
                               np.sort_complex(np.asarray(lin.eigenvalues)), rtol=1e-8)
    assert float(np.max(np.abs(continuous.xdot_op))) < 1e-9  # an equilibrium
    assert continuous.state_names == ("i1", "v1", "c0")
    plant = continuous.plant_statespace()
    np.testing.assert_allclose(np.sort_complex(plant.poles()),
                               np.sort_complex(np.linalg.eigvals(np.asarray(continuous.A_p))))


def test_the_gain_and_delay_margins_are_where_the_loop_goes_unstable(continuous):
    """The energy law's loop gain is near -1 at DC: its gain margin is a real mode
    through the origin, 1.05 at these gains; a delay of the delay margin puts a pair on
    the imaginary axis."""
    m = continuous.margins()
    A, B, C, D = _matrices(continuous)
    g = m["gain_margin"]
    assert m["gain_margin_frequency"] == 0.0 and m["dc_loop_gain"] == pytest.approx(-1 / g)
    assert 1.0 < g < 1.1
    assert np.max(np.linalg.eigvals(A + 0.999 * g * B @ C).real) < 0
    assert np.max(np.linalg.eigvals(A + 1.001 * g * B @ C).real) > 0
    G = control.ss(A, B, C, D)
    for factor, stable in ((0.9, True), (1.1, False)):
        num, den = control.pade(factor * m["delay_margin"], 8)
        L = -control.series(control.tf2ss(control.tf(num, den)), G)
        assert (np.max(control.feedback(L, 1).poles().real) < 0) == stable
    assert m["stability_margin"] == pytest.approx(abs(1 + m["dc_loop_gain"]))


def test_the_digital_delay_takes_its_phase_at_the_crossover(continuous):
    """T = t_d + Ts/2 = 150 µs: the upper crossover's phase margin falls by ωc T."""
    digital = ej.loop_gain(PLANT, LOAD, LAW, y_ref=80.0, digital=ej.Digital(1e-4))
    assert float(digital.delay) == pytest.approx(1.5e-4)
    before, after = continuous.margins(), digital.margins()
    wc = before["gain_crossovers"][-1]
    assert after["gain_crossovers"][-1] == pytest.approx(wc, rel=1e-6)
    lost = before["phase_margins"][-1] - after["phase_margins"][-1]
    assert lost == pytest.approx(math.degrees(wc * 1.5e-4), abs=0.1)
    filtered = ej.loop_gain(PLANT, LOAD, LAW, y_ref=80.0,
                            digital=ej.Digital(1e-4, sensor_bandwidth=2 * math.pi * 2000))
    assert filtered.state_names[-2:] == ("s_i1", "s_v1")
    assert filtered.margins()["phase_margins"][-1] < after["phase_margins"][-1]


def test_bad_input_is_refused():
    with pytest.raises(TypeError, match="loop_gain: digital must be energyjax.Digital"):
        ej.loop_gain(PLANT, LOAD, LAW, y_ref=80.0, digital=1e-4)
    with pytest.raises(ValueError, match="y_ref must be finite"):
        ej.loop_gain(PLANT, LOAD, LAW, y_ref=float("nan"))
    with pytest.raises(ValueError, match="x must have shape"):
        ej.loop_gain(PLANT, LOAD, LAW, np.zeros(3), y_ref=80.0)
