"""geo_reproduce.stats against direct computations: rliable's CIs, the difference bootstrap, P(improvement), verdicts."""
from contextlib import contextmanager

import numpy as np
import pytest

from geo_reproduce import stats


def direct_percentile_ci(x, aggregate, reps=20_000, seed=1):
    rng = np.random.default_rng(seed)
    boot = aggregate(x[rng.integers(len(x), size=(reps, len(x)))])
    return np.percentile(boot, [2.5, 97.5])


def test_iqm_of_five_is_the_mean_of_the_middle_three():
    x = np.array([100.0, 1.0, 3.0, 2.0, -50.0])
    assert stats.AGGREGATES["iqm"](x) == pytest.approx(2.0)


@contextmanager
def numpy_seeded(seed):
    """rliable's StratifiedBootstrap draws its resamples from NumPy's global RNG (`np.random.choice` in
    update_indices), whatever random_state it is given: seed that, and leave it as it was."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def test_intervals_match_rliable():
    from rliable import library as rly
    from rliable import metrics

    x = np.array([12.0, 30.5, 18.2, 25.0, 41.3])
    est = stats.interval_estimates({"a": x})["a"]
    assert est["mean"].point == pytest.approx(x.mean())
    assert est["iqm"].point == pytest.approx(np.mean(np.sort(x)[1:4]))
    # The intervals on 20 runs: with 5, the IQM's bootstrap distribution is so lumpy that two random streams' 2.5%
    # points can differ by 6% of the range (1 stream in 20 at rliable's 5,000 replications); with 20, by 0.5% at most.
    x = np.random.default_rng(7).normal(30.0, 10.0, 20)
    est = stats.interval_estimates({"a": x})["a"]
    aggregate = lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)])  # noqa: E731
    with numpy_seeded(3):
        points, cis = rly.get_interval_estimates({"a": x[:, None]}, aggregate, reps=5000)
    spread = x.max() - x.min()
    for i, name in enumerate(("iqm", "mean")):
        assert est[name].point == pytest.approx(points["a"][i])
        assert est[name].low == pytest.approx(cis["a"][0][i], abs=0.02 * spread)
        assert est[name].high == pytest.approx(cis["a"][1][i], abs=0.02 * spread)


def test_difference_against_a_constant_is_the_other_ci_shifted():
    x = np.array([12.0, 30.5, 18.2, 25.0, 41.3])
    delta = stats.difference(x, np.full(5, 10.0))
    low, high = direct_percentile_ci(x, stats.AGGREGATES["iqm"])
    assert delta.point == pytest.approx(np.mean(np.sort(x)[1:4]) - 10.0)
    assert delta.low == pytest.approx(low - 10.0, abs=0.5) and delta.high == pytest.approx(high - 10.0, abs=0.5)


def test_verdicts_name_their_test():
    assert stats.verdict(stats.difference(np.array([50.0, 52, 51, 53, 49]), np.array([10.0, 12, 11, 9, 13]))) == "held"
    assert stats.verdict(stats.difference(np.array([10.0, 12, 11, 9, 13]), np.array([50.0, 52, 51, 53, 49]))) == "not held"
    noisy = stats.difference(np.array([10.0, 60, 30, 45, 20]), np.array([15.0, 50, 35, 40, 25]))
    assert noisy.low < 0 < noisy.high and stats.verdict(noisy) == "inconclusive at this budget"


def test_probability_of_improvement_bounds_and_rliable():
    from rliable import metrics

    high, low = np.array([50.0, 52, 51, 53, 49]), np.array([10.0, 12, 11, 9, 13])
    dominant = stats.probability_of_improvement(high, low)
    assert dominant.point == 1.0 and dominant.low == 1.0
    same = stats.probability_of_improvement(high, high.copy())
    assert same.point == 0.5 and same.low < 0.5 < same.high
    assert stats.probability_of_improvement(low, high).point == 0.0
    x, y = np.array([10.0, 60, 30, 45, 20]), np.array([15.0, 50, 30, 40, 25])  # a tie at 30
    assert stats.probability_of_improvement(x, y).point == pytest.approx(metrics.probability_of_improvement(x[:, None], y[:, None]))


def test_sample_std_is_ddof_1():
    assert stats.sample_std(np.array([1.0, 2.0, 3.0])) == pytest.approx(1.0)


def test_steps_to_reach_and_curve_bands():
    steps = np.array([10, 20, 30])
    values = np.array([[0.0, 5.0], [6.0, 5.0], [7.0, 5.5]])  # seed 0 reaches 6 at step 20; seed 1 never
    np.testing.assert_array_equal(stats.steps_to_reach(steps, values, 6.0), [20.0, np.inf])
    iqm, low, high = stats.curve_bands(np.tile(np.arange(3.0)[:, None], (1, 5)))
    np.testing.assert_allclose(iqm, [0, 1, 2])
    np.testing.assert_allclose(low, iqm)
    np.testing.assert_allclose(high, iqm)


def test_performance_profile_matches_rliable():
    from rliable import library as rly

    rng = np.random.default_rng(5)
    for x in (np.array([12.0, 30.5, 18.2, 25.0, 41.3]), rng.normal(50.0, 15.0, 40)):
        taus = np.linspace(0.0, x.max() * 1.05, 11)
        profile, low, high = stats.performance_profile(x, taus)
        np.testing.assert_allclose(profile, [np.mean([score > tau for score in x]) for tau in taus])
        assert np.all(low <= profile) and np.all(profile <= high)
        with numpy_seeded(3):
            points, cis = rly.create_performance_profile({"a": x[:, None]}, taus, reps=2000)
        np.testing.assert_allclose(profile, points["a"])
        if len(x) == 40:  # bands fine enough that two random streams agree to within a run (20 streams of 20 tried)
            np.testing.assert_allclose(low, cis["a"][0], atol=2.5 / len(x))
            np.testing.assert_allclose(high, cis["a"][1], atol=2.5 / len(x))
    assert tuple(stats.performance_profile(np.array([1.0, 2.0, 3.0]), np.array([2.5]))) == (1 / 3, 0.0, 1.0)


def test_convergence_threshold_is_a_share_of_the_way_from_the_lowest_start_to_the_best_end():
    # Starts 10, 12 and 8; ends 20, 30 and 25: half-way from 8 to 30 is 19, a quarter of the way 13.5.
    assert stats.convergence_threshold([10.0, 12.0, 8.0], [20.0, 30.0, 25.0], 0.5) == pytest.approx(19.0)
    assert stats.convergence_threshold([10.0, 12.0, 8.0], [20.0, 30.0, 25.0], 0.25) == pytest.approx(13.5)
    assert stats.convergence_threshold([0.0], [40.0], 0.5) == pytest.approx(0.5 * 40.0)  # from 0: a share of the end


def test_equivalence_is_a_ci_inside_the_margin_and_its_opposite_a_ci_beyond_it():
    E = stats.Estimate
    assert stats.equivalence_verdict(E(0.5, -4.9, 4.9)) == "held"
    assert stats.equivalence_verdict(E(0.5, -5.1, 4.9)) == "inconclusive at this budget"  # too wide to say ≈
    assert stats.equivalence_verdict(E(2.0, 0.5, 4.0)) == "held"  # a small, real difference is still ≈
    assert stats.equivalence_verdict(E(8.0, 5.5, 12.0)) == "not held"  # shown to exceed the margin
    assert stats.equivalence_verdict(E(-16.5, -41.2, -5.5)) == "not held"
    # A difference that excludes 0 but reaches inside the margin is not shown to exceed it (walker2d's at 200k)
    assert stats.equivalence_verdict(E(-16.5, -41.2, -3.7)) == "inconclusive at this budget"
    assert stats.equivalence_verdict(E(8.0, 0.5, 12.0)) == "inconclusive at this budget"
    assert stats.equivalence_verdict(E(1.0, -1.5, 1.5), margin=1.0) == "inconclusive at this budget"


def test_several_tasks_runs_are_refused_not_pooled():
    """rliable stratifies over tasks; pooling a tasks × seeds array would bootstrap across tasks: refused."""
    scores = np.arange(15.0).reshape(3, 5)
    for call in (lambda: stats.interval_estimates({"a": scores}), lambda: stats.difference(scores, scores[0]),
                 lambda: stats.probability_of_improvement(scores[0], scores), lambda: stats.sample_std(scores)):
        with pytest.raises(ValueError, match=r"one task's runs, a 1-D array: got shape \(3, 5\)"):
            call()
    assert stats.difference(scores[0], scores[1]).point == -5.0  # one task's seeds, as every caller passes


def test_a_tiny_difference_shows_its_digits():
    """7.000001 against 7: a CI of one sign that would print as +0.00 [+0.00, +0.00] shows enough digits to be read."""
    delta = stats.difference(np.full(5, 7.000001), np.full(5, 7.0))
    assert stats.verdict(delta) == "held" and delta.signed() == "+0.0000010 [+0.0000010, +0.0000010]"
    assert stats.Estimate(1.5, -0.25, 3.0).signed() == "+1.50 [-0.25, +3.00]"  # ordinary numbers as before
    assert str(stats.Estimate(0.0, 0.0, 0.0)) == "0.00 [0.00, 0.00]"
