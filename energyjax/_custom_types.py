"""Type aliases used across energyjax (documentation only; checked in tests)."""

from jaxtyping import Array, ArrayLike, Float, Int

Scalar = Float[ArrayLike, ""]
RealScalar = Float[Array, ""]
State = Float[Array, " n"]
IntScalar = Int[Array, ""]
