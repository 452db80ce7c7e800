"""The user pages say what the results files say (`benchmarks/pages.py`), and name no issue
numbers."""

import ast
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("pages", ROOT / "benchmarks" / "pages.py")
pages = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pages)

WP = "work_precision_pooled.json+work_precision_pooled_2.json"
#: the work-precision runs with each tool in its leanest form
LEAN = "work_precision_lean.json+work_precision_lean_2.json"


def test_every_marked_figure_agrees_with_its_results_file():
    assert pages.check() == []


def test_the_pages_carry_the_headline_figures():
    marked = {
        (m["source"], m["key"])
        for path in pages.pages()
        for m in pages.MARKER.finditer(path.read_text(encoding="utf-8"))
    }
    for key in (
        "casadi_ratio_default",
        "lsoda_ratio_default",
    ):
        assert (WP, key) in marked
    for key in (
        "casadilean_ratio_state",
        "casadilean_ratio_default",
        "lsodalean_ratio_state",
        "us_per_step_state",
        "us_per_step_default",
    ):
        assert (LEAN, key) in marked


def test_a_wrong_figure_is_reported_and_rewritten(tmp_path):
    right = pages.compute(WP, "casadi_ratio_default")
    page = tmp_path / "page.md"
    page.write_text(
        "# A page\n\n"
        f"Default: <!-- fig {WP} casadi_ratio_default -->{right}<!-- /fig -->.\n"
        f"Pooled: <!-- fig {WP} casadi_ratio_pooled -->9.9–9.9×<!-- /fig -->.\n",
        encoding="utf-8",
    )
    found = pages.check(paths=[page])
    assert len(found) == 1
    assert ":4:" in found[0] and "casadi_ratio_pooled" in found[0]
    assert (
        "'9.9–9.9×'" in found[0]
        and repr(pages.compute(WP, "casadi_ratio_pooled")) in found[0]
    )

    changed, problems = pages.update(paths=[page])
    assert changed == [page] and problems == []
    assert pages.check(paths=[page]) == []
    assert f"-->{right}<!--" in page.read_text(encoding="utf-8")


def test_the_sites_benchmarks_page_is_benchmarks_md_re_rooted(tmp_path):
    """docs/benchmarks.md is made from BENCHMARKS.md, never edited apart: links into
    docs/ re-rooted, plots shown from docs/bench/, other files named; a copy edited by
    hand, or a stale plot, is reported, and `update` mends both."""
    (tmp_path / "docs" / "bench").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "a.png").write_bytes(b"plot")
    (tmp_path / "BENCHMARKS.md").write_text(
        "# Benchmarks\n\nSee [the guide](docs/guides/x.md#y), [HISTORY](benchmarks/HISTORY.md)"
        " and [https](https://example.org).\n\n![a plot](benchmarks/results/a.png)\n",
        encoding="utf-8",
    )
    assert len(pages.site_disagreements(tmp_path)) == 2  # no copy, no plot
    pages.write_site_copy(tmp_path)
    copy = (tmp_path / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    assert copy.startswith(f"# Benchmarks\n\n{pages.SITE_NOTE} See [the guide](guides/x.md#y)")
    assert "HISTORY (`benchmarks/HISTORY.md`)" in copy and "(https://example.org)" in copy
    assert "![a plot](bench/a.png)" in copy
    assert (tmp_path / "docs" / "bench" / "a.png").read_bytes() == b"plot"
    assert pages.site_disagreements(tmp_path) == []
    (tmp_path / "docs" / "benchmarks.md").write_text(copy + "edited\n", encoding="utf-8")
    (tmp_path / "benchmarks" / "results" / "a.png").write_bytes(b"new plot")
    found = pages.site_disagreements(tmp_path)
    assert len(found) == 2 and "docs/benchmarks.md" in found[0] and "a.png" in found[1]


def test_a_figure_that_cannot_be_computed_is_reported(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "A <!-- fig no_such_run.json casadi_ratio_default -->5×<!-- /fig -->, "
        f"b <!-- fig {WP} no_such_figure -->5×<!-- /fig -->.\n",
        encoding="utf-8",
    )
    found = pages.check(paths=[page])
    assert len(found) == 2
    assert "FileNotFoundError" in found[0] and "KeyError" in found[1]


def test_a_marker_that_opens_a_markdown_block_is_reported(tmp_path):
    right = pages.compute(WP, "casadi_ratio_default")
    page = tmp_path / "page.md"
    page.write_text(
        f"Text.\n\n<!-- fig {WP} casadi_ratio_default -->{right}<!-- /fig --> on.\n",
        encoding="utf-8",
    )
    found = pages.check(paths=[page])
    assert len(found) == 1 and "opens a Markdown block" in found[0]


@pytest.mark.parametrize(
    "name",
    [
        "work_precision.json",
        "work_precision_2.json",
        "work_precision_pooled.json",
        "work_precision_pooled_2.json",
    ],
)
def test_the_ratios_are_those_work_precision_py_wrote(name):
    # work_precision.py interpolates with numpy and stores its ratios; pages.py recomputes
    # them from the rows with the standard library
    doc = json.loads((ROOT / "benchmarks" / "results" / name).read_text())
    for tool in {q["energyjax"] for q in doc["ratios"]}:
        for peer in {q["peer"] for q in doc["ratios"]}:
            stored = [
                q["ratio"]
                for q in doc["ratios"]
                if q["energyjax"] == tool
                and q["peer"] == peer
                and q["in_target_range"]
                and q["ratio"] is not None
            ]
            assert pages.wp_ratios(doc, tool, peer) == pytest.approx(stored, rel=1e-12)


def test_numbers_are_written_as_the_pages_write_them():
    assert [pages.num(x) for x in (7.746, 5.0, 126.2, 0.5512, 9.96, 1168.0)] == [
        "7.7",
        "5.0",
        "126",
        "0.55",
        "10",
        "1 168",
    ]
    assert pages.span([5.300, 7.302], suffix="×") == "5.3–7.3×"
    assert pages.count(10258) == "10 258" and pages.sci(1.2345e-7) == "1.2e-7"


def test_pages_py_imports_the_standard_library_only():
    tree = ast.parse((ROOT / "benchmarks" / "pages.py").read_text())
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    }
    imported |= {
        node.module.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom)
    }
    assert imported <= {"argparse", "json", "math", "pathlib", "re"}
    assert "sys.path" not in (ROOT / "benchmarks" / "pages.py").read_text()


def test_no_user_page_names_an_issue_number():
    issue = re.compile(r"issue ?#?\d+", re.IGNORECASE)
    found = [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in pages.pages()
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if issue.search(line)
    ]
    assert found == []
