"""``pointact`` itself: help, no command, unknown command; ``bench`` usage (the ablation itself is minutes long:
``tests/eval/test_bench_ablation.py``)."""

from __future__ import annotations

from pointact.cli.main import COMMANDS
from tests.cli.conftest import explain, run_cli


def test_help_lists_every_command_and_exits_0():
    proc = run_cli("--help")
    assert proc.returncode == 0, explain(proc)
    for name in COMMANDS:
        assert name in proc.stdout
    assert "``" not in proc.stdout and "PointACT: collect demonstrations" in proc.stdout  # plain text, not reST


def test_no_command_and_unknown_command_exit_2():
    proc = run_cli()
    assert proc.returncode == 2 and "COMMAND" in proc.stdout, explain(proc)
    proc = run_cli("trian")
    assert proc.returncode == 2 and "invalid choice: 'trian'" in proc.stderr, explain(proc)


def test_bench_help_and_bad_usage():
    proc = run_cli("bench", "--help")
    assert proc.returncode == 0 and "ablation" in proc.stdout and "--demo" in proc.stdout, explain(proc)
    proc = run_cli("bench")
    assert proc.returncode == 2 and "required: benchmark" in proc.stderr, explain(proc)
    proc = run_cli("bench", "table4")
    assert proc.returncode == 2 and "invalid choice: 'table4'" in proc.stderr, explain(proc)
