"""The top-level help lists every subcommand, whatever characters their one-line help holds.

A subcommand's ``HELP`` with a literal percent sign ("more than 10 % of its steps") used to make
``flatmpc --help`` and a bare ``flatmpc`` raise argparse's ``TypeError: %o format`` as a traceback.
"""

import pytest

from flatmpc.cli import SUBCOMMANDS, build_parser, main


def test_top_level_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out
    assert "10 % of its steps" in out


def test_bare_command_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "compare" in capsys.readouterr().out


def test_every_subcommand_help_formats() -> None:
    parser = build_parser()
    assert "usage" in parser.format_help()
