"""The committed-dataset manifest (geo_data.manifest), the d4rl-size rule and a buffer's shape."""
from __future__ import annotations

import dataclasses
import json
import math

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from geo_common.errors import UserError
from geo_data import generate as gen
from geo_data.sac_checkpoint import checkpoint_dir
from geo_data import manifest
from geo_data.cli import main
from geo_data.d4rl import load_hdf5
from geo_data.shape import D4RL, markdown, mismatch, shape

# Warm-up only (no SAC update): seconds, every path of the recording still taken.
TINY = dict(seed=1, eval_every=100, eval_episodes=1, learning_starts=1000, buffer_size=1000, max_episode_steps=25, progress=False)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    return gen.generate("hopper-medium-replay", max_steps=300, out=tmp_path_factory.mktemp("m") / "hopper-medium-replay-d4rlsize-gen.hdf5",
                        rule="d4rl-size", **TINY)


def test_publish_keeps_the_dataset_and_records_its_sha256(generated, tmp_path):
    path = tmp_path / generated.name
    path.write_bytes(generated.read_bytes())
    before = load_hdf5(path)
    record = manifest.publish(path, made_by="geo-data generate hopper-medium-replay --rule d4rl-size")
    after = load_hdf5(path)
    assert after.fingerprint == before.fingerprint and after.metadata["rule"] == before.metadata["rule"]
    with h5py.File(path) as f:
        assert "infos/qpos" not in f and "infos/action_log_probs" in f and f["observations"].compression == "gzip"
    written = json.loads((tmp_path / "manifest.json").read_text())["files"][path.name]
    assert written == record and record["transitions"] == 300 and record["bytes"] == path.stat().st_size
    assert record["generator_settings"]["target_score"] == math.inf and record["generated_on"]
    assert [s["cpu"] for s in record["sessions"]] == [record["generated_on"]]
    manifest.verify(path)  # unchanged: loads
    # Published again (to correct --made-by): the same data, the new record, no traceback.
    again = manifest.publish(path, made_by="corrected")
    assert again["made_by"] == "corrected" and load_hdf5(path).fingerprint == before.fingerprint
    manifest.verify(path)


def test_a_changed_committed_file_is_refused_with_both_hashes(generated, tmp_path):
    path = tmp_path / generated.name
    path.write_bytes(generated.read_bytes())
    record = manifest.publish(path, made_by="test")
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF  # same size, other bytes
    path.write_bytes(bytes(data))
    with pytest.raises(UserError, match=f"sha256 .* but .*records {record['sha256']}"):
        load_hdf5(path)
    path.write_bytes(bytes(data) + b"x")
    with pytest.raises(UserError, match="bytes, but"):
        load_hdf5(path)
    result = CliRunner().invoke(main, ["info", str(path)])
    assert result.exit_code != 0 and result.output.startswith("error:") and len(result.output.strip().splitlines()) == 1
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(UserError, match="not a readable dataset manifest"):
        load_hdf5(path)


