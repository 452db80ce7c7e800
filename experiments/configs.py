"""The configurations of the `energyjax` commands: one frozen dataclass per command,
each field an option of the command with the same name and default.

This module imports no JAX (the command's `--help` reads its defaults here and answers
at once). A field whose default is `None` takes the value of the study in the registry
(`experiments.presets.STUDIES`), where each study is described once.
"""

import dataclasses
import math

#: the studies of the registry, by name (`experiments.presets.STUDIES` has these keys;
#: a test checks it)
STUDY_NAMES = ("rlc-constant", "rlc-timevarying", "generator")
#: what tuning tunes: the energy laws' gains, or the study's conventional benchmark's
#: parameters (for a fair comparison)
TUNE_CONTROLLERS = ("fblc", "smc", "benchmark")
#: the controllers a Monte Carlo run can use (`benchmark`: the study's conventional one)
MONTECARLO_CONTROLLERS = ("fblc", "smc", "benchmark")
#: Monte Carlo load families: the study's own, or a random multisine on its base load
FAMILIES = ("preset", "band-limited")
#: the SMC signs a Monte Carlo run can use (the exact sign, or the tanh layer)
MONTECARLO_SMC_SWITCHES = ("exact", "tanh")
SMC_SWITCHES = ("exact", "tanh", "sat")
SOLVERS = ("auto", "rodas5", "kvaerno5", "tsit5")
OPTIMIZERS = ("adam", "lbfgs")


def default(config, name):
    """The default of field `name` of the dataclass `config`."""
    return {f.name: f for f in dataclasses.fields(config)}[name].default


def _finite_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_int(owner, name, v, lo):
    """An int >= `lo`; the error names `owner.name` (`name` alone where `owner` is empty)."""
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{owner + '.' if owner else ''}{name} must be an int >= {lo}, "
                         f"got {v!r}")


