"""Every command explains itself: a whole one-line summary, an example, help for every option."""

import pytest
from click.testing import CliRunner

from ninjadesc.cli import cli

COMMANDS = sorted(cli.commands)


def test_the_command_list_shows_every_summary_whole():
    out = CliRunner().invoke(cli, ["--help"]).output
    for name in COMMANDS:
        cmd = cli.commands[name]
        line = next((ln for ln in out.splitlines() if ln.strip().startswith(name + " ")), None)
        assert line is not None, name
        summary = cmd.get_short_help_str(limit=10_000)
        assert "..." not in line and summary in " ".join(line.split()), (name, line)


@pytest.mark.parametrize("name", COMMANDS)
def test_each_command_has_an_example_and_help_for_every_option(name):
    cmd = cli.commands[name]
    out = CliRunner().invoke(cli, [name, "--help"], terminal_width=100).output
    assert "Example:" in out and "ninjadesc " + name in out.split("Example:", 1)[1], name
    bare = [p.opts[0] for p in cmd.params if getattr(p, "help", None) in (None, "") and p.param_type_name == "option"]
    assert not bare, f"{name}: options without help: {bare}"
