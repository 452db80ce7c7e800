"""The benchmark's hand-written closed loop (what SciPy and CasADi integrate) is
the same system as energyjax's RLC + FBLC loop."""

import importlib.util
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import energyjax as ej


def _load(path):
    """The module of a script, by its path (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


sc = _load(Path(__file__).resolve().parent.parent / "benchmarks" / "scenario.py")


def test_hand_written_rates_match_the_library():
    rng = np.random.default_rng(3)
    profs = sc.profiles(5, seed=1)
    for prof in profs:
        loop = ej.ClosedLoop(ej.InverterRLC(sc.R, sc.L, sc.C), sc.load(jnp.asarray(prof)),
                             ej.FeedbackLinearization(sc.K1, sc.K2), ej.ConstantLoad(0.0),
                             jnp.asarray(sc.V_REF))
        for _ in range(3):
            t = rng.uniform(0, sc.T1)
            i, v, u = prof[0] / 79.0 * rng.uniform(0.8, 1.2), rng.uniform(70, 90), rng.uniform(70, 90)
            y = {"x": jnp.array([i, v]), "c": jnp.array([u]), "q": jnp.zeros(5)}
            out = loop.vector_field(t, y, None)
            (di, dv, du), q = sc.closed_loop(t, (i, v, u), prof, (sc.K1, sc.K2), np)
            np.testing.assert_allclose(out["x"], [di, dv], rtol=1e-10)
            np.testing.assert_allclose(out["c"], [du], rtol=1e-9, atol=1e-6)
            np.testing.assert_allclose(out["q"][0], q, rtol=1e-12)


def test_profiles_are_seeded_and_nested():
    np.testing.assert_array_equal(sc.profiles(10, seed=4)[:3], sc.profiles(3, seed=4))
    p = sc.profiles(1000)
    assert p[:, 0].min() >= 700 and p[:, 0].max() <= 1300
    assert p[:, 3].min() >= 1 and p[:, 4].max() <= 8
