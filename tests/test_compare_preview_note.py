"""A comparison whose runs see the disturbance differently says so above its table (API and CLI alike)."""

import contextlib
import io

from flatmpc.cli import main
from flatmpc.compare import compare


def test_the_table_says_when_some_runs_read_the_disturbance_ahead():
    res = compare("quarter_car", ["mpc-df-preview", "skyhook"], "paper", duration=0.1)
    note = res.preview_note()
    assert note is not None and note.startswith("mpc-df-preview (20 samples) read the disturbance ahead, skyhook only")
    assert f"note: {note}" in res.table().splitlines()[:8]  # above the rows, in the API's table too
    same = compare("quarter_car", ["skyhook", "passive"], "paper", duration=0.1)
    assert same.preview_note() is None and "not like for like" not in same.table()


def test_the_cli_prints_it_once():
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert main(["compare", "--controllers", "mpc-df-preview,skyhook", "--road", "paper", "--duration", "0.1"]) == 0
    assert out.getvalue().count("not like for like") == 1


def test_the_table_says_when_some_horizons_end_with_a_terminal_weight():
    res = compare("two_link_arm", ["mpc-df", "nmpc-ipopt"], duration=0.1,
                  overrides={"mpc-df": {"terminal_cost": "dare"}})
    note = res.terminal_note()
    assert note is not None and note.startswith("mpc-df (terminal_cost='dare') ends the horizon with a terminal "
                                                "weight, nmpc-ipopt without")
    assert f"note: {note}" in res.table()
    same = compare("two_link_arm", ["mpc-df", "nmpc-ipopt"], duration=0.1,
                   overrides={"mpc-df": {"terminal_cost": "none"}})
    assert same.terminal_note() is None
