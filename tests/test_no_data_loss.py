"""An output the user names is never replaced without --overwrite, and a run never silently
retrained over: each case refuses in one line (exit 2) and leaves the file as it was."""

import pytest
from click.testing import CliRunner
from conftest import write_run

from ninjadesc.cli import cli


@pytest.fixture
def handmade_run(tmp_path):
    """A run folder as training writes it (config + NinjaNet weights), without the training."""
    return write_run(tmp_path / "run")


def _refused(r, what="exists"):
    assert r.exit_code == 2 and what in r.output and "Traceback" not in r.output, r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1, r.output


def test_extract_convert_and_export_keep_an_existing_out(photo_sets, handmade_run, tmp_path):
    runner = CliRunner()
    mine = tmp_path / "mine.h5"
    mine.write_bytes(b"a user's file")
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(mine)])
    _refused(r)
    assert mine.read_bytes() == b"a user's file"
    feats = tmp_path / "sift.h5"
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(feats)])
    assert r.exit_code == 0, r.output
    before = feats.read_bytes()
    for args in (["convert", "--run", str(handmade_run), "--features", str(feats), "--out", str(mine)],
                 ["export", "--run", str(handmade_run), "--out", str(mine)]):
        _refused(runner.invoke(cli, args))
        assert mine.read_bytes() == b"a user's file", args[0]
    # its own input, even with --overwrite: the base descriptors would be gone
    r = runner.invoke(cli, ["convert", "--run", str(handmade_run), "--features", str(feats), "--out", str(feats),
                            "--overwrite"])
    _refused(r, "being converted")
    assert feats.read_bytes() == before
    r = runner.invoke(cli, ["extract", "--images", str(photo_sets["test"]), "--base", "sift", "--preset", "tiny",
                            "--out", str(mine), "--overwrite"])
    assert r.exit_code == 0 and mine.read_bytes() != b"a user's file"  # asked for: replaced


def test_train_refuses_a_folder_that_holds_a_run(photo_sets, handmade_run):
    weights = (handmade_run / "ninjanet.safetensors").read_bytes()
    r = CliRunner().invoke(cli, ["train", "--train-images", str(photo_sets["train"]), "--val-images",
                                 str(photo_sets["val"]), "--preset", "tiny", "--out", str(handmade_run)])
    _refused(r, "holds a training run")
    assert (handmade_run / "ninjanet.safetensors").read_bytes() == weights
    assert "--resume" in r.output and "--overwrite" in r.output
