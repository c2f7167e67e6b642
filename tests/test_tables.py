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


def test_a_label_after_the_source_names_the_ninjadesc_row(tmp_path):
    """``<!-- results-table: PATH=LABEL -->``: the NinjaDesc row is called LABEL (a bench that trained
    its row calls it "the default"); the rest of the table is the same."""
    src = Path(__file__).resolve().parents[1] / "docs" / "results" / "cpu-sift-psi5-mu1.json"
    md = tmp_path / "page.md"
    plain, labelled = (f"<!-- results-table: {src}{lab} -->\n<!-- /results-table -->\n"
                       for lab in ("", "=the default, packaged as `pretrained:sift`"))
    tables = []
    for text in (plain, labelled):
        md.write_text(text)
        assert update(md) == [text.split(": ", 1)[1].split(" -->")[0]]
        tables.append(md.read_text().split("\n", 1)[1])
    assert "**NinjaDesc, `runs/screen_psi5_mu1` (λ = 10)**" in tables[0]
    assert "**NinjaDesc, the default, packaged as `pretrained:sift` (λ = 10)**" in tables[1]
    changed = [(a, b) for a, b in zip(tables[0].splitlines(), tables[1].splitlines()) if a != b]
    assert len(changed) == 1 and changed[0][0].startswith("| **NinjaDesc, ")  # that row's name alone


def test_the_readme_and_results_tables_are_those_of_the_checked_in_results():
    """The README's results table and docs/results.md's are written by `ninjadesc tables` from
    docs/results/: a figure typed by hand or left stale after a re-run fails here."""
    root = Path(__file__).resolve().parents[1]
    for md in (root / "README.md", root / "docs" / "results.md"):
        assert update(md, check=True) == [], f"{md.name} is out of date: run `ninjadesc tables {md.name}`"


def test_the_baseline_sentence_names_who_is_ahead_only_on_both_axes():
    """The sentence under a table with subspace rows: within a point of MMA@3 (% of raw) the utility is
    matched and the worst case decides (a tie where the intervals overlap); further apart one method is
    ahead only where it is at least as good on both axes, otherwise the two trade, and it says so."""
    from ninjadesc.report.tables import _against_baseline

    def row(gap, ci, mma_change, m=None):
        return {"worst_case": {"gap_closed": gap, "ci": ci}, "mma@3_change_pct": mma_change,
                **({"subspace_dim": m} if m else {})}

    ninja = row(35.0, [33.0, 37.0], -2.4)
    ahead = _against_baseline(ninja, row(20.0, [18.0, 22.0], -40.0, 2))
    assert ahead.startswith("NinjaDesc is ahead of the m = 2 subspaces on both axes (NinjaDesc 35 % [33, 37] against 20 %")
    assert "97.6 % against 60.0 %" in ahead and "overlap" not in ahead
    behind = _against_baseline(ninja, row(36.0, [34.0, 38.0], 0.0, 4))
    assert behind.startswith("The m = 4 subspaces are ahead of NinjaDesc") and "intervals overlap" in behind
    trade = _against_baseline(ninja, row(60.0, [55.0, 65.0], -40.0, 4))
    assert "neither is ahead" in trade and "the m = 4 subspaces hide more and match less" in trade
    matched = _against_baseline(ninja, row(52.0, [50.0, 54.0], -2.6, 4))  # 0.2 points of MMA@3 apart
    assert matched.startswith("At matched utility the m = 4 subspaces hide more (NinjaDesc 35 % [33, 37] against 52 %")
    tie = _against_baseline(ninja, row(33.0, [31.0, 34.0], -2.1, 2))
    assert tie.startswith("At matched utility neither NinjaDesc nor the m = 2 subspaces hide more")
    assert "lack a worst case" in _against_baseline(ninja, row(None, None, -40.0, 2))


def _bench_results(model=None, lam_rows=(), sub_rows=()):
    """A bench's results.json reduced to what the frontier reads: rows with MMA@3 change and a worst case."""
    rows = {"raw": {"ssim": 0.5}}
    for lam, mma, worst, direct in lam_rows:
        rows[f"lam_{lam:g}"] = {"lambda": lam, "mma@3_change_pct": mma - 100.0, "gap_closed_pct": direct,
                                "gap_closed_ci_pct": [direct - 2, direct + 2],
                                "worst_case": {"attack": "inverse-mlp", "gap_closed": worst, "ci": [worst - 1, worst + 1]}}
    for m, mma, worst in sub_rows:
        rows[f"subspace_m{m}"] = {"subspace_dim": m, "mma@3_change_pct": mma - 100.0, "gap_closed_pct": worst,
                                  "worst_case": {"attack": "nearest", "gap_closed": worst, "ci": None}}
    rows["lam_0"] = {"lambda": 0.0, "mma@3_change_pct": None, "worst_case": None}  # no utility: not a point
    return {"model": model, "bases": {"sift": {"rows": rows}}}


