import os
from pathlib import Path

# One persistent XLA compilation cache for the run's processes: the two pytest workers
# and the notebooks' kernels (which inherit the variable) compile many of the same
# closed loops. Set before JAX starts; a user's own JAX_COMPILATION_CACHE_DIR wins.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache"),
)

# diffrax's argument checks (`eqx.error_if`: dt0's sign, ts increasing) are host callbacks,
# and XLA's persistent cache does not store a program that holds one: with them raising,
# no closed loop's compiled solve was ever reused across the workers and notebooks. Here
# they give NaN instead; `simulate` checks the same arguments itself before tracing
# (tests/test_closed_loop.py, test_front_door.py), so no test depends on them raising.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

import energyjax  # noqa: E402,F401  (also enables x64)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
