"""Penalty vs data quality (geo_reproduce.report.quality) against loops written out, and in the report."""
from __future__ import annotations

import numpy as np
import pytest

from geo_reproduce.report.quality import episode_returns_per_row, penalty_vs_quality, returns_to_go


def episodes(seed=0, n_episodes=40):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 30, n_episodes)
    rewards = rng.normal(1.0, 2.0, lengths.sum())
    ends = np.zeros(lengths.sum(), bool)
    ends[np.cumsum(lengths) - 1] = True
    return rewards, ends, lengths


def test_returns_to_go_and_episode_returns_match_loops():
    rewards, ends, lengths = episodes()
    rtg, ret, start = [], [], 0
    for length in lengths:
        r = rewards[start:start + length]
        rtg += [r[i:].sum() for i in range(length)]
        ret += [r.sum()] * length
        start += length
    np.testing.assert_allclose(returns_to_go(rewards, ends), rtg, atol=1e-9)
    np.testing.assert_allclose(episode_returns_per_row(rewards, ends), ret, atol=1e-9)
    # A last episode without its end marked still ends at the last row.
    cut = ends.copy()
    cut[-1] = False
    np.testing.assert_allclose(returns_to_go(rewards, cut), rtg, atol=1e-9)


def _ranks(x):
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    for value in np.unique(x):  # ties share their mean rank
        ranks[x == value] = ranks[x == value].mean()
    return ranks


def test_spearman_and_bands_match_an_independent_computation():
    rewards, ends, lengths = episodes(1)
    # A penalty that falls with the episode's return: good episodes dense, as the paper assumes.
    ret = episode_returns_per_row(rewards, ends)
    penalty = (ret.max() - ret) * np.random.default_rng(2).uniform(0.5, 1.5, len(ret))
    q = penalty_vs_quality(penalty, rewards, ends)
    expected = np.corrcoef(_ranks(penalty), _ranks(ret))[0, 1]
    assert q.rho_episode_return == pytest.approx(expected, abs=1e-9) and q.rho_episode_return < -0.5
    assert q.rho_return_to_go == pytest.approx(np.corrcoef(_ranks(penalty), _ranks(returns_to_go(rewards, ends)))[0, 1], abs=1e-9)
    per_episode = np.array([rewards[e - l + 1:e + 1].sum() for e, l in zip(np.flatnonzero(ends), lengths)])
    best = per_episode >= np.percentile(per_episode, 90)
    rows_of_best = np.repeat(best, lengths)
    assert q.band_labels[-1] == "p90–100" and q.band_episodes[-1] == best.sum()
    assert q.band_mean_penalty[-1] == pytest.approx(penalty[rows_of_best].mean())
    assert sum(q.band_rows) == len(rewards) and sum(q.band_episodes) == len(lengths)
    assert q.band_mean_penalty[0] > q.band_mean_penalty[-1]


def test_the_report_shows_penalty_against_quality(tmp_path):
    from geo_data.table import read_table
    from geo_reproduce.report.render import build_report
    from test_reproduce import tiny_transitions, write_tiny_table

    t = tiny_transitions()
    table = write_tiny_table(tmp_path / "t.parquet", t)
    md = build_report([], [table], tmp_path / "report", datasets=lambda tab: t).read_text()
    assert "Penalty vs data quality" in md and (tmp_path / "report" / "quality.csv").is_file()
    assert list((tmp_path / "report" / "figures").glob("penalty_by_return_*.png"))
    q = penalty_vs_quality(read_table(table).penalty, t.rewards, t.episode_ends)
    assert f"{q.rho_episode_return:+.3f}" in md
    # Another dataset than the table's (its fingerprint differs) is not compared.
    other = build_report([], [table], tmp_path / "other", datasets=lambda tab: tiny_transitions(seed=1)).read_text()
    assert f"{q.rho_episode_return:+.3f}" not in other


def test_a_shuffle_control_shows_the_p_it_trained_on_beside_the_tables(tmp_path):
    import dataclasses

    from geo_reproduce.report.render import build_report
    from geo_reproduce.report.runs import find_runs
    from test_report import read_csv, write_run
    from test_reproduce import tiny_transitions, write_tiny_table

    # Rewards that fall as the tiny table's P (a ramp over the rows) rises: ρ(P, quality) ≈ −1 in the table.
    t = tiny_transitions(n=1000)
    t = dataclasses.replace(t, rewards=-np.arange(1000.0))
    table = write_tiny_table(tmp_path / "t.parquet", t)
    write_run(tmp_path / "runs", t.name, "geo-iql", {"score": [1.0, 2.0, 3.0]},
              config={"settings": {"shuffle_penalty_seed": 7}})
    build_report([], [table], tmp_path / "report", datasets=lambda tab: t, variants=find_runs([tmp_path / "runs"]))
    rows = {r["penalty"]: r for r in read_csv(tmp_path / "report" / "quality.csv")}
    assert list(rows) == ["table", "shuffled, seed 7"]
    assert float(rows["table"]["rho_episode_return"]) < -0.95
    shuffled = np.linspace(0, 1, 1000, dtype=np.float32)[np.random.default_rng(7).permutation(1000)]
    q = penalty_vs_quality(shuffled, t.rewards, t.episode_ends)
    assert float(rows["shuffled, seed 7"]["rho_episode_return"]) == pytest.approx(q.rho_episode_return)
    assert abs(q.rho_episode_return) < 0.1  # the values kept, the geometry gone
    assert (tmp_path / "report" / "figures" / "penalty_by_return_hopper-medium-replay-v2_shuffled7.png").is_file()
    assert "shuffled (seed 7): the control's" in (tmp_path / "report" / "REPORT.md").read_text()
