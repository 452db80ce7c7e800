"""energyjax: energy-space modelling and control of power-system components in JAX.

The public names below are re-exported from the private modules that define them and
loaded on first use (PEP 562), so that `import energyjax` and the `energyjax` command's
`--help` do not import JAX. Static tools see them through the `TYPE_CHECKING` imports.
"""

import importlib
import importlib.metadata
import os
import sys
from typing import TYPE_CHECKING

try:
    __version__ = importlib.metadata.version("energyjax")
except importlib.metadata.PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0+unknown"

# energyjax is a float64 library: the closed loops are stiff and the energy
# identities are checked to round-off. Importing it turns on JAX's 64-bit mode, now if
# JAX is already imported, else when it is (JAX reads JAX_ENABLE_X64 at import).
if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ["JAX_ENABLE_X64"] = "1"

#: public name -> the private module that defines it
_EXPORTS = {
    name: module
    for module, names in {
        "_energy": (
            "EnergyState", "PortPower", "energy_rates", "lift", "port_power",
            "stored_energy",
        ),
        "_energy_model": ("energy_matrices", "energy_model"),
        "_loads": (
            "AbstractLoad", "ConstantLoad", "Ramp", "SigmoidStep", "Sinusoid", "SumLoad",
        ),
        "_plants": ("AbstractPlant", "InverterRLC", "SynchronousGenerator"),
        "_check": ("IdentityCheck", "PlantCheck", "check_plant"),
        "_validation": (
            "check_finite", "check_nonnegative", "check_positive", "check_scalar",
        ),
        "_closed_loop": (
            "ClosedLoop", "default_solver", "default_stepsize_controller", "physical_norm",
        ),
        "_simulate": ("simulate",),
        "_controllers": (
            "AbstractController", "AbstractEnergyController", "AbstractSwitch", "Tunable",
            "BraytonMoser", "ControlQuantities", "DroopGovernor", "ExactSign",
            "FeedbackLinearization", "IntegralAction", "Proportional", "SaturationSwitch",
            "SlidingMode", "TanhSwitch", "VoltageDroop",
        ),
        "_batch": (
            "AbstractBatching", "ChunkStore", "Chunks", "DEFAULT_CHUNK_SIZE", "DEFAULT_LANES",
            "Pooled", "StoreError", "chunk_function", "chunked_vmap", "run_chunks",
        ),
        "_theorems": ("converged", "fblc_condition", "smc_reaching_bound"),
        "_solution": ("STATUS_NAMES", "Solution", "Status", "quantity_units",
                      "state_labels", "status_name"),
        "_solvers": ("AbstractRosenbrock", "Rodas3P", "Rodas4", "Rodas5"),
        "_sensitivity": ("ForwardSensitivity",),
        "_sparse": ("JacobianSparsity", "jacobian_sparsity"),
        "_metrics": ("METRIC_NAMES", "Specification", "metrics", "settling_time"),
        "_linearize": ("LinearModel", "linearize"),
        "_limits": ("Limits",),
        "_handover": ("Handover",),
        "_digital": ("Digital", "MeasurementNoise"),
        "_sampled": ("SampledModes", "sampled_modes"),
        "_loop_gain": ("LoopGain", "loop_gain"),
        "network._model": ("DrawFilter", "Ideal", "Line", "Network", "NetworkError", "NodeDraw",
                           "Sampled", "Source", "Trip"),
        "network._solve": ("NetworkSolution",),
        "network._metrics": ("network_metrics",),
        "network._stability": ("NetworkModes", "network_modes"),
        "network._scenarios": ("EVENT_KINDS", "NetworkScenarios", "network_scenarios"),
        "network._cases": ("Case33bwOptions", "case33bw", "ring4", "synthetic_network"),
    }.items()
    for name in names
}


#: public subpackages and modules, imported on first use as `energyjax.<name>`
_SUBMODULES = ("experiments", "io", "network", "tuning")


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'energyjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS) | set(_SUBMODULES))


