"""The layering: energyjax (the library) <- energyjax.tuning <- energyjax.experiments
(studies, presets, CLI) <- benchmarks. No import runs back up, and only `energyjax`
is installed at the top level of site-packages."""

import ast
import json
import re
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
    # scripts, run from anywhere: the installed package's names only
    "benchmarks": ("benchmarks", ("experiments", "tuning", "tests")),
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
    from energyjax.io import dumps, provenance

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


# inside energyjax.network, imports run one way too: the model <- the solve <- the
# metrics; the cases build models (module -> the package's modules it may import)
NETWORK_LAYERS = {"_model": (), "_solve": ("_model",), "_metrics": ("_model", "_solve"),
                  "_cases": ("_model",), "_stability": (),
                  "_scenarios": ("_model",)}


def test_the_network_package_imports_run_one_way():
    folder = ROOT / "energyjax" / "network"
    assert {p.stem for p in folder.glob("_*.py")} - {"__init__"} == set(NETWORK_LAYERS)
    bad = []
    for stem, allowed in NETWORK_LAYERS.items():
        for name in _imports(folder / f"{stem}.py", "energyjax.network"):
            inside = name == "energyjax.network" or name.startswith("energyjax.network.")
            if inside and name.removeprefix("energyjax.network.") not in allowed:
                bad.append(f"energyjax/network/{stem}.py imports {name}")
    assert not bad, "\n".join(bad)


# -- the layers above the library use its public names only ----------------------------

# a private module or name of energyjax (`_x`; dunders such as `__version__` are public)
_PRIVATE = re.compile(r"energyjax(\.[A-Za-z]\w*)*\._(?!_)\w*")
# an import line of text that is not Python as a whole (a script template in a string)
_PRIVATE_LINE = re.compile(r"^\s*(?:from|import)\s+(energyjax(?:\.\w+)*\._(?!_)\w*)"
                           r"|^\s*from\s+(energyjax(?:\.\w+)*)\s+import\s+"
                           r"\(?\s*(_(?!_)\w*)", re.M)


def private_imports(source: str) -> list[str]:
    """The private parts of energyjax that `source` imports by absolute name: modules
    `energyjax._x` or `energyjax.y._x`, names `from energyjax import _x`; also in the
    scripts it holds as strings (what a benchmark hands to a subprocess)."""
    try:
        tree = ast.parse(source)
    except SyntaxError:  # not Python as a whole: its import lines
        return sorted({m.group(1) or f"{m.group(2)}.{m.group(3)}"
                       for m in _PRIVATE_LINE.finditer(source)})
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names = ([node.module] if _PRIVATE.match(node.module)
                     else [f"{node.module}.{a.name}" for a in node.names])
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and "import" in node.value and "\n" in node.value):
            names = private_imports(node.value)
        else:
            continue
        found.update(n for n in names if _PRIVATE.match(n))
    return sorted(found)


def _notebook_source(path: Path) -> str:
    """A notebook's code cells as one text, IPython's `%` and `!` lines left out."""
    cells = json.loads(path.read_text())["cells"]
    return "\n".join(line for c in cells if c["cell_type"] == "code"
                     for line in "".join(c["source"]).splitlines()
                     if not line.lstrip().startswith(("%", "!")))


def test_private_imports_are_found():
    bad = {
        "from energyjax._io import dumps": ["energyjax._io"],
        "import energyjax._closed_loop as cl": ["energyjax._closed_loop"],
        "def f():\n    from energyjax._sparse import sparse_solve\n": ["energyjax._sparse"],
        "from energyjax import _solution, io": ["energyjax._solution"],
        "from energyjax.network._model import Network": ["energyjax.network._model"],
        "import energyjax.tuning._optimise": ["energyjax.tuning._optimise"],
        'CHILD = """\nimport sys\nfrom energyjax._io import dumps\n"""': ["energyjax._io"],
        # a template, not Python itself
        'CHILD = """\nn = {n}\nprint({root!r})\nfrom energyjax import _io\n"""':
            ["energyjax._io"],
    }
    for source, expected in bad.items():
        assert private_imports(source) == expected, source
    good = ("import energyjax as ej\nfrom energyjax import __version__, tuning as tn\n"
            "from energyjax.io import dumps\nfrom energyjax.experiments import report\n"
            "from . import _costs\nfrom ._problem import GainMap\n"
            '"""Units as\n`energyjax._solution.quantity_units` gives; import them."""\n'
            "import _thread\nfrom numpy import _core\n")
    assert private_imports(good) == []


@pytest.mark.parametrize("folder", ["tuning", "experiments", "benchmarks", "notebooks"])
def test_the_layers_above_the_library_import_no_private_module(folder):
    if folder == "notebooks":
        sources = [(p, _notebook_source(p))
                   for p in sorted((ROOT / folder).glob("*.ipynb"))]
    else:
        sources = [(p, p.read_text()) for p in sorted((ROOT / folder).rglob("*.py"))]
    assert sources
    bad = [f"{path.relative_to(ROOT)} imports {name}" for path, source in sources
           for name in private_imports(source)]
    assert not bad, "\n".join(bad)


def mentions_sys_path(text: str) -> bool:
    """Whether `text` names `sys.path` (a benchmark that edits it may run other code
    than the installed package)."""
    return re.search(r"\bsys\s*\.\s*path\b", text) is not None


def test_benchmarks_do_not_touch_sys_path():
    assert mentions_sys_path("import sys\nsys.path.insert(0, '..')\n")
    assert mentions_sys_path('CHILD = "sys.path.append({root!r})"')
    assert not mentions_sys_path("import sys, os\nprint(sys.argv, os.path.join('a'))\n")
    bad = []
    for path in sorted((ROOT / "benchmarks").rglob("*")):
        try:
            text = path.read_text() if path.is_file() else ""
        except UnicodeDecodeError:  # a figure
            continue
        if mentions_sys_path(text):
            bad.append(str(path.relative_to(ROOT)))
    assert not bad, ("these files in benchmarks/ name sys.path (benchmarks import the "
                     "installed package):\n" + "\n".join(bad))
