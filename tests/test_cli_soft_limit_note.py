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


def test_a_limit_the_saturated_actuators_cannot_hold_is_said_so():
    note = soft_limit_note("travel_f", 40, 200, 0.0214, -0.03, 0.03, "m", (1e4, 1e6), saturated=40)
    assert note is not None and "on 40 of those samples the input was on its hard limit" in note
    assert "raise it" not in note  # a larger penalty cannot help there
    mimo = soft_limit_note("travel_f", 40, 200, 0.0214, -0.03, 0.03, "m", (1e4, 1e6), saturated=40, multi=True)
    assert mimo is not None and "every input was on a hard limit" in mimo


def test_saturated_beyond_counts_the_samples_with_an_input_on_its_limit():
    import numpy as np

    from flatmpc.limits import Limits
    from flatmpc.model_loader import load_model

    s = load_model("quarter_car").system
    lim = Limits.resolve(s, {"FA": (-1500.0, 1500.0), "zs": (-0.01, 0.01)})
    x = np.zeros((6, 4))
    x[:, 0] = [0.0, 0.02, 0.02, 0.02, 0.0, 0.0]  # beyond on samples 1..3
    u = np.array([[0.0], [1500.0], [200.0], [-1500.0], [1500.0], [0.0]])  # on its limit on 1, 3 (and 4, not beyond)
    assert lim.saturated_beyond("zs", x, u, np.zeros((6, len(s.quantities)))) == (3, 2)
    assert lim.saturated_beyond("FA", x, u, np.zeros((6, len(s.quantities)))) == (0, 0)  # not a soft limit


def test_one_input_of_two_on_its_limit_is_not_saturation():
    """Two actuators: where one is on its limit and the other free, the free one can still act (a mixing tank's
    cold pump at 0 V, its hot pump below 10 V: a larger penalty held the level there); both on limits is."""
    import numpy as np

    from flatmpc.limits import Limits
    from flatmpc.model_loader import load_model

    s = load_model("half_car").system
    lim = Limits.resolve(s, {"Ff": (-1500.0, 1500.0), "Fr": (-1500.0, 1500.0), "zc": (-0.01, 0.01)})
    x = np.zeros((4, s.nx))
    x[:, 0] = 0.02  # beyond on every sample
    u = np.array([[1500.0, 0.0], [0.0, -1500.0], [1500.0, -1500.0], [-1500.0, -1500.0]])
    assert lim.saturated_beyond("zc", x, u, np.zeros((4, len(s.quantities)))) == (4, 2)


def test_an_offset_on_a_plant_that_is_not_the_model_is_noted():
    import math
    from types import SimpleNamespace

    from flatmpc.cli._limits import offset_note

    out = SimpleNamespace(output="hot_out", unit="K", final=4.2, settling_time=math.inf)
    ok = SimpleNamespace(output="cold_out", unit="K", final=1e-9, settling_time=12.0)
    tm = SimpleNamespace(outputs=(out, ok))
    note = offset_note(tm, True, SimpleNamespace(disturbance_names=()))
    assert note is not None and "(hot_out 4.2 K)" in note and "with_disturbances" in note and "cold_out" not in note
    assert offset_note(tm, False, None) is None  # the model's own plant: an offset there is another matter
    assert offset_note(SimpleNamespace(outputs=(ok,)), True, None) is None


def test_a_one_sided_soft_limit_is_noted_against_its_bound():
    """A limit with one infinite bound is measured against its finite bound's magnitude (the limits' own rule,
    flatmpc.limits.limit_scale): its width had been infinite, so it was never noted."""
    import math

    note = soft_limit_note("Om", 89, 120, 4.665, -math.inf, 600.0, "rad/s")
    assert note is not None and "(0.78 % of its width)" in note


def test_a_controller_without_soft_limits_is_not_told_to_raise_a_penalty() -> None:
    note = soft_limit_note("Om", 89, 120, 4.7, -600.0, 600.0, "rad/s", takes_soft=False)
    assert note is not None and "does not take soft limits" in note and "soft_penalty" not in note
