import importlib.metadata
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

# XLA's CPU backend with its older (LLVM IR) fusion emitters: on the closed-loop solves it
# compiles in about two thirds of the time of the default (MLIR) emitters and the
# programs run as fast or faster (`benchmarks/xla_emitters.py`, both settings in each
# round; the figures are in docs/tests.md), and
# the suite is almost all compiling: with it, a fresh clone's .ci/run took 20 min of CPU,
# not 31. Set only for the jaxlib it was measured on, since XLA
# aborts on a flag it does not know; a user's own XLA_FLAGS naming it wins.
if importlib.metadata.version("jaxlib").startswith("0.10.") and (
        "xla_cpu_use_fusion_emitters" not in os.environ.get("XLA_FLAGS", "")):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false").strip()


def pytest_collection_modifyitems(config, items):
    """The notebooks first, the longest first: started last, one of them would run
    alone on one worker at the end of the run."""
    order = ["06_network", "04_smc_switching", "03_parameter_sensitivity",
             "05_robustness", "02_gain_sensitivity", "01_quickstart"]

    def rank(item):
        if item.originalname == "test_notebook_executes_and_is_committed_with_outputs":
            stem = item.callspec.id
            return order.index(stem) if stem in order else len(order)
        return len(order) + 1

    items.sort(key=rank)  # stable: the rest keep their order


import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

import energyjax  # noqa: E402,F401  (also enables x64)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)
