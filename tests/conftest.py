import jax
import pytest

jax.config.update("jax_enable_x64", True)

import energyjax  # noqa: E402,F401  (also enables x64)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


def pytest_collection_modifyitems(config, items):
    """Longest first, so that neither of the CI's two workers idles at the end waiting for
    the other's last long test: the notebooks, then the tests marked slow, then the rest,
    each group in its collection order (the same order on every xdist worker)."""

    def rank(item):
        if item.nodeid.startswith("tests/test_notebooks.py::test_notebook_executes"):
            return 0
        return 1 if item.get_closest_marker("slow") else 2

    items[:] = sorted(items, key=rank)