__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .network._model import DrawFilter as DrawFilter
    from .network._model import Ideal as Ideal
    from .network._model import Line as Line
    from .network._model import Network as Network
    from .network._model import NetworkError as NetworkError
    from .network._model import NodeDraw as NodeDraw
    from .network._model import Sampled as Sampled
    from .network._model import Source as Source
    from .network._model import Trip as Trip
    from .network._solve import NetworkSolution as NetworkSolution
    from .network._metrics import network_metrics as network_metrics
    from .network._stability import NetworkModes as NetworkModes
    from .network._stability import network_modes as network_modes
    from .network._scenarios import EVENT_KINDS as EVENT_KINDS
    from .network._scenarios import NetworkScenarios as NetworkScenarios
    from .network._scenarios import network_scenarios as network_scenarios
    from .network._cases import Case33bwOptions as Case33bwOptions
    from .network._cases import case33bw as case33bw
    from .network._cases import ring4 as ring4
    from .network._cases import synthetic_network as synthetic_network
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
    from ._simulate import simulate as simulate
    from ._controllers import AbstractController as AbstractController
    from ._controllers import Tunable as Tunable
    from ._controllers import AbstractEnergyController as AbstractEnergyController
    from ._controllers import AbstractSwitch as AbstractSwitch
    from ._controllers import BraytonMoser as BraytonMoser
    from ._controllers import ControlQuantities as ControlQuantities
    from ._controllers import DroopGovernor as DroopGovernor
    from ._controllers import ExactSign as ExactSign
    from ._controllers import FeedbackLinearization as FeedbackLinearization
    from ._controllers import IntegralAction as IntegralAction
    from ._controllers import Proportional as Proportional
    from ._controllers import SaturationSwitch as SaturationSwitch
    from ._controllers import SlidingMode as SlidingMode
    from ._controllers import TanhSwitch as TanhSwitch
    from ._controllers import VoltageDroop as VoltageDroop
    from ._batch import DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE
    from ._batch import DEFAULT_LANES as DEFAULT_LANES
    from ._batch import AbstractBatching as AbstractBatching
    from ._batch import Chunks as Chunks
    from ._batch import Pooled as Pooled
    from ._batch import chunked_vmap as chunked_vmap
    from ._batch import ChunkStore as ChunkStore
    from ._batch import StoreError as StoreError
    from ._batch import chunk_function as chunk_function
    from ._theorems import converged as converged
    from ._theorems import fblc_condition as fblc_condition
    from ._batch import run_chunks as run_chunks
    from ._theorems import smc_reaching_bound as smc_reaching_bound
    from ._solution import STATUS_NAMES as STATUS_NAMES
    from ._solution import Solution as Solution
    from ._solution import Status as Status
    from ._solution import quantity_units as quantity_units
    from ._solution import state_labels as state_labels
    from ._solution import status_name as status_name
    from ._closed_loop import default_solver as default_solver
    from ._solvers import AbstractRosenbrock as AbstractRosenbrock
    from ._solvers import Rodas3P as Rodas3P
    from ._solvers import Rodas4 as Rodas4
    from ._solvers import Rodas5 as Rodas5
    from ._sensitivity import ForwardSensitivity as ForwardSensitivity
    from ._sparse import JacobianSparsity as JacobianSparsity
    from ._sparse import jacobian_sparsity as jacobian_sparsity
    from ._closed_loop import default_stepsize_controller as default_stepsize_controller
    from ._closed_loop import physical_norm as physical_norm
    from ._metrics import METRIC_NAMES as METRIC_NAMES
    from ._metrics import Specification as Specification
    from ._metrics import metrics as metrics
    from ._metrics import settling_time as settling_time
    from ._limits import Limits as Limits
    from ._handover import Handover as Handover
    from ._digital import Digital as Digital
    from ._digital import MeasurementNoise as MeasurementNoise
    from ._sampled import SampledModes as SampledModes
    from ._sampled import sampled_modes as sampled_modes
    from ._loop_gain import LoopGain as LoopGain
    from ._loop_gain import loop_gain as loop_gain
    from ._linearize import LinearModel as LinearModel
    from ._linearize import linearize as linearize
