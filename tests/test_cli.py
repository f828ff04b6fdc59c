from __future__ import annotations

import json

from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag import __version__


def test_help_and_version() -> None:
    runner = CliRunner()
    result = runner.invoke(cli, ["--help"])
    assert result.exit_code == 0 and "Exit codes" in result.output
    result = runner.invoke(cli, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output


def test_bench_ranking_json_is_the_last_line() -> None:
    result = CliRunner().invoke(
        cli, ["bench", "ranking", "--json", "--repeats", "1", "--warmup", "0", "--batch-size", "2"]
    )
    assert result.exit_code == 0, result.output
    last = json.loads(result.output.strip().splitlines()[-1])
    assert last["bench"] == "ranking"
    assert set(last["ms_per_frame"]) == {"1", "5", "10"}
    assert all(v > 0 for v in last["ms_per_frame"].values())
    assert last["threads"] >= 1
