"""The registry of the paper's studies: one typed, frozen description of each, used by
the paper reproduction, tuning, Monte Carlo and the `energyjax` command alike.

Each `Study` holds the plant, the reference and band, the paper's own run (its load,
initial state and horizon, section 6), the paper's gains of the two energy laws, the
conventional benchmark the paper compares with, and the load family and initial states
that tuning and Monte Carlo draw their profiles from. `STUDIES[name]` looks one up;
`study(name)` does so with a clear error. `Study.controller` (and `energy_law` for a
law outside a study) is where every study builds its controller, from gains by name.
"""

import dataclasses
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax.numpy as jnp

import energyjax as ej
from energyjax import tuning as tn

#: the energy laws by the name the studies, their configs and the CLI use
LAWS = {"fblc": ej.FeedbackLinearization, "smc": ej.SlidingMode}
#: the SMC sign's realisations by name (`width`: the boundary layer [W])
SWITCHES = {"exact": lambda width: ej.ExactSign(), "tanh": ej.TanhSwitch,
            "sat": ej.SaturationSwitch}


def named_gains(cls, gains) -> dict:
    """`gains` of controller class `cls` by name: a mapping by its tunable names
    (`cls.tunable_names()`), or a sequence in their order. Raises `ValueError` naming
    what is missing, extra or of the wrong length."""
    names = cls.tunable_names()
    if isinstance(gains, Mapping):
        if set(gains) != set(names):
            raise ValueError(f"{cls.__name__} takes the gains {list(names)}, got "
                             f"{sorted(gains)}")
        return {n: gains[n] for n in names}
    if not isinstance(gains, Sequence) or len(gains) != len(names):
        raise ValueError(f"{cls.__name__} takes {len(names)} gains {list(names)}, got "
                         f"{gains!r}")
    return dict(zip(names, gains))


def energy_law(law: str, gains, *, switch="exact", width=None):
    """The energy law `law` (`"fblc"`, `"smc"`) at `gains` (by name, or in the order of
    its tunable fields); for SMC, `switch` is `"exact"`, `"tanh"`, `"sat"` (with the
    boundary layer `width` [W]) or an `ej.AbstractSwitch`."""
    if law not in LAWS:
        raise ValueError(f"law must be one of {tuple(LAWS)}, got {law!r}")
    cls = LAWS[law]
    values = named_gains(cls, gains)
    if cls is not ej.SlidingMode:
        return cls(**values)
    if not isinstance(switch, ej.AbstractSwitch):
        if switch not in SWITCHES:
            raise ValueError(f"switch must be one of {tuple(SWITCHES)}, got {switch!r}")
        if switch != "exact" and width is None:
            raise ValueError(f"a {switch} switch needs its boundary-layer width [W]")
        switch = SWITCHES[switch](width)
    return cls(**values, switch=switch)


@dataclasses.dataclass(frozen=True)
class Deployment:
    """How a study's controller would run on hardware: the deployable problem that
    `energyjax tune --deployable` solves. Each value with where it comes from
    (`sources`, printed in the report).

    - `period` [s], `delay` [s] (`None`: one period), `pade`: the digital
      implementation (`ej.Digital`, averaged); `sensor_bandwidth` [rad/s] or `None`.
      No measurement noise (see `sources`).
    - `spread`: the plant's parameters drawn uniformly within ±`spread` of the model's
      for every training and validation profile (`tuning.plant_spread`).
    """

    period: float
    delay: float | None = None
    pade: int = 1
    sensor_bandwidth: float | None = None
    spread: float = 0.1
    sources: tuple = ()

    def digital(self, period=None) -> ej.Digital:
        """The digital implementation (at `period` instead of the study's, if given)."""
        return ej.Digital(period or self.period, delay=self.delay, pade=self.pade,
                          sensor_bandwidth=self.sensor_bandwidth)


_SPREAD_SOURCE = ("spread ±10 %: the parameters known to about 10 % (component "
                  "tolerances, a model identified on another unit)")
_FILTER_SOURCE = ("no sensor filter and no noise by default: the filter's states make "
                  "the batched gradient far dearer, the value barely (measured by "
                  "benchmarks/sensor_gradient.py), and an adaptive solver resolves every "
                  "tone of the noise (Digital control, in the docs)")
