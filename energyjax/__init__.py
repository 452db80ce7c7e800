"""energyjax: energy-space modelling and control of power-system components in JAX."""

import importlib.metadata

import jax

try:
    __version__ = importlib.metadata.version("energyjax")
except importlib.metadata.PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0+unknown"

# energyjax is a float64 library: the closed loops are stiff and the energy
# identities are checked to round-off. Importing it turns on JAX's 64-bit mode.
jax.config.update("jax_enable_x64", True)

from ._energy import EnergyState as EnergyState
from ._energy import PortPower as PortPower
from ._energy import energy_rates as energy_rates
from ._energy import lift as lift
from ._energy import port_power as port_power
from ._energy import stored_energy as stored_energy
from ._energy_model import energy_matrices as energy_matrices
from ._energy_model import energy_model as energy_model
from ._loads import AbstractLoad as AbstractLoad
from ._loads import ConstantLoad as ConstantLoad
from ._loads import Ramp as Ramp
from ._loads import SigmoidStep as SigmoidStep
from ._loads import Sinusoid as Sinusoid
from ._loads import SumLoad as SumLoad
from ._plants import AbstractPlant as AbstractPlant
from ._plants import InverterRLC as InverterRLC
from ._plants import SynchronousGenerator as SynchronousGenerator
from ._check import IdentityCheck as IdentityCheck
from ._check import PlantCheck as PlantCheck
from ._check import check_plant as check_plant
from ._validation import check_finite as check_finite
from ._validation import check_nonnegative as check_nonnegative
from ._validation import check_positive as check_positive
from ._validation import check_scalar as check_scalar
from ._closed_loop import ClosedLoop as ClosedLoop
from ._closed_loop import simulate as simulate
from ._controllers import AbstractController as AbstractController
from ._controllers import AbstractEnergyController as AbstractEnergyController
from ._controllers import AbstractSwitch as AbstractSwitch
from ._controllers import BraytonMoser as BraytonMoser
from ._controllers import ControlQuantities as ControlQuantities
from ._controllers import DroopGovernor as DroopGovernor
from ._controllers import ExactSign as ExactSign
from ._controllers import FeedbackLinearization as FeedbackLinearization
from ._controllers import Proportional as Proportional
from ._controllers import SaturationSwitch as SaturationSwitch
from ._controllers import SlidingMode as SlidingMode
from ._controllers import TanhSwitch as TanhSwitch
from ._batch import chunked_vmap as chunked_vmap
from ._montecarlo import ChunkStore as ChunkStore
from ._montecarlo import chunk_function as chunk_function
from ._montecarlo import converged as converged
from ._montecarlo import fblc_condition as fblc_condition
from ._montecarlo import run_chunks as run_chunks
from ._montecarlo import smc_reaching_bound as smc_reaching_bound
from ._solution import STATUS_NAMES as STATUS_NAMES
from ._solution import Solution as Solution
from ._solution import Status as Status
from ._solution import status_name as status_name
from ._closed_loop import default_solver as default_solver
from ._solvers import AbstractRosenbrock as AbstractRosenbrock
from ._solvers import Rodas4 as Rodas4
from ._solvers import Rodas5 as Rodas5
from ._closed_loop import default_stepsize_controller as default_stepsize_controller
from ._closed_loop import physical_norm as physical_norm
from ._metrics import METRIC_NAMES as METRIC_NAMES
from ._metrics import metrics as metrics
from ._metrics import settling_time as settling_time
