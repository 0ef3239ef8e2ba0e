"""Transitions: validation of bad arrays, a fingerprint that tracks content only, action encodings."""
import hashlib

import numpy as np
import pytest

from geo_data import Transitions, UserError
from geo_data.transitions import encode_actions


def make(n=20, **overrides):
    rng = np.random.default_rng(0)
    fields = dict(
        observations=rng.normal(size=(n, 3)),
        actions=rng.uniform(-1, 1, size=(n, 2)),
        rewards=rng.normal(size=n),
        next_observations=rng.normal(size=(n, 3)),
        terminals=np.zeros(n, bool),
        episode_ends=np.arange(n) % 5 == 4,
        name="toy",
    )
    fields.update(overrides)
    return Transitions(**fields)


def test_fingerprint_is_sha256_of_canonical_bytes():
    t = make()
    h = hashlib.sha256()
    for key in ("observations", "actions", "rewards", "next_observations", "terminals", "episode_ends"):
        arr = getattr(t, key)
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode() + arr.tobytes())
    assert t.fingerprint == h.hexdigest()


def test_fingerprint_tracks_content_not_name_or_input_dtype():
    a, b = make(), make(name="other", source="/elsewhere.hdf5")
    assert a.fingerprint == b.fingerprint
    c = make(observations=make().observations.astype(np.float64))  # stored as float32 either way
    assert c.fingerprint == a.fingerprint
    rewards = make().rewards.copy()
    rewards[3] += 1e-3
    assert make(rewards=rewards).fingerprint != a.fingerprint


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"rewards": np.zeros(19)}, "ragged lengths: rewards"),
        ({"next_observations": np.zeros((20, 4))}, "next_observations shape"),
        ({"observations": np.zeros((0, 3)), "next_observations": np.zeros((0, 3))}, "non-empty"),
        ({"actions": np.zeros((20, 2, 2))}, "actions must be 2-D"),
        # a [10, 2] array has 20 values: flattened it would pass the length check as 20 rows of something else
        ({"rewards": np.zeros((10, 2))}, r"rewards must hold one value per row \(\[N\] or \[N, 1\]\), got shape \(10, 2\)"),
        ({"episode_ends": np.zeros((4, 5), bool)}, "episode_ends must hold one value per row"),
        ({"terminals": None}, "terminals missing"),
    ],
)
def test_bad_shapes_raise_user_errors(overrides, message):
    with pytest.raises(UserError, match=message):
        make(**overrides)


def test_nan_is_reported_with_its_row():
    obs = make().observations.copy()
    obs[7, 1] = np.nan
    with pytest.raises(UserError, match="observations has NaN or inf values \\(first at row 7\\)"):
        make(observations=obs)


def test_discrete_actions_are_whole_numbers_and_a_reward_column_is_read_as_one():
    for bad in (np.r_[0.0, 1.7, np.zeros(18)], np.r_[-0.5, np.zeros(19)], np.r_[np.nan, np.zeros(19)]):
        with pytest.raises(UserError, match="discrete actions must be whole numbers"):  # int() would pick another action
            make(actions=bad, action_kind="discrete", n_actions=25)
    with pytest.raises(UserError, match="n_actions must be an int, got 2.5"):
        make(actions=np.zeros(20), action_kind="discrete", n_actions=2.5)
    assert make(actions=np.arange(20.0), action_kind="discrete", n_actions=25).actions.dtype == np.int64  # 3.0 is 3
    np.testing.assert_array_equal(make(rewards=make().rewards[:, None]).rewards, make().rewards)  # [N, 1] is [N]


def test_discrete_actions_are_range_checked():
    with pytest.raises(UserError, match="0..24"):
        make(actions=np.full(20, 25), action_kind="discrete", n_actions=25)
    t = make(actions=np.arange(20), action_kind="discrete", n_actions=25)
    assert t.actions.dtype == np.int64 and t.action_dim == 1


def test_sepsis_dose_level_encoding():
    feats = encode_actions(np.array([0, 4, 5, 24, 13]), "discrete", "dose-levels-5x5")
    np.testing.assert_array_equal(feats, [[0, 0], [0, 4], [1, 0], [4, 4], [2, 3]])


def test_episode_slices_and_returns():
    t = make(rewards=np.ones(20), episode_ends=np.isin(np.arange(20), [4, 11]))
    assert t.episode_slices() == [slice(0, 5), slice(5, 12), slice(12, 20)]
    np.testing.assert_array_equal(t.episode_returns(), [5, 7, 8])


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"observations": np.zeros((20, 0)), "next_observations": np.zeros((20, 0))}, "obs_dim >= 1"),
        ({"actions": np.zeros((20, 0))}, "action_dim >= 1"),
    ],
)
def test_zero_width_observations_or_actions_are_refused(overrides, message):
    with pytest.raises(UserError, match=message):
        make(**overrides)


def test_the_fingerprint_follows_the_data_edited_in_place_or_assigned_anew():
    """The fingerprint is cached: an edit in place (data.actions /= 2, which the out-of-range warning invites) kept
    the old one, so a table of the old data trained on the new. Edits in place are refused; a new array is a new
    fingerprint, and the caller's own arrays stay theirs to write."""
    obs = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    data = make(observations=obs)
    before = data.fingerprint
    with pytest.raises(ValueError, match="read-only"):
        data.actions /= 2
    with pytest.raises(ValueError, match="read-only"):
        data.observations[:] = 0
    assert data.fingerprint == before
    data.actions = data.actions / 2
    assert data.fingerprint != before and data.fingerprint == make(observations=obs, actions=data.actions).fingerprint
    obs[0, 0] = 7.0  # the caller's array: still writable


def test_a_terminal_inside_an_episode_is_refused():
    """The docstring's rule, unchecked: episode_returns() ran on past such a terminal into the next episode, and the
    reward scale c and an exported copy's episodes with it."""
    terminals = np.zeros(20, bool)
    terminals[2] = True
    with pytest.raises(UserError, match=r"toy: row 2 is a terminal but not an episode end"):
        make(terminals=terminals)
