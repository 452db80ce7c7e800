r"""Seeded samplers of load-profile families and initial states.

Every profile of every family has one structure,
$P(t) = P_0 + \sum_i \text{step}_i + \sum_j \text{ramp}_j + \sum_k \text{sinusoid}_k$
(`ConstantLoad + SigmoidStep... + Ramp... + Sinusoid...`), with the counts fixed by
the family, so a batch is one PyTree with a leading axis on every leaf and one
compiled solve serves all of it. A family is a frozen description; `sample_profiles`
draws from it with NumPy's `default_rng(seed)`.
"""

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import energyjax as ej

Range = tuple[float, float]


def _check_range(name, r):
    if len(r) != 2 or not (np.isfinite(r[0]) and np.isfinite(r[1])) or r[0] > r[1]:
        raise ValueError(f"LoadFamily.{name} must be a finite (low, high) with low <= high, got {r!r}")


@dataclasses.dataclass(frozen=True)
class LoadFamily:
    """A family of load profiles: every range is `(low, high)`, sampled uniformly.

    - `base` [W]: $P_0$.
    - `n_steps` sigmoid steps of `step_amplitude` [W] at `step_time` [s], `step_rate` [1/s].
    - `n_ramps` ramps of `ramp_amplitude` [W] from `ramp_start` [s] over `ramp_duration` [s].
    - `n_sines` sinusoids of `sine_amplitude` [W] at `sine_frequency` [Hz], random phase.

    Named families: `constant`, `steps`, `ramps`, `sinusoids`, `sums`, `band_limited`.
    """

    base: Range = (800.0, 1200.0)
    n_steps: int = 0
    step_amplitude: Range = (-400.0, 400.0)
    step_time: Range = (1.0, 4.0)
    step_rate: Range = (3.0, 10.0)
    n_ramps: int = 0
    ramp_amplitude: Range = (-300.0, 300.0)
    ramp_start: Range = (1.0, 5.0)
    ramp_duration: Range = (0.5, 3.0)
    n_sines: int = 0
    sine_amplitude: Range = (0.0, 150.0)
    sine_frequency: Range = (0.1, 0.5)

    def __post_init__(self):
        for name in ("n_steps", "n_ramps", "n_sines"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"LoadFamily.{name} must be an int >= 0, got {v!r}")
        for f in dataclasses.fields(self):
            if f.name.startswith("n_"):
                continue
            _check_range(f.name, getattr(self, f.name))
        for name in ("step_rate", "ramp_duration"):
            if getattr(self, name)[0] <= 0:
                raise ValueError(f"LoadFamily.{name} must be > 0, got {getattr(self, name)!r}")

    @classmethod
    def constant(cls, base=(500.0, 1500.0)):
        return cls(base=base)

    @classmethod
    def steps(cls, n=2, **kw):
        return cls(n_steps=n, **kw)

    @classmethod
    def ramps(cls, n=1, **kw):
        return cls(n_ramps=n, **kw)

    @classmethod
    def sinusoids(cls, n=1, **kw):
        return cls(n_sines=n, **kw)

    @classmethod
    def sums(cls, n_steps=2, n_ramps=1, n_sines=1, **kw):
        return cls(n_steps=n_steps, n_ramps=n_ramps, n_sines=n_sines, **kw)

    @classmethod
    def band_limited(cls, n=6, f_max=0.5, amplitude=(0.0, 50.0), **kw):
        r"""A random multisine: `n` sinusoids with frequencies in
        $[f_{max}/10, f_{max}]$ [Hz], amplitudes in `amplitude` [W] and random phases.
        Band-limited, so $|\dot P| \le 2\pi f_{max} \sum_k A_k$ and
        $|\ddot P| \le (2\pi f_{max})^2 \sum_k A_k$ (tested): smooth enough for
        the energy laws, which use $\dot P$ and $\ddot P$."""
        if not f_max > 0:
            raise ValueError(f"LoadFamily.band_limited: f_max must be > 0 [Hz], got {f_max!r}")
        return cls(n_sines=n, sine_amplitude=amplitude, sine_frequency=(f_max / 10, f_max), **kw)


