from pathlib import Path

import pytest

from ninjadesc.report.tables import update
from ninjadesc.utils import NinjaError


def test_a_page_without_blocks_or_with_a_missing_source_is_refused_and_left_alone(tmp_path):
    md = tmp_path / "page.md"
    md.write_text("no generated table here\n")
    with pytest.raises(NinjaError, match="no results-table block"):
        update(md)
    text = "<!-- results-table: gone/results.json -->\nold\n<!-- /results-table -->\n"
    md.write_text(text)
    with pytest.raises(NinjaError, match="gone/results.json, which does not exist"):
        update(md)
    assert md.read_text() == text


def test_the_readme_and_results_tables_are_those_of_the_checked_in_results():
    """The README's results table and docs/results.md's are written by `ninjadesc tables` from
    docs/results/cpu-sift.json: a figure typed by hand or left stale after a re-run fails here."""
    root = Path(__file__).resolve().parents[1]
    for md in (root / "README.md", root / "docs" / "results.md"):
        assert update(md, check=True) == [], f"{md.name} is out of date: run `ninjadesc tables {md.name}`"
