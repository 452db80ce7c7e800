"""What every controller provides to the closed loop."""

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp


class Tunable(NamedTuple):
    """A field of a controller that tuning changes: its `name`, its `unit` and the
    default `bounds` `(lower, upper)` of a search (a study may narrow or widen them)."""

    name: str
    unit: str
    bounds: tuple[float, float]


class AbstractController(eqx.Module):
    """A controller of one plant. It may carry a state `c` of its own (the applied
    voltage under the RLC's energy laws, the droop governor's valve position).

    - `init_state(loop, x0, u0)` returns `c0`.
    - `input_and_rate(t, x, c, loop)` returns the physical input `u` and `c_dot`.

    `loop` is the `ClosedLoop` (plant, load, exogenous input, reference).
    `plant_type`, if not `None`, is the plant class a benchmark is written for.
    `tunable`: the gains tuning changes, in order (`Tunable`: name, unit, default bounds);
    `tunable_names()` gives their names.
    """

    plant_type: ClassVar[type | None] = None
    uses_energy_map: ClassVar[bool] = False
    tunable: ClassVar[tuple[Tunable, ...]] = ()

    @classmethod
    def tunable_names(cls) -> tuple[str, ...]:
        """The names of the `tunable` fields, in order."""
        return tuple(t.name for t in cls.tunable)

    @abc.abstractmethod
    def init_state(self, loop, x0, u0): ...

    @abc.abstractmethod
    def input_and_rate(self, t, x, c, loop): ...


def no_state():
    return jnp.zeros((0,))
