"""A soft limit the run exceeds on many samples is noted with what raises its penalty (simulate, compare)."""

from flatmpc.cli._limits import soft_limit_note


def test_the_rule():
    # a satellite's wheel-speed limit [-600, 600] rad/s: 89 of 120 samples, up to 4.665 rad/s beyond
    note = soft_limit_note("Om", 89, 120, 4.665, -600.0, 600.0, "rad/s", (1e4, 1e6))
    assert note is not None
    assert note.startswith("the soft limit Om is exceeded on 89 of 120 samples, by up to 4.665 rad/s (0.39 % of")
    assert "(now 10000, 1e+06 per unit of the limit's width)" in note and "--set soft_penalty=L1,L2" in note
    assert soft_limit_note("Om", 10, 120, 4.665, -600.0, 600.0, "rad/s") is None  # a few samples
    assert soft_limit_note("Om", 89, 120, 1e-4, -600.0, 600.0, "rad/s") is None  # by rounding of the penalty
    assert "--set mpc-df.soft_penalty" in soft_limit_note("Om", 89, 120, 4.7, -600, 600, "rad/s",
                                                          flag="--set mpc-df.soft_penalty=L1,L2")


def test_simulate_prints_it_after_the_limit_lines(capsys):
    from flatmpc.cli import main

    # the quarter car's travel limit at +-2 mm is far inside what the paper road asks: exceeded on most samples
    assert main(["simulate", "--controller", "mpc-df", "--road", "paper", "--duration", "0.5",
                 "--limit", "suspension_deflection=-0.002:0.002"]) in (0, 1)
    out = capsys.readouterr().out.splitlines()
    lines = [i for i, ln in enumerate(out) if ln.startswith("note: the soft limit suspension_deflection")]
    limit = [i for i, ln in enumerate(out) if ln.startswith("limit suspension_deflection")]
    assert len(lines) == 1 and limit and lines[0] > limit[0]
    assert "(now " in out[lines[0]]  # MPC-DF's own soft_penalty named