def test_the_frontier_draws_the_noise_baseline_as_its_own_points(tmp_path):
    import json

    from ninjadesc.report.frontier import collect, frontier_plot

    res = _bench_results(None, [(10.0, 97.6, 16.6, 71.3)])
    res["bases"]["sift"]["rows"]["noise_0.25"] = {"noise_sigma": 0.25, "mma@3_change_pct": -4.0, "gap_closed_pct": 40.0,
                                                  "worst_case": {"attack": "direct", "gap_closed": 38.0, "ci": [35, 41]}}
    f = tmp_path / "r.json"
    f.write_text(json.dumps(res))
    pts = collect([f, f])  # the same bench twice: its baseline rows once, its NinjaDesc rows each time
    assert [(p["label"], p["kind"]) for p in pts] == [("sift λ = 10", "ninjadesc"), ("sift + noise σ = 0.25", "noise"),
                                                      ("sift λ = 10", "ninjadesc")]
    assert frontier_plot(pts, tmp_path / "f.png").stat().st_size > 10_000


def test_the_frontier_puts_every_benchs_rows_in_one_figure_once(tmp_path):
    import json

    from click.testing import CliRunner
    from PIL import Image

    from ninjadesc.cli import cli
    from ninjadesc.report.frontier import collect, frontier_table

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    packaged = _bench_results("pretrained:sift", [(10.0, 97.6, 16.6, 71.3)], [(2, 97.9, 32.9)])
    # bench --faces: the row's faces are its worst attack's (the learned inverse's 10 of 11 here)
    packaged["faces"] = {"raw:sift": {"face_detect_rate": 1.0, "n_images": 11, "n_with_face": 11},
                         "sift lam_10": {"face_detect_rate": 0.0, "n_images": 11, "n_with_face": 11},
                         "sift lam_10 (inverse-mlp)": {"face_detect_rate": 10 / 11, "n_images": 11, "n_with_face": 11},
                         "sift lam_100 (inverse-mlp)": {"face_detect_rate": 1.0, "n_images": 11, "n_with_face": 11}}
    a.write_text(json.dumps(packaged))
    b.write_text(json.dumps(_bench_results(None, [(10.0, 98.3, 29.4, 82.0), (100.0, 90.0, 40.0, 85.0)],
                                           [(2, 97.9, 32.9)])))
    pts = collect([a, b], ["packaged"])
    assert [p["label"] for p in pts] == ["packaged", "sift subspaces m = 2", "sift λ = 10", "sift λ = 100"]
    assert pts[0]["mma3_pct"] == pytest.approx(97.6) and pts[0]["worst"] == 16.6 and pts[0]["direct"] == 71.3
    assert pts[0]["worst_ci"] == pytest.approx([15.6, 17.6]) and pts[0]["worst_attack"] == "inverse-mlp"
    table = frontier_table(pts)
    assert table.index("sift λ = 100") < table.index("sift subspaces") < table.index("packaged")  # most private first
    assert pts[0]["faces"] == (10, 11) and pts[1]["faces"] is None and pts[2]["faces"] is None
    assert "| packaged | 17 % [16, 18] (inverse-mlp) | 71 % [69, 73] | 97.6 % | 10 of 11 |" in table
    assert "| sift λ = 10 | 29 % [28, 30] (inverse-mlp) | 82 % [80, 84] | 98.3 % | – |" in table
    r = CliRunner().invoke(cli, ["frontier", str(a), str(b), "--label", "packaged", "--out", str(tmp_path / "f.png")])
    assert r.exit_code == 0, r.output
    assert table in r.output and Image.open(tmp_path / "f.png").size[0] > 500
    with pytest.raises(NinjaError, match="2 labels for 1 results files"):
        collect([a], ["x", "y"])
    empty = tmp_path / "e.json"
    empty.write_text(json.dumps(_bench_results()))
    with pytest.raises(NinjaError, match="no row with both a worst case and MMA@3"):
        collect([empty])


def test_a_frontier_block_is_written_from_its_results_files(tmp_path):
    """``<!-- frontier-table: a.json=LABEL; b.json -->``: `ninjadesc tables` writes the frontier table
    of those benches between the marks (labels optional), and --check finds it stale after a change."""
    import json

    from ninjadesc.report.frontier import collect, frontier_table

    (tmp_path / "r").mkdir()
    a, b = tmp_path / "r" / "a.json", tmp_path / "r" / "b.json"
    a.write_text(json.dumps(_bench_results("pretrained:sift", [(10.0, 97.6, 16.6, 71.3)])))
    b.write_text(json.dumps(_bench_results(None, [(10.0, 98.3, 29.4, 82.0)])))
    md = tmp_path / "page.md"
    md.write_text("intro\n<!-- frontier-table: r/a.json=packaged ; r/b.json -->\nold\n<!-- /frontier-table -->\nend\n")
    assert update(md) == ["r/a.json=packaged ; r/b.json"]
    want = frontier_table(collect([a, b], ["packaged", None]))
    assert f"<!-- frontier-table: r/a.json=packaged ; r/b.json -->\n{want}<!-- /frontier-table -->" in md.read_text()
    assert "| packaged |" in want and "| sift λ = 10 |" in want and md.read_text().endswith("end\n")
    assert update(md, check=True) == []
    b.write_text(json.dumps(_bench_results(None, [(10.0, 98.3, 31.0, 82.0)])))
    assert update(md, check=True) == ["r/a.json=packaged ; r/b.json"]