def test_publish_refuses_what_is_not_a_regeneration(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        manifest.publish(tmp_path / "missing.hdf5", made_by="test")
    with h5py.File(tmp_path / "plain.hdf5", "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(UserError, match="not a dataset geo-data generate made"):
        manifest.publish(tmp_path / "plain.hdf5", made_by="test")


def test_the_d4rl_size_rule_names_stops_and_refuses_a_target(generated, tmp_path):
    with h5py.File(generated) as f:
        meta = {k: f["metadata"][k][()] for k in f["metadata"]}
    assert meta["rule"] == b"d4rl-size" and math.isinf(meta["target_score"]) and not meta["complete"]  # capped at 300
    assert b"size of D4RL" in meta["note"] and b"NOT D4RL" in meta["note"]
    assert gen.dataset_name("hopper", "d4rl-size") == "hopper-medium-replay-d4rlsize-gen"
    assert gen.resolve_task("hopper-medium-replay-d4rlsize-gen") == "hopper-medium-replay"
    with pytest.raises(UserError, match="takes no --target-score"):
        gen.generate("hopper", rule="d4rl-size", target_score=50.0, out=tmp_path / "x.hdf5", **TINY)
    with pytest.raises(UserError, match="402,000 steps"):
        gen.generate("hopper", rule="d4rl-size", max_steps=500_000, out=tmp_path / "x.hdf5", **TINY)
    with pytest.raises(UserError, match="--rule"):
        gen.generate("hopper", rule="best", out=tmp_path / "x.hdf5", **TINY)
    from trainer.config import task_name

    assert task_name("hopper-medium-replay-d4rlsize-gen") == "hopper-medium-replay"  # trainer/configs/hopper-medium-replay.toml


def test_reaching_the_rules_size_finishes_for_good(tmp_path, monkeypatch):
    monkeypatch.setitem(gen.D4RL_SIZES, "hopper", 200)  # D4RL's 402,000 steps are not for a test
    out = tmp_path / "sized.hdf5"
    gen.generate("hopper", rule="d4rl-size", out=out, **TINY)
    with h5py.File(out) as f:
        assert f["metadata"]["complete"][()] and f["metadata"]["steps"][()] == 200
    assert not checkpoint_dir(out).exists()  # the run is done: nothing to resume


def test_shape_counts_episodes_time_limits_and_prefixes(generated):
    data = load_hdf5(generated)
    full = shape(data)
    ends = np.flatnonzero(data.episode_ends)
    assert full.transitions == 300 and full.episodes == len(ends)
    timeouts = data.episode_ends & ~data.terminals
    assert full.time_limit_share == pytest.approx(timeouts.sum() / len(ends))
    returns = np.array([data.rewards[a + 1:b + 1].sum() for a, b in zip(np.r_[-1, ends[:-1]], ends)])
    assert full.return_max == pytest.approx(returns.max(), rel=1e-5) and full.return_mean == pytest.approx(returns.mean(), rel=1e-5)
    first = shape(data, 100)
    assert first.transitions == 100 and first.name.endswith("[:100]")
    assert first.episodes == (ends < 99).sum() + 1  # the episode running at the cut counts as ended
    text = markdown([full, D4RL["hopper"]])
    assert "hopper-medium-replay-v2 | 402,000 | 2,041 | n/a" in text and text.splitlines()[-1].endswith("| 0.000 |")
    result = CliRunner().invoke(main, ["shape", str(generated), "--steps", "100"])
    assert result.exit_code == 0, result.output
    assert "[:100]" in result.output and "hopper-medium-replay-v2" in result.output
    bad = CliRunner().invoke(main, ["shape", str(generated), "--steps", "ten"])
    assert bad.exit_code != 0 and "--steps" in bad.output
    with pytest.warns(UserWarning, match="--steps 300, 999: .* has 300 transitions"):  # said, not dropped
        result = CliRunner().invoke(main, ["shape", str(generated), "--steps", "100,300,999,100"])
    assert result.exit_code == 0 and result.output.count("[:100]") == 1  # one row per prefix


def test_mismatch_to_d4rl_is_the_sum_of_absolute_log_ratios():
    d4rl = D4RL["halfcheetah"]
    assert mismatch(d4rl, d4rl) == 0.0
    twice = dataclasses.replace(d4rl, transitions=2 * d4rl.transitions)
    half = dataclasses.replace(d4rl, return_max=d4rl.return_max / 2)
    assert mismatch(twice, d4rl) == pytest.approx(np.log(2)) and mismatch(half, d4rl) == pytest.approx(np.log(2))
    both = dataclasses.replace(twice, episodes=d4rl.episodes * 3, return_mean=d4rl.return_mean / 1.5)
    assert mismatch(both, d4rl) == pytest.approx(np.log(2) + np.log(3) + np.log(1.5))
    assert mismatch(dataclasses.replace(d4rl, return_mean=-5.0), d4rl) == float("inf")  # no ratio for a negative mean
    assert mismatch(d4rl, dataclasses.replace(d4rl, time_limit_share=0.0, return_median=1.0)) == 0.0  # facts D4RL lacks elsewhere


def test_listing_a_store_never_unpickles_a_checkpoint_left_there(tmp_path, monkeypatch):
    """A shared store may hold someone else's checkpoint: `geo-data list` reads its progress.json only."""
    import pickle

    class Hostile:
        def __reduce__(self):
            return (open, (str(tmp_path / "ran"), "w"))  # unpickling would create this file

    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path))
    ckpt = checkpoint_dir(gen.default_path("hopper", "d4rl-size"))
    ckpt.mkdir(parents=True)
    (ckpt / "state.pkl").write_bytes(pickle.dumps(Hostile()))
    result = CliRunner().invoke(main, ["list"])
    assert result.exit_code == 0 and not (tmp_path / "ran").exists()
    assert "hopper-medium-replay-d4rlsize-gen" in result.output and "unfinished: checkpoint present" in result.output
    (ckpt / "progress.json").write_text(json.dumps({"steps": 1234, "last_score": 5.0}))
    assert "checkpoint at 1,234 steps, last score 5.0" in CliRunner().invoke(main, ["list"]).output


def test_generate_never_replaces_a_committed_dataset_nor_passes_off_another_settings_file(generated, tmp_path):
    """--no-resume (which a checkpoint mismatch advises) replaced the committed 402,000-row file with 300 rows, and a
    finished file of other settings (another seed) was answered as the one asked for."""
    path = tmp_path / generated.name
    path.write_bytes(generated.read_bytes())
    asked = dict(max_steps=300, out=path, rule="d4rl-size", **TINY)
    assert gen.generate("hopper-medium-replay", **asked) == path  # the same settings: already generated
    with pytest.raises(UserError, match=r"was generated with other settings \(seed 1, not 2\)"):
        gen.generate("hopper-medium-replay", **{**asked, "seed": 2})
    manifest.publish(path, made_by="test")
    before = path.read_bytes()
    with pytest.raises(UserError, match="is a committed dataset .*generate never replaces or extends it"):
        gen.generate("hopper-medium-replay", **{**asked, "resume": False})
    assert path.read_bytes() == before


def test_a_regeneration_is_never_named_as_d4rls_file(tmp_path):
    with pytest.raises(UserError, match="hopper_medium_replay-v2.hdf5 is D4RL's file name for hopper-medium-replay-v2"):
        gen.generate("hopper-medium-replay", max_steps=300, out=tmp_path / "hopper_medium_replay-v2.hdf5", **TINY)
    assert not list(tmp_path.iterdir())
