import jax
import pytest

jax.config.update("jax_enable_x64", True)

import energyjax  # noqa: E402,F401  (also enables x64)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
