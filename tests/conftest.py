import os
from pathlib import Path

# One persistent XLA compilation cache for the run's processes: the two pytest workers
# and the notebooks' kernels (which inherit the variable) compile many of the same
# closed loops. Set before JAX starts; a user's own JAX_COMPILATION_CACHE_DIR wins.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax-compilation-cache"),
)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

import energyjax  # noqa: E402,F401  (also enables x64)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
