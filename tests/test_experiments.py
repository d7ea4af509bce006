"""The reproduction script's statistics, against hand-computed values."""

import pytest

from experiments.mujoco_1m import final_returns, mean_se, steps_to_fraction


def _rec(step, returns, counts):
    return {"step": step, "episode_return_per_seed": returns, "episode_count_per_seed": counts}


def test_final_return_weights_the_last_window_by_episode_count():
    records = [_rec(100, [1.0, 5.0], [4, 4]), _rec(900, [10.0, None], [1, 0]), _rec(1000, [20.0, 7.0], [3, 2])]
    # Seed 0: steps > 900 only -> 20. Seed 1: the window has (1000: 7 x 2) -> 7.
    assert final_returns(records, 1000, 0.1) == [20.0, 7.0]
    # A 20% window takes step 900 too: (10 x 1 + 20 x 3) / 4 = 17.5; seed 1's None at 900 is skipped.
    assert final_returns(records, 1000, 0.2) == [17.5, 7.0]


def test_final_return_falls_back_to_the_last_point_with_episodes():
    records = [_rec(100, [3.0], [2]), _rec(1000, [None], [0])]
    assert final_returns(records, 1000, 0.1) == [3.0]


def test_steps_to_fraction_for_rising_and_falling_curves():
    steps = [0, 100, 200, 300]
    assert steps_to_fraction(steps, [0.0, 50.0, 95.0, 100.0], final=100.0, first=0.0) == 200
    # Reacher-like negative returns (target -50 + 0.9 x 44 = -10.4), a falling curve (target 1)
    # and a falling curve that never gets there.
    assert steps_to_fraction(steps, [-50.0, -20.0, -8.0, -6.0], final=-6.0, first=-50.0) == 200
    assert steps_to_fraction(steps, [10.0, 8.0, 2.0, 1.0], final=0.0, first=10.0) == 300
    assert steps_to_fraction(steps, [10.0, 8.0, 2.0, 1.5], final=0.0, first=10.0) is None


def test_mean_and_standard_error():
    s = mean_se([1.0, 2.0, 3.0, None])
    assert s["mean"] == 2.0 and s["n"] == 3
    assert s["se"] == pytest.approx(1.0 / 3 ** 0.5)