def _check_positive(name, v, optional=False):
    """A finite number > 0 (or `None` where `optional`)."""
    if (v is not None or not optional) and not (_finite_number(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _check_choice(owner, name, v, choices):
    if v not in choices:
        raise ValueError(f"{owner}.{name} must be one of {choices}, got {v!r}")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    """Choices the paper leaves open (defaults documented on the docs' paper page).
    `None` is the study's value in the registry (`energyjax studies` lists them).

    - `rlc_constant_horizon`, `rlc_timevarying_horizon`, `generator_horizon` [s].
    - Generator load: 1 kW + `gen_step` W sigmoid step at `gen_step_time` s with
      rate `gen_step_rate` 1/s.
    - `droop_Tg`: governor time constant [s]; `droop_a0`: initial valve [cm]
      (`None`: turbine equilibrium $P_m(0)/K_t$ = 1 cm).
    - `smc_switch`: `exact`, `tanh` or `sat`; `smc_width`: boundary layer [W].
    - `rlc_band` [V], `generator_band` [rad/s]: settling bands.
    - `n_save`: points on the save grid.
    - `solver`: `auto` (default: Rodas5 for the stiff RLC loops, Tsit5 for the
      non-stiff generator loops; measured on the docs' solvers page), `rodas5`,
      `kvaerno5` or `tsit5`.
    - `workers`: processes that run the nine simulations (compile time dominates).
    """

    rlc_constant_horizon: float | None = None
    rlc_timevarying_horizon: float | None = None
    generator_horizon: float | None = None
    gen_step: float | None = None
    gen_step_time: float | None = None
    gen_step_rate: float | None = None
    droop_Tg: float | None = None
    droop_a0: float | None = None
    smc_switch: str = "exact"
    smc_width: float = 0.01
    rlc_band: float | None = None
    generator_band: float | None = None
    n_save: int = 2001
    solver: str = "auto"
    workers: int = 2

    def __post_init__(self):
        positive = ("rlc_constant_horizon", "rlc_timevarying_horizon", "generator_horizon",
                    "gen_step_rate", "droop_Tg", "smc_width", "rlc_band", "generator_band")
        for name in positive + ("gen_step", "gen_step_time", "droop_a0"):
            v = getattr(self, name)
            if v is None and name != "smc_width":
                continue
            if not _finite_number(v) or (name in positive and not v > 0):
                need = "a finite number > 0" if name in positive else "a finite number"
                raise ValueError(f"PaperConfig.{name} must be {need}, got {v!r}")
        if self.gen_step_time is not None and not self.gen_step_time >= 0:
            raise ValueError(f"PaperConfig.gen_step_time must be >= 0, got {self.gen_step_time!r}")
        _check_choice("PaperConfig", "smc_switch", self.smc_switch, SMC_SWITCHES)
        _check_choice("PaperConfig", "solver", self.solver, SOLVERS)
        _check_int("PaperConfig", "n_save", self.n_save, 2)
        _check_int("PaperConfig", "workers", self.workers, 1)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """One tuning run. `optimizer`: `"lbfgs"` (default: L-BFGS with an Armijo line
    search, which converged on every preset where Adam did not, BENCHMARKS.md) or
    `"adam"`, with `learning_rate` (default `None`: 1.0 for L-BFGS, the full
    quasi-Newton step, 0.2 for Adam; see `options()`); `steps`: the most iterations
    (the loop stops earlier on convergence); `smc_width`: the tanh boundary layer SMC is tuned with [W]
    (default: the cost's power scale s_p, 0.054 W on the RLC, 377 W on the generator);
    `bounds`: `(lower, upper)` of both gains (default: the study's, 1e-2 .. 1e6;
    the benchmark's parameters: 1/100 to 100 times the paper's, each). `limits`: tune under the study's rated limits
    (default `True`), with the input saturation smoothed over `limit_width` (units of
    the input; default `None`: 1 % of its range) and evaluated with the exact clip.

    `ideal=False` (the default) is the deployable problem: the law runs as the study's
    `Deployment` says (a sampling `period` [s], default the study's: 100 µs on the RLC,
    10 ms on the generator, averaged, with a one-period delay), every training and
    validation profile runs on its own plant drawn within ±`spread` of the model
    (default the study's, 0.1), validation plants held out from training, and each
    profile's cost carries the guard on the exact sampled loop's modes at its lowest
    load (`tuning.SampledStability`), which is what bounds the gains. `ideal=True`
    (`--ideal`) is the paper's idealised problem: the continuous law, exact
    measurements, the plant its model.

    `integral=True` (`--integral`, FBLC only) tunes the law with integral action on the
    output error (`ej.IntegralAction`, anti-windup under the limits): the gains
    `law.K1`, `law.K2` and `KI` [1/s], from the paper's K1, K2 and `KI` = 1/s, `KI`
    within the same bounds as the others.

    `spec_weight` (`--spec-weight`, default 0) prices the miss of the study's settling
    specification (its band from `spec_settling` [s] on, default 3 s: the Monte Carlo
    report's) in the cost, as its `band_excess` term (`tuning.CostWeights`). From the
    paper's gains a priced cost can stall at gains far too low: tune without it first and
    continue from there with `start` (`--start`: the gains to start from, in the run's
    order, e.g. `law.K1, law.K2, KI`; default the paper's), or let `staged=True`
    (`--staged`) do both: the plain cost tuned first from the paper's gains (its results
    in `<out>/plain`), the priced cost from its optimum. The band priced is the
    specification's tightened by `spec_margin` (`--spec-margin`, a fraction in [0, 1),
    default 0.5: the excess over half the band is priced), so the tuned gains keep a
    margin on the loads and plants no tuning saw; 0 prices the band itself, which the
    training profiles meet at gains that miss it on held-out ones.

    `handover` (`--handover`, the RLC's FBLC only; default `None`: the paper's map back)
    is the width [A] of inductor current below which the proportional controller steers
    the input (`ej.Handover(ej.Proportional(), handover)`): the loop runs through zero
    current (a load that regenerates, a start from rest) instead of stopping.

    By default the run starts global (`tuning.tune_global` with its defaults): it
    evaluates a Latin hypercube of candidate gains in log-gain space within the bounds,
    with the starting gains (the paper's, or `start`), screens the best two by gradient
    and refines the lower; with `staged`, the plain stage. `global_start`
    (`--global-start N`) sets the candidates (default `None`: 4 per gain, at least 8).
    `local=True` (`--local`) descends from the starting gains only (`tuning.tune`).
    `projected_bounds=True` (`--projected-bounds`) holds the gains in their bounds by
    projection, with slope 1 up to them, instead of the sigmoid map whose slope vanishes
    towards them (`tuning.GainMap`)."""

    experiment: str = "rlc-constant"
    controller: str = "fblc"
    n_train: int = 64
    n_val: int = 64
    seed: int = 0
    steps: int = 100
    optimizer: str = "lbfgs"
    learning_rate: float | None = None
    checkpoint_every: int = 5
    smc_width: float | None = None
    bounds: tuple | None = None
    n_save: int = 401
    rtol: float = 1e-8
    atol: float = 1e-8
    limits: bool = True
    limit_width: float | None = None
    ideal: bool = False
    period: float | None = None
    spread: float | None = None
    integral: bool = False
    spec_weight: float = 0.0
    spec_settling: float = 3.0
    spec_margin: float = 0.5
    start: tuple | None = None
    handover: float | None = None
    staged: bool = False
    global_start: int | None = None
    projected_bounds: bool = False
    local: bool = False

    def __post_init__(self):
        if self.experiment not in STUDY_NAMES:
            raise ValueError(f"experiment must be one of {STUDY_NAMES}, got {self.experiment!r}")
        for name in ("limits", "ideal", "integral", "staged", "projected_bounds", "local"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        _check_positive("period", self.period, optional=True)
        if self.spread is not None and not (isinstance(self.spread, (int, float))
                                            and 0 <= self.spread < 1):
            raise ValueError(f"spread (the plants' parameters within ±spread of the model's) "
                             f"must be a number in [0, 1), got {self.spread!r}")
        if self.ideal and (self.period is not None or self.spread):
            raise ValueError("ideal (the continuous law on its model) takes no period and "
                             "no spread: pass ideal=False (--deployable, the default)")
        if self.controller not in TUNE_CONTROLLERS:
            raise ValueError(f"controller must be one of {TUNE_CONTROLLERS}, "
                             f"got {self.controller!r}")
        if self.integral and self.controller != "fblc":
            raise ValueError(f"integral action is tuned with controller 'fblc' only, got "
                             f"{self.controller!r} (a benchmark has its own; SMC's report "
                             f"rows run the exact sign, which IntegralAction does not wrap)")
        for name, lo in (("n_train", 2), ("n_val", 2), ("steps", 1), ("n_save", 2), ("seed", 0),
                         ("checkpoint_every", 1)):
            _check_int("", name, getattr(self, name), lo)
        for name in ("smc_width", "rtol", "atol", "learning_rate", "limit_width"):
            _check_positive(name, getattr(self, name),
                            optional=name in ("smc_width", "learning_rate", "limit_width"))
        if self.staged and (not self.spec_weight or self.start is not None):
            raise ValueError(f"staged (the plain cost tuned first, the priced cost from its "
                             f"optimum) needs spec_weight > 0 and no start, got spec_weight "
                             f"{self.spec_weight!r} and start {self.start!r}")
        if self.global_start is not None and (
                isinstance(self.global_start, bool) or not isinstance(self.global_start, int)
                or self.global_start < 2):
            raise ValueError(f"global_start (the candidates of the batched start) must be "
                             f"an int >= 2 (a population of one is no search), got "
                             f"{self.global_start!r}")
        if self.local and self.global_start is not None:
            raise ValueError(f"local (from the starting gains only) and global_start (the "
                             f"candidates of a global start, {self.global_start!r}) "
                             f"contradict each other: give one")
        if self.handover is not None:
            _check_positive("handover", self.handover)
            if self.controller != "fblc" or not self.experiment.startswith("rlc"):
                raise ValueError(f"handover (the width of the hand-over to the proportional "
                                 f"law) serves the RLC's FBLC only, got controller "
                                 f"{self.controller!r} on {self.experiment!r}")
        for name in ("spec_weight", "spec_settling"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        m = self.spec_margin
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m < 1:
            raise ValueError(f"spec_margin (the fraction of the specification's band kept "
                             f"as margin in the priced cost) must be a number in [0, 1), "
                             f"got {m!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.start is not None:
            start = tuple(self.start)
            if not start or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                    and math.isfinite(v) and v > 0 for v in start):
                raise ValueError(f"start (the gains to start from) must be finite positive "
                                 f"numbers, got {self.start!r}")
            object.__setattr__(self, "start", tuple(float(v) for v in start))
        if self.bounds is not None:
            lo, hi = self.bounds
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"bounds must be finite with 0 < lower < upper, "
                                 f"got {self.bounds!r}")

    @property
    def resolved_learning_rate(self) -> float:
        """`learning_rate`, or the optimiser's default (L-BFGS 1.0, Adam 0.2)."""
        if self.learning_rate is not None:
            return float(self.learning_rate)
        return {"lbfgs": 1.0, "adam": 0.2}[self.optimizer]

    def options(self):
        """The tuning loop's `tuning.TuneOptions`: `optimizer` `"adam"` is
        `tuning.adam(learning_rate)`, `"lbfgs"` is `tuning.lbfgs(learning_rate)` with
        `require_descent=True` (a step must lower the train cost); `optimizer_name`
        records the choice (`"adam"`, the rate) for the checkpoint's fingerprint."""
        from energyjax import tuning as tn

        builders = {"adam": tn.adam, "lbfgs": tn.lbfgs}
        lr = self.resolved_learning_rate
        return tn.TuneOptions(
            optimizer=builders[self.optimizer](lr),
            require_descent=self.optimizer == "lbfgs",
            optimizer_name=f"{self.optimizer}(learning_rate={float(lr)!r})",
            max_steps=self.steps, checkpoint_every=self.checkpoint_every,
        )


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    """One Monte Carlo run. `gains`: `None` for the paper's, else two numbers;
    `region`: the operating region, |y − y_ref| ≤ region·y_ref (else `left_region`);
    `spec_settling` [s]: the specification is settling into the band within this
    time and a steady-state error within the band. `smc_switch`: `"exact"` (default,
    the paper's law, two-phase Filippov solve) or `"tanh"` (the boundary layer SMC is
    tuned with; width `smc_width`, default the cost's power scale s_p). `family`:
    the study's load family or `"band-limited"` (`band_limited_family`).
    `mismatch`: the controller is designed on the nominal plant while each sample's
    plant has its drawn parameters (default `False`: the controller knows them); not
    with exact-sign SMC, whose sliding phase assumes a perfect model. `chunk_size`:
    samples per compiled chunk (`energyjax.DEFAULT_CHUNK_SIZE`, a test checks).
    `limits`: the study's rated limits (`Study.limits`: the input range as the exact
    clip, the state ratings; the plants' `rated_limits()`), `None` (default) for them
    wherever the law can run under them, which is all but exact-sign SMC (its Filippov
    phase assumes the commanded input is applied), `True` to require them, `False` for
    none. `applied_limits` says which. `lanes`: `None` (default) runs each chunk under
    `vmap`, where it waits for its slowest sample; a number runs it through
    `simulate(..., batching=Pooled(lanes))` with that many lanes per device, refilled as samples end (then
    make `chunk_size` several times `lanes`)."""

    experiment: str = "rlc-timevarying"
    controller: str = "fblc"
    samples: int = 1000
    seed: int = 0
    chunk_size: int = 64
    gains: tuple | None = None
    n_save: int = 201
    region: float = 0.2
    spec_settling: float = 3.0
    rtol: float = 1e-6
    atol: float = 1e-8
    max_steps: int = 20_000
    devices: str | None = None
    smc_switch: str = "exact"
    smc_width: float | None = None
    family: str = "preset"
    mismatch: bool = False
    limits: bool | None = None
    lanes: int | None = None

    @property
    def exact_sign(self) -> bool:
        """Whether the controller is SMC with the exact sign (the two-phase Filippov solve)."""
        return self.controller == "smc" and self.smc_switch == "exact"

    @property
    def applied_limits(self) -> bool:
        """Whether the samples run under the study's rated limits (see `limits`)."""
        return (not self.exact_sign) if self.limits is None else self.limits

    def __post_init__(self):
        if self.experiment not in STUDY_NAMES:
            raise ValueError(f"experiment must be one of {STUDY_NAMES}, got {self.experiment!r}")
        if self.limits not in (None, True, False):
            raise ValueError(f"limits must be None (where the law can run under them), True "
                             f"or False, got {self.limits!r}")
        if self.limits is True and self.exact_sign:
            raise ValueError("limits=True needs smc_switch='tanh': exact-sign SMC's Filippov "
                             "phase assumes the commanded input is applied")
        if self.controller not in MONTECARLO_CONTROLLERS:
            raise ValueError(f"controller must be one of {MONTECARLO_CONTROLLERS}, "
                             f"got {self.controller!r}")
        if self.smc_switch not in MONTECARLO_SMC_SWITCHES:
            raise ValueError(f"smc_switch must be one of {MONTECARLO_SMC_SWITCHES}, "
                             f"got {self.smc_switch!r}")
        if self.mismatch and self.exact_sign:
            raise ValueError("mismatch needs smc_switch='tanh': exact-sign SMC's sliding "
                             "phase assumes a perfect model")
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        for name, lo in (("samples", 1), ("seed", 0), ("chunk_size", 1), ("n_save", 2),
                         ("max_steps", 1)):
            _check_int("", name, getattr(self, name), lo)
        if self.lanes is not None:
            _check_int("", "lanes", self.lanes, 1)
        for name in ("region", "spec_settling", "rtol", "atol", "smc_width"):
            _check_positive(name, getattr(self, name), optional=name == "smc_width")
        if self.gains is not None and not (
                len(self.gains) == 2 and all(_finite_number(g) and g > 0 for g in self.gains)):
            raise ValueError(f"gains must be two finite numbers > 0 (K1 K2 or M0 M1), "
                             f"got {self.gains!r}")
        if self.gains is not None and self.controller == "benchmark":
            raise ValueError("gains are the energy laws' (K1 K2 or M0 M1): not with "
                             "controller='benchmark'")
        if self.devices not in (None, "all"):
            raise ValueError(f"devices must be None (one device) or 'all', got {self.devices!r}")

    def check_devices(self, n_devices: int):
        """With `devices="all"`, a `ValueError` unless `chunk_size` is a multiple of
        the `n_devices` the chunks are sharded over."""
        if self.devices == "all" and self.chunk_size % n_devices:
            raise ValueError(f"chunk_size ({self.chunk_size}) must be a multiple of the "
                             f"number of devices ({n_devices}) with devices='all'")


NETWORK_CASES = ("ring4", "case33bw")
NETWORK_CONTROLLERS = ("none", "fblc", "smc", "proportional", "droop")


#: sampled communication: the shortest period [ms], and the most periods a run may take
MIN_PERIOD_MS, MAX_PERIODS = 0.01, 100_000


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """One network run (`energyjax network`).

    - `case`: `ring4` (four of the paper's RLC inverters in a ring) or `case33bw` (the
      Baran–Wu feeder through pandapower, its documented DC recast).
    - `controller`: the law every source runs: `none` (constant voltage commands),
      `fblc` (`K1`, `K2`), `smc` (`M0`, `M1`, tanh layer `smc_width` [W]),
      `proportional` (the paper's 5, 0.5) or `droop` (V–I droop, `droop_R` [Ω], over a
      proportional law with K_v = 5).
    - `horizon` [s]; `period` [ms]: sampled communication (zero-order hold) at this
      period, 0 for ideal; `rates`: with ideal communication, whether the controllers
      receive the draw's rates too (`False`: the draw alone, `ej.Ideal(rates=False)`);
      `on_events`: with a sampled link, it also sends at each edge of a trip or unplug
      window (`ej.Sampled(..., on_events=True)`);
      `sampling` [µs]: every source's law run digitally at this sampling period, averaged
      with a one-period delay (`Network.with_digital(ej.Digital(...))`), 0 (default) for
      continuous; `draw_filter` [rad/s]: every source's law receives its node's draw
      through a second-order low-pass of this bandwidth, and its rates from the filter
      (`Network.with_draw_filter(ej.DrawFilter(...))`), 0 (default) for the raw draw;
      `integral` [1/s]: the energy law wrapped in integral action on each source's node
      voltage (`ej.IntegralAction(law, integral)`), 0 (default) for none; `handover`
      [A]: where a source's inductor current nears zero its input follows the
      proportional law, over a hand-over this wide (`Network.with_handover(
      ej.Handover(ej.Proportional(), handover))`), 0 (default) for the paper's map back.
    - A load step of `step` W at node `step_node` (default: the case's third node) at
      `step_time` s (a sigmoid of rate 200/s); `unplug`: a node cut off from
      `unplug_start` to `unplug_end` s (`None`: none).
    - `band` [V]: the settling band of the per-node metrics.
    - `samples` > 0: a Monte Carlo run instead (`seed`, `chunk_size`): every node's load
      steps by up to ± `load_spread` of its nominal load at a random time, the sources'
      R, L, C spread by ± `spread`, and each sample is, in thirds, undisturbed otherwise,
      has a random line tripped (100×) or a random source's node unplugged (then replugged);
      every source starts up to ± `start_offset` V off its steady-state voltage
      (`energyjax.network_scenarios` draws the samples).
    """

    case: str = "ring4"
    controller: str = "fblc"
    horizon: float = 1.0
    period: float = 0.0
    rates: bool = True
    on_events: bool = False
    sampling: float = 0.0
    K1: float = 10.0
    K2: float = 10.0
    M0: float = 5.4
    M1: float = 2.9
    smc_width: float = 0.01
    droop_R: float = 0.1
    draw_filter: float = 0.0
    integral: float = 0.0
    handover: float = 0.0
    step: float = 300.0
    step_node: str | None = None
    step_time: float = 0.1
    unplug: str | None = None
    unplug_start: float = 0.3
    unplug_end: float = 0.6
    band: float = 0.8
    n_save: int = 1001
    samples: int = 0
    seed: int = 0
    load_spread: float = 0.3
    spread: float = 0.1
    start_offset: float = 0.0
    chunk_size: int = 16

    def __post_init__(self):
        _check_int("NetworkConfig", "samples", self.samples, 0)
        _check_int("NetworkConfig", "seed", self.seed, 0)
        _check_int("NetworkConfig", "chunk_size", self.chunk_size, 1)
        for name in ("load_spread", "spread"):
            v = getattr(self, name)
            if not (_finite_number(v) and 0 <= v < 1):
                raise ValueError(f"NetworkConfig.{name} must be a number in [0, 1), got {v!r}")
        _check_choice("NetworkConfig", "case", self.case, NETWORK_CASES)
        _check_choice("NetworkConfig", "controller", self.controller, NETWORK_CONTROLLERS)
        for name in ("horizon", "K1", "K2", "M0", "M1", "smc_width", "band"):
            _check_positive(f"NetworkConfig.{name}", getattr(self, name))
        for name in ("period", "sampling", "droop_R", "draw_filter", "integral", "handover",
                     "step_time", "start_offset",
                     "unplug_start", "unplug_end"):
            v = getattr(self, name)
            if not (_finite_number(v) and v >= 0):
                raise ValueError(f"NetworkConfig.{name} must be a finite number >= 0, got {v!r}")
        if not _finite_number(self.step):
            raise ValueError(f"NetworkConfig.step must be a finite number, got {self.step!r}")
        if not isinstance(self.rates, bool):
            raise ValueError(f"NetworkConfig.rates must be true or false, got {self.rates!r}")
        if self.period > 0:
            if self.period < MIN_PERIOD_MS:
                raise ValueError(f"NetworkConfig.period must be 0 (ideal communication) or at "
                                 f"least {MIN_PERIOD_MS:g} ms, got {self.period!r}")
            if self.period * 1e-3 > self.horizon:
                raise ValueError(f"NetworkConfig.period ({self.period:g} ms) is longer than "
                                 f"the horizon ({self.horizon:g} s)")
            periods = math.ceil(self.horizon / (self.period * 1e-3) - 1e-9)
            if periods > MAX_PERIODS:
                raise ValueError(
                    f"NetworkConfig.period: {self.period:g} ms over a {self.horizon:g} s "
                    f"horizon is {periods} periods, more than {MAX_PERIODS}: take a period "
                    f">= {self.horizon / MAX_PERIODS * 1e3:g} ms or a shorter horizon")
        if not self.rates and self.period > 0:
            raise ValueError("NetworkConfig.rates: false is for ideal communication (period "
                             "0); a sampled link holds the draw and its rates")
        if not isinstance(self.on_events, bool):
            raise ValueError(f"NetworkConfig.on_events must be true or false, got "
                             f"{self.on_events!r}")
        if self.on_events and self.period == 0:
            raise ValueError("NetworkConfig.on_events: sending at events is for a sampled "
                             "link; give a period > 0")
        if self.period > 0 and self.controller == "none":
            raise ValueError("NetworkConfig.period: sampled communication needs a controller "
                             "at the sources (controller is 'none')")
        for name, what in (("integral", "integral action wraps"),
                           ("handover", "a handover serves")):
            if getattr(self, name) > 0 and self.controller not in ("fblc", "smc"):
                raise ValueError(f"NetworkConfig.{name}: {what} an energy law (fblc or "
                                 f"smc), not {self.controller!r}")
        if self.draw_filter > 0 and self.controller == "none":
            raise ValueError("NetworkConfig.draw_filter: filtering the draw needs a "
                             "controller at the sources (controller is 'none')")
        if self.sampling > 0 and self.controller == "none":
            raise ValueError("NetworkConfig.sampling: a digital implementation needs a "
                             "controller at the sources (controller is 'none')")
        if self.unplug is not None and not self.unplug_end > self.unplug_start:
            raise ValueError(f"NetworkConfig.unplug_end must be > unplug_start, got "
                             f"{self.unplug_end!r} <= {self.unplug_start!r}")
        _check_int("NetworkConfig", "n_save", self.n_save, 2)
        if self.step != 0 and self.samples == 0 and self.step_time >= self.horizon:
            raise ValueError(f"NetworkConfig.step_time ({self.step_time:g} s) is not inside "
                             f"the horizon ({self.horizon:g} s): the step would not happen")
        if (self.unplug is not None and self.samples == 0
                and self.unplug_start >= self.horizon):
            raise ValueError(f"NetworkConfig.unplug_start ({self.unplug_start:g} s) is not "
                             f"inside the horizon ({self.horizon:g} s): the unplug would not "
                             f"happen")
