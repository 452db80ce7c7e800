"""What every controller provides to the closed loop."""

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp


class AbstractController(eqx.Module):
    """A controller of one plant. It may carry a state `c` of its own (the applied
    voltage under the RLC's energy laws, the droop governor's valve position).

    - `init_state(loop, x0, u0)` returns `c0`.
    - `input_and_rate(t, x, c, loop)` returns the physical input `u` and `c_dot`.

    `loop` is the `ClosedLoop` (plant, load, exogenous input, reference).
    `plant_type`, if not `None`, is the plant class a benchmark is written for.
    """

    plant_type: ClassVar[type | None] = None
    uses_energy_map: ClassVar[bool] = False

    @abc.abstractmethod
    def init_state(self, loop, x0, u0): ...

    @abc.abstractmethod
    def input_and_rate(self, t, x, c, loop): ...


def no_state():
    return jnp.zeros((0,))
