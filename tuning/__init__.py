"""Gain tuning by gradient descent through the simulation, over batches of load profiles.

- costs: `CostWeights`, `CostScales`, `cost_scales`, `cost_terms`, `trajectory_cost`;
- batches: `LoadFamily`, `InitialStates`, `Profiles`, `sample_profiles`, `train_validation`;
- the problem: `TuningProblem`, `make_problem`, `GainMap`, `batch_cost`,
  `batch_value_and_grad`, `sample_cost`; `SampledStability`, the guard on the sampled
  loop's modes for tuning under a digital implementation;
- the loop: `TuneOptions` (any optax transformation as `optimizer`; `adam`, `lbfgs`
  build the two the CLI offers), `tune`, `TuneResult`, `CheckpointError`;
  `tune_global` (`GlobalStart`, `GlobalResult`): `tune` from the best of a batched
  space-filling design, evaluated by `candidate_costs`;
  `write_json_atomic`, an alias of `energyjax.io.write_json` (checkpoints are written
  with it, `encode=energyjax.io.encode_floats`).
"""

import energyjax as _ej  # noqa: F401  (float64)

from ._costs import TERMS as TERMS
from ._costs import CostScales as CostScales
from ._costs import CostWeights as CostWeights
from ._costs import cost_scales as cost_scales
from ._costs import cost_terms as cost_terms
from ._costs import trajectory_cost as trajectory_cost
from ._profiles import InitialStates as InitialStates
from ._profiles import LoadFamily as LoadFamily
from ._profiles import Profiles as Profiles
from ._profiles import plant_spread as plant_spread
from ._risk import CVaR as CVaR
from ._risk import AbstractRisk as AbstractRisk
from ._risk import Mean as Mean
from ._risk import Quantile as Quantile
from ._profiles import sample_profiles as sample_profiles
from ._profiles import train_validation as train_validation
from ._profiles import check_family as check_family
from ._network import NetworkProfiles as NetworkProfiles
from ._network import NetworkTuningProblem as NetworkTuningProblem
from ._network import network_profiles as network_profiles
from ._stability import SampledStability as SampledStability
from ._problem import GAIN_NAMES as GAIN_NAMES
from ._problem import SENSITIVITY_MAX_PARAMETERS as SENSITIVITY_MAX_PARAMETERS
from ._problem import BatchCost as BatchCost
from ._problem import GainMap as GainMap
from ._problem import TuningProblem as TuningProblem
from ._problem import batch_cost as batch_cost
from ._problem import batch_value_and_grad as batch_value_and_grad
from ._problem import make_problem as make_problem
from ._problem import sample_cost as sample_cost
from ._optimise import CheckpointError as CheckpointError
from ._optimise import TuneOptions as TuneOptions
from ._optimise import TuneResult as TuneResult
from ._optimise import adam as adam
from ._optimise import lbfgs as lbfgs
from ._optimise import tune as tune
from ._search import GlobalResult as GlobalResult
from ._search import GlobalStart as GlobalStart
from ._search import candidate_costs as candidate_costs
from ._search import tune_global as tune_global
from energyjax.io import write_json as _write_json

#: `energyjax.io.write_json` under its former name here (the tuning checkpoints are
#: written by it, with `encode=energyjax.io.encode_floats`)
write_json_atomic = _write_json
