"""The docs' numbers: every marked table and value of README.md and docs/*.md equals what
docs/pages.py renders from docs/results/*.json, every result file is strict JSON that names
its command and commit, and every relative link and image of the pages resolves."""
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = sorted((ROOT / "docs" / "results").glob("*.json"))


def _pages():
    spec = importlib.util.spec_from_file_location("docs_pages", ROOT / "docs" / "pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


pages = _pages()


def _strict(value):
    raise ValueError(f"not strict JSON: {value}")


def test_there_are_result_files():
    assert len(RESULTS) >= 5


@pytest.mark.parametrize("path", RESULTS, ids=lambda p: p.name)
def test_result_file_is_strict_json_with_its_provenance(path):
    data = json.loads(path.read_text(), parse_constant=_strict)  # NaN, Infinity refused
    assert "commit" in data
    if data.get("recorded"):
        assert data["source"]
    else:  # a run's extract, or a table derived from runs by the command it names
        assert data["command"] and data["commit"] and (data.get("algorithms") or (data["header"] and data["rows"]))


@pytest.mark.parametrize("page", pages.PAGES)
def test_every_marked_number_equals_the_result_files(page):
    text = (ROOT / page).read_text()
    assert pages.render(text) == text, (
        f"{page} differs from what docs/results gives: run `python docs/pages.py`, or fix the result file")


def test_every_page_has_markers_and_every_marker_a_renderer():
    for page in pages.PAGES:
        for kind, name in pages.markers((ROOT / page).read_text()):
            if kind == "table":
                assert name in pages.TABLES, (page, name)
            elif kind == "help":
                assert name in pages.COMMANDS, (page, name)
            else:
                pages.render_value(name)  # raises for an unknown value
    assert {n for _, n in pages.markers((ROOT / "README.md").read_text())} >= {"arm"}
    assert {n for k, n in pages.markers((ROOT / "docs" / "cli.md").read_text()) if k == "help"} == set(pages.COMMANDS)


def test_a_hand_edited_number_is_caught():
    text = (ROOT / "README.md").read_text()
    start = text.index("<!-- table: arm -->")
    digit = re.compile(r"\d").search(text, text.index("| pepper |", start))
    edited = text[:digit.start()] + str((int(digit.group()) + 1) % 10) + text[digit.end():]
    assert pages.render(edited) == text


def test_check_mode_reports_no_difference():
    assert pages.main(["--check"]) == 0


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", pages.PAGES + ["docs/speed.md", "CHANGELOG.md"])
def test_relative_links_and_images_resolve(page):
    path = ROOT / page
    for target in LINK.findall(path.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        file = target.split("#", 1)[0]
        assert (path.parent / file).exists(), f"{page}: {target} does not resolve"


def test_the_readmes_test_command_installs_what_ci_installs():
    """The README's test line and ``.ci/run`` install the same torch and the same extras."""
    ci = (ROOT / ".ci" / "run").read_text()
    (line,) = [x for x in (ROOT / "README.md").read_text().splitlines() if x.endswith("# the tests")]
    extras = lambda text: re.findall(r'-e "\.\[([^\]]*)\]"', text)  # noqa: E731
    assert extras(line) == extras(ci) and len(extras(ci)) == 1
    assert '"torch==2.13.0"' in ci and "torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu" in line
