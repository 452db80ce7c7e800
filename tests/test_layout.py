"""The layering: energyjax (the library) <- energyjax.tuning <- energyjax.experiments
(studies, presets, CLI) <- benchmarks. No import runs back up, and only `energyjax`
is installed at the top level of site-packages."""

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# folder -> (the package it installs as, the packages it must not import)
LAYERS = {
    "energyjax": ("energyjax", ("energyjax.tuning", "energyjax.experiments", "tuning",
                                "experiments", "benchmarks")),
    "tuning": ("energyjax.tuning", ("energyjax.experiments", "experiments", "tuning",
                                    "benchmarks")),
    "experiments": ("energyjax.experiments", ("experiments", "tuning", "benchmarks")),
}


def _imports(path: Path, package: str):
    """Absolute names of the modules `path` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    parts = package.split(".")
    if path.name != "__init__.py":
        parts = parts + [path.stem]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts[: len(parts) - node.level]
                yield ".".join(base + ([node.module] if node.module else []))
            else:
                yield node.module


def _modules(folder):
    for path in sorted((ROOT / folder).rglob("*.py")):
        sub = path.parent.relative_to(ROOT / folder).parts
        yield path, ".".join((LAYERS[folder][0],) + sub)


@pytest.mark.parametrize("folder", list(LAYERS))
def test_no_import_runs_back_up(folder):
    _, forbidden = LAYERS[folder]
    bad = []
    for path, package in _modules(folder):
        for name in _imports(path, package):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_only_energyjax_is_installed_at_the_top_level():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = config["tool"]["setuptools"]["packages"]
    assert all(p == "energyjax" or p.startswith("energyjax.") for p in packages), packages
    mapped = config["tool"]["setuptools"]["package-dir"]
    assert mapped == {"energyjax.tuning": "tuning", "energyjax.experiments": "experiments"}
    assert config["project"]["scripts"]["energyjax"] == "energyjax.experiments.cli:main"
    # every package folder is listed (a new subpackage must be added to pyproject)
    found = {".".join(("energyjax",) + p.parent.relative_to(ROOT / "energyjax").parts)
             for p in (ROOT / "energyjax").rglob("__init__.py")}
    assert found <= set(packages), found - set(packages)


def test_results_record_versions_and_the_commit():
    import subprocess

    import energyjax as ej
    from energyjax._io import dumps, provenance

    p = provenance()
    assert p["versions"]["energyjax"] == ej.__version__
    assert all(p["versions"][k] for k in ("jax", "diffrax", "equinox", "optimistix"))
    assert p["x64"] is True
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True)
    if head.returncode == 0:  # a checkout (CI clones one)
        assert p["git_commit"] == head.stdout.strip() and isinstance(p["git_dirty"], bool)
    dumps(p)  # strict JSON


def _type_checking_imports():
    tree = ast.parse((ROOT / "energyjax" / "__init__.py").read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If)
                 and isinstance(n.test, ast.Name) and n.test.id == "TYPE_CHECKING")
    eager = [n for n in tree.body if isinstance(n, ast.ImportFrom) and n.level]
    names = {a.asname: n.module for n in block.body for a in n.names}
    return names, eager


def test_the_lazy_exports_are_the_static_ones_and_all_resolve():
    import energyjax as ej

    names, eager = _type_checking_imports()
    assert not eager, "energyjax/__init__.py imports a private module eagerly"
    assert names == ej._EXPORTS
    for name in ej._EXPORTS:
        assert getattr(ej, name) is not None
    assert set(ej.__all__) == set(names) and set(names) <= set(dir(ej))
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        ej.not_a_name  # noqa: B018


def test_import_and_cli_help_do_not_import_jax():
    import subprocess
    import sys

    code = ("import sys\nimport energyjax\nassert 'jax' not in sys.modules\n"
            "from energyjax.experiments.cli import main\n"
            "for args in (['--help'], ['--version'], ['montecarlo', '--help']):\n"
            "    try:\n        main(args)\n    except SystemExit as e:\n"
            "        assert e.code == 0, e.code\n"
            "assert 'jax' not in sys.modules, 'the CLI imported JAX for --help'\n"
            "import energyjax as ej, jax.numpy as jnp\n"
            "assert jnp.ones(1).dtype == jnp.float64\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