RLC_DEPLOYMENT = Deployment(period=1e-4, sources=(
    "period 100 us: a small inverter's control interrupt runs at its PWM rate, 10-20 kHz",
    "delay one period: the command computed in a period is applied at the next PWM update",
    "Padé order 1: the averaged delay; the second order moves the RLC's trajectories by "
    "well under a millivolt at these gains",
    _FILTER_SOURCE, _SPREAD_SOURCE))
GENERATOR_DEPLOYMENT = Deployment(period=1e-2, sources=(
    "period 10 ms: a digital governor's control cycle",
    "delay one period: the valve command is applied at the next cycle",
    "Padé order 1: the averaged delay", _FILTER_SOURCE, _SPREAD_SOURCE))


@dataclasses.dataclass(frozen=True)
class Study:
    """One of the paper's experiments.

    - `name`, `title`: the registry key (`rlc-constant`) and a line for plots.
    - `plant`, `y_ref` (units of y), `band` (settling band, units of y).
    - `horizon` [s]: of the paper's run, and of tuning and Monte Carlo profiles.
    - `paper_load`, `paper_x0`, `paper_u0`: the paper's run (section 6); `paper_u0`
      is the initial applied voltage of the RLC under the energy laws (`None`: the
      steady input).
    - `paper_gains`: `{"fblc": (K1, K2), "smc": (M0, M1)}` as published.
    - `benchmark`: `(label, controller)`, the conventional controller compared with.
    - `nominal_load` [W]: the cost scales' operating point; `family`, `initial`: the
      load profiles and initial states tuning and Monte Carlo draw.
    - `gain_bounds`: `(lower, upper)` of both tuned gains, wide enough that no bound
      decides the tuned answer.
    - `deployment`: how the controller would run on hardware (`Deployment`).
    - `limits`: the plant's rated limits (`plant.rated_limits()`: the RLC's 0–160 V
      DC link and 25 A, the generator's 0–4.84 cm valve travel), which tuning uses
      unless told not to.
    """

    name: str
    title: str
    plant: ej.AbstractPlant
    y_ref: float
    band: float
    horizon: float
    paper_load: ej.AbstractLoad
    paper_x0: tuple
    paper_u0: float | None
    paper_gains: dict
    benchmark: tuple
    nominal_load: float
    family: tn.LoadFamily
    initial: tn.InitialStates
    gain_bounds: tuple = (1e-2, 1e6)
    limits: ej.Limits | None = None
    deployment: Deployment | None = None

    @property
    def cost_scales(self) -> tn.CostScales:
        """The cost's scales at the study's operating point (`tuning.cost_scales`)."""
        return tn.cost_scales(self.plant, self.y_ref, self.nominal_load, self.band)

    def controller(self, law: str, gains=None, *, switch="exact", width=None):
        """The study's controller: `law` `"fblc"` or `"smc"` at `gains` (by name, in the
        order of the law's tunable fields, or `None`: the paper's), or `"benchmark"` (the
        conventional controller). SMC's `switch`: `"exact"` (default), `"tanh"`, `"sat"`
        or an `ej.AbstractSwitch`; a layer's `width` [W] defaults to the cost's power
        scale $s_p$, the one place that default is worked out."""
        if law == "benchmark":
            if gains is None:
                return self.benchmark[1]
            c = self.benchmark[1]
            values = named_gains(type(c), gains)
            return eqx.tree_at(lambda m: [getattr(m, n) for n in values], c,
                               [jnp.asarray(v, float) for v in values.values()])
        if law not in LAWS:
            raise ValueError(f"law must be one of {tuple(LAWS) + ('benchmark',)}, got {law!r}")
        named_layer = not isinstance(switch, ej.AbstractSwitch) and switch not in ("exact", None)
        if law == "smc" and named_layer and width is None:
            width = float(self.cost_scales.p)
        return energy_law(law, self.paper_gains[law] if gains is None else gains,
                          switch="exact" if switch is None else switch, width=width)

    def paper_controller(self, law: str, switch=None):
        """The energy law `"fblc"` or `"smc"` at the paper's gains (`switch`: the SMC
        sign, default exact)."""
        return self.controller(law, switch=switch)

    def __getitem__(self, key: str):
        """`study["horizon"]` is `study.horizon` (with `"paper"` for `paper_gains` and
        `"bounds"` for `gain_bounds`): studies were once read as dicts, and scripts
        written then still run."""
        name = _ALIASES.get(key, key)
        if name not in {f.name for f in dataclasses.fields(self)}:
            raise KeyError(key)
        return getattr(self, name)

    def as_dict(self) -> dict:
        """The fields by name, with the aliases `paper` and `bounds`."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out.update({alias: out[name] for alias, name in _ALIASES.items()})
        return out


_ALIASES = {"paper": "paper_gains", "bounds": "gain_bounds"}


def _timevarying_load():
    return (ej.ConstantLoad(1000.0) + ej.SigmoidStep(400.0, 2.0, 4.0)
            + ej.SigmoidStep(-600.0, 6.0, 4.0) + ej.Sinusoid(100.0, 0.25))


def _studies():
    rlc, gen = ej.InverterRLC(), ej.SynchronousGenerator()
    rlc_gains = dict(fblc=(10.0, 10.0), smc=(5.4, 2.9))
    return (
        Study(
            name="rlc-constant", title="RLC, constant 1 kW load", plant=rlc, y_ref=80.0,
            band=0.1, horizon=5.0, paper_load=ej.ConstantLoad(1000.0),
            paper_x0=(12.8, 79.0), paper_u0=79.0, paper_gains=rlc_gains,
            benchmark=("proportional", ej.Proportional(5.0, 0.5)), nominal_load=1000.0,
            family=tn.LoadFamily.constant(base=(500.0, 1500.0)),
            # the paper starts at 79 V with the current of the load and u1(0) = 79 V
            initial=tn.InitialStates(output=(78.0, 80.0), consistent=False, spread=0.02),
            limits=rlc.rated_limits(), deployment=RLC_DEPLOYMENT,
        ),
        Study(
            name="rlc-timevarying", title="RLC, time-varying load", plant=rlc, y_ref=80.0,
            band=0.1, horizon=10.0, paper_load=_timevarying_load(),
            paper_x0=(12.8, 79.0), paper_u0=79.0, paper_gains=rlc_gains,
            benchmark=("Brayton-Moser", ej.BraytonMoser(8.0, 1.0, 2.0, 3000.0)),
            nominal_load=1000.0,
            family=tn.LoadFamily.sums(
                base=(800.0, 1200.0), n_steps=2, step_amplitude=(-500.0, 500.0),
                step_time=(1.0, 8.0), step_rate=(3.0, 10.0), n_ramps=1,
                ramp_amplitude=(-300.0, 300.0), ramp_start=(1.0, 7.0),
                ramp_duration=(0.5, 2.0),
                n_sines=1, sine_amplitude=(0.0, 150.0), sine_frequency=(0.1, 0.5),
            ),
            initial=tn.InitialStates(output=(78.5, 79.5), consistent=False, spread=0.02),
            limits=rlc.rated_limits(), deployment=RLC_DEPLOYMENT,
        ),
        Study(
            name="generator", title="Generator, sigmoid load step", plant=gen, y_ref=377.0,
            band=0.1, horizon=15.0,
            paper_load=ej.ConstantLoad(1000.0) + ej.SigmoidStep(1000.0, 5.0, 5.0),
            paper_x0=(373.23, 1000.0), paper_u0=None,
            paper_gains=dict(fblc=(10.0, 10.0), smc=(10.0, 1.0)),
            benchmark=("droop", ej.DroopGovernor(0.2, 0.2)), nominal_load=1000.0,
            family=tn.LoadFamily.steps(
                n=1, base=(800.0, 1200.0), step_amplitude=(500.0, 1500.0),
                step_time=(3.0, 7.0), step_rate=(2.0, 8.0),
            ),
            initial=tn.InitialStates(output=(372.0, 375.0), consistent=True),
            limits=gen.rated_limits(), deployment=GENERATOR_DEPLOYMENT,
        ),
    )


#: the studies by name, in the paper's order
STUDIES = {s.name: s for s in _studies()}


def study(name: str) -> Study:
    """`STUDIES[name]`, or a `ValueError` naming the studies there are."""
    if name not in STUDIES:
        raise ValueError(f"experiment must be one of {tuple(STUDIES)}, got {name!r}")
    return STUDIES[name]


def preset(name: str) -> Study:
    """`study(name)`, under the name scripts written before `Study` use (its fields are
    attributes, and still readable by name: `preset(name)["horizon"]`)."""
    return study(name)
