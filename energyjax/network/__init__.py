"""DC networks of components: sources, RL lines, bus capacitors and loads at nodes.

- `_model.py`: the model. `Network` (the graph, its vector field, port powers, node
  balance, energy terms, steady state and sparse solver), its parts `Source`, `Line`,
  `NodeLoads`, `NodeDraw` (what a source's controller receives from its node),
  `DrawFilter` (a low-pass on it), the
  disturbances and communication it is run with (`Trip`, `Ideal`, `Sampled`), and
  `NetworkError` with the checks that raise it.
- `_solve.py`: the solve behind `energyjax.simulate(network, y0, t1, ...)` (ideal or
  sampled communication, trips as jumps, stop conditions on node voltages and map-back
  margins) and its result `NetworkSolution`.
- `_metrics.py`: `network_metrics`, per node and network-wide, from a run.
- `_stability.py`: `network_modes`, the linearised network's modes, the node each lives
  on, and the transient amplification of the node voltages.
- `_scenarios.py`: `NetworkScenarios` and `network_scenarios`, seeded disturbed runs
  (load steps, parameter spread, a trip or an unplug, off-reference starts) shared by
  the Monte Carlo, the benchmarks and the network tuner.
- `_cases.py`: the case library. `ring4`, the Baran-Wu feeder `case33bw` (read through
  pandapower) with its `Case33bwOptions`, and seeded random `synthetic_network`s.

All but `NodeLoads` are also re-exported at the top level (`energyjax.Network`, ...).
"""

from ._cases import Case33bwOptions as Case33bwOptions
from ._cases import case33bw as case33bw
from ._cases import ring4 as ring4
from ._cases import synthetic_network as synthetic_network
from ._metrics import network_metrics as network_metrics
from ._model import DrawFilter as DrawFilter
from ._model import Ideal as Ideal
from ._model import Line as Line
from ._model import Network as Network
from ._model import NetworkError as NetworkError
from ._model import NodeDraw as NodeDraw
from ._model import NodeLoads as NodeLoads
from ._model import Sampled as Sampled
from ._model import Source as Source
from ._model import Trip as Trip
from ._solve import NetworkSolution as NetworkSolution
from ._scenarios import EVENT_KINDS as EVENT_KINDS
from ._scenarios import NetworkScenarios as NetworkScenarios
from ._scenarios import network_scenarios as network_scenarios
from ._stability import NetworkModes as NetworkModes
from ._stability import network_modes as network_modes