@dataclasses.dataclass(frozen=True)
class InitialStates:
    """How initial states are drawn.

    - `output`: range of $y(0)$ (e.g. 78–80 V).
    - `consistent=True`: $x(0)$ is the plant's equilibrium at $y(0)$ under $P(0)$
      (`plant.equilibrium`) and $u(0)$ its steady input. `False`: every other state
      and $u(0)$ are then scaled by independent factors $1 + U(-s, s)$, `s = spread`.
    """

    output: Range
    consistent: bool = True
    spread: float = 0.05

    def __post_init__(self):
        _check_range("InitialStates.output", self.output)
        if not 0 <= self.spread < 1:
            raise ValueError(f"InitialStates.spread must be in [0, 1), got {self.spread!r}")


class Profiles(eqx.Module):
    """A batch of `n` profiles: `load` (leading axis `n` on every leaf), `x0`
    `(n, n_x)`, `u0` `(n,)`, `params`, the sampled numbers by name `(n,)`, and
    `plant`: `None` (every profile runs on the problem's plant) or a plant with a leading
    axis `n` on its parameters (`with_plants`), which each profile then runs on while the
    controller keeps the problem's plant as its model."""

    load: ej.AbstractLoad
    x0: jnp.ndarray
    u0: jnp.ndarray
    params: dict
    plant: ej.AbstractPlant | None = None

    def __len__(self):
        return int(self.x0.shape[0])

    def __getitem__(self, index):
        return jax.tree.map(lambda a: a[index], self)

    def with_plants(self, plant) -> "Profiles":
        """The profiles, each run on its own plant: `plant`'s parameters have a leading
        axis of `len(self)` (`plant_spread` draws one). Their values are added to
        `params` as `plant.<field>`."""
        n = len(self)
        names = tuple(type(plant).parameter_units)
        values = {k: jnp.asarray(getattr(plant, k), float) for k in names}
        bad = {k: v.shape for k, v in values.items() if v.shape != (n,)}
        if bad:
            raise ValueError(f"with_plants: every plant parameter needs the shape ({n},) "
                             f"of the {n} profiles, got {bad}")
        params = dict(self.params, **{f"plant.{k}": np.asarray(v) for k, v in values.items()})
        return eqx.tree_at(lambda p: (p.plant, p.params), self, (plant, params),
                           is_leaf=lambda x: x is None)


def plant_spread(plant, n: int, spread, seed: int):
    """`n` plants around `plant`: each physical parameter (`parameter_units`) scaled by
    an independent uniform factor in `[1 - spread, 1 + spread]` (`spread` a number for
    all, or `{name: spread}`; unnamed parameters stay nominal), drawn with NumPy's
    `default_rng([seed, 2])`. The result has a leading axis `n` on every parameter:
    give it to `Profiles.with_plants`."""
    names = tuple(type(plant).parameter_units)
    spreads = spread if isinstance(spread, dict) else {k: spread for k in names}
    unknown = sorted(set(spreads) - set(names))
    if unknown:
        raise ValueError(f"plant_spread: {type(plant).__name__} has no parameter "
                         f"{unknown} (its parameters: {names})")
    for k, s in spreads.items():
        if not (np.isfinite(s) and 0.0 <= s < 1.0):
            raise ValueError(f"plant_spread: the spread of {k} must be in [0, 1), got {s!r}")
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"plant_spread: n must be a positive int, got {n!r}")
    rng = np.random.default_rng([seed, 2])
    values = {}
    for k in names:  # every parameter draws, so that one spread does not move another's
        factor = 1 + rng.uniform(-1.0, 1.0, n) * spreads.get(k, 0.0)
        values[k] = jnp.asarray(float(getattr(plant, k)) * factor)
    return type(plant)(**values)


def _draw(rng, r, n):
    lo, hi = r
    return lo + (hi - lo) * rng.random(n)


def sample_profiles(plant, family: LoadFamily, initial: InitialStates, n: int, seed: int) -> Profiles:
    """`n` profiles of `family` with initial states from `initial`, seeded."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"sample_profiles: n must be a positive int, got {n!r}")
    rng = np.random.default_rng(seed)
    params = {"P0": _draw(rng, family.base, n)}
    terms = [ej.ConstantLoad(params["P0"])]
    for i in range(family.n_steps):
        a, t, k = (_draw(rng, r, n) for r in (family.step_amplitude, family.step_time, family.step_rate))
        params.update({f"step{i}_amplitude": a, f"step{i}_time": t, f"step{i}_rate": k})
        terms.append(ej.SigmoidStep(a, t, k))
    for i in range(family.n_ramps):
        a, t, d = (
            _draw(rng, r, n) for r in (family.ramp_amplitude, family.ramp_start, family.ramp_duration)
        )
        params.update({f"ramp{i}_amplitude": a, f"ramp{i}_start": t, f"ramp{i}_duration": d})
        terms.append(ej.Ramp(a, t, d))
    for i in range(family.n_sines):
        a, f = _draw(rng, family.sine_amplitude, n), _draw(rng, family.sine_frequency, n)
        ph = _draw(rng, (0.0, 2 * np.pi), n)
        params.update({f"sine{i}_amplitude": a, f"sine{i}_frequency": f, f"sine{i}_phase": ph})
        terms.append(ej.Sinusoid(a, f, ph))
    # every leaf gets the batch axis (a ramp's corner rate is shared)
    load = jax.tree.map(lambda a: jnp.broadcast_to(jnp.asarray(a), (n,)), ej.SumLoad(terms))
    y0 = _draw(rng, initial.output, n)
    P_start = np.asarray(jax.vmap(load.__class__.power)(load, jnp.zeros(n)))
    x0 = np.asarray(jax.vmap(plant.equilibrium)(jnp.asarray(y0), jnp.asarray(P_start)))
    u0 = np.asarray(jax.vmap(plant.steady_input)(jnp.asarray(y0), jnp.asarray(P_start)))
    if not initial.consistent:
        s = initial.spread
        k_out = _output_index(plant, x0[0])
        factors = 1 + rng.uniform(-s, s, x0.shape)
        factors[:, k_out] = 1.0
        x0 = x0 * factors
        u0 = u0 * (1 + rng.uniform(-s, s, n))
    params["y0"] = y0
    for j, name in enumerate(plant.state_names):
        params[f"x0_{name}"] = x0[:, j]
    params["u0"] = u0
    return Profiles(
        load=load,
        x0=jnp.asarray(x0),
        u0=jnp.asarray(u0),
        params={k: jnp.asarray(v) for k, v in params.items()},
    )


def _output_index(plant, x):
    """Which state is the output (the one `output` reads)."""
    grad = np.asarray(jax.grad(plant.output)(jnp.asarray(x)))
    return int(np.argmax(np.abs(grad)))


def check_family(family: LoadFamily, *, horizon=None, nominal_load=None) -> list[str]:
    """What does not fit in `family` for a run of `horizon` [s] around `nominal_load`
    [W] (each `None`: not checked): events (steps, ramps) that can start after the
    horizon, a base load range that does not hold the nominal load within a factor of
    two. An empty list when it fits."""
    problems = []
    if horizon is not None:
        late = [(name, r) for name, r, n in (("step_time", family.step_time, family.n_steps),
                                             ("ramp_start", family.ramp_start, family.n_ramps))
                if n and r[1] > horizon]
        problems += [f"{name} {r} reaches past the horizon {horizon:g} s" for name, r in late]
    if nominal_load is not None:
        lo, hi = family.base
        if not (lo <= 2 * abs(nominal_load) and hi >= 0.5 * abs(nominal_load)):
            problems.append(f"base {family.base} W is far from the nominal load "
                            f"{nominal_load:g} W (LoadFamily's default is the paper's, about "
                            f"1 kW)")
    return problems


def train_validation(plant, family, initial, n_train, n_val, seed=0, *, horizon=None,
                     nominal_load=None):
    """Two independent batches: `(train, validation)`, seeds `seed` and `seed + 1`
    offset so that they never share a stream. Given the run's `horizon` [s] and
    `nominal_load` [W], a family that does not fit them (`check_family`) is warned about
    (`UserWarning`)."""
    problems = check_family(family, horizon=horizon, nominal_load=nominal_load)
    if problems:
        warnings.warn("the load family does not fit the run: " + "; ".join(problems),
                      UserWarning, stacklevel=2)
    return (
        sample_profiles(plant, family, initial, n_train, seed=2 * seed),
        sample_profiles(plant, family, initial, n_val, seed=2 * seed + 1),
    )
