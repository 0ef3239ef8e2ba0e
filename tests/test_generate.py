"""`geo-data generate`: a short capped SAC run checked for D4RL's layout, completeness, metadata and exact resume.

The runs are tiny (hundreds of steps, 25-step episodes so that time-limit ends occur), but every code
path of a full regeneration is taken: the random warm-up, SAC updates, evaluations and checkpoints, with small
networks (conftest's small_sac: the arithmetic of D4RL's 256×256 SAC, not its code, is what they leave out).
"""
from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
from pathlib import Path

import h5py
import numpy as np
import pytest

from geo_common.errors import UserError
from geo_data import generate as gen
from geo_data.sac_checkpoint import checkpoint_dir, compact_checkpoint

pytestmark = pytest.mark.usefixtures("small_sac")

# The same settings for every run here, so checkpoints are interchangeable between them.
SMALL = dict(seed=3, eval_every=200, eval_episodes=1, learning_starts=300, buffer_size=2000, max_episode_steps=25, progress=False)
CAP = 700
KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
        "infos/qpos", "infos/qvel", "infos/action_log_probs")


def read(path) -> tuple[dict[str, np.ndarray], dict]:
    with h5py.File(path, "r") as f:
        arrays = {key: f[key][:] for key in KEYS}
        meta = {key: f["metadata"][key][()] for key in f["metadata"]}
    return arrays, meta


@pytest.fixture(scope="module")
def reference(tmp_path_factory, small_sac):
    """One uninterrupted run to CAP steps."""
    return gen.generate("hopper-medium-replay", max_steps=CAP, out=tmp_path_factory.mktemp("ref") / "ref.hdf5", **SMALL)


def test_layout_and_every_step_recorded(reference):
    arrays, meta = read(reference)
    n = CAP
    assert {k: v.shape for k, v in arrays.items()} == {
        "observations": (n, 11), "actions": (n, 3), "rewards": (n,), "next_observations": (n, 11),
        "terminals": (n,), "timeouts": (n,), "infos/qpos": (n, 6), "infos/qvel": (n, 6), "infos/action_log_probs": (n,),
    }
    for key in ("observations", "actions", "rewards", "next_observations", "infos/action_log_probs"):
        assert arrays[key].dtype == np.float32, key
    assert arrays["terminals"].dtype == arrays["timeouts"].dtype == bool
    assert arrays["infos/qpos"].dtype == arrays["infos/qvel"].dtype == np.float64

    terminals, timeouts = arrays["terminals"], arrays["timeouts"]
    assert not np.any(terminals & timeouts)
    ends = np.flatnonzero(terminals | timeouts)
    assert ends[-1] == n - 1  # the final partial episode is closed by a timeout mark
    lengths = np.diff(np.concatenate([[-1], ends]))
    # Time-limit ends fall exactly at the (shortened) limit; a fall on the last step counts as a termination.
    assert np.all(lengths[timeouts[ends]][:-1] == 25) and np.any(timeouts[ends][:-1]) and np.any(terminals)
    assert np.all(lengths[terminals[ends]] <= 25)
    # Consecutive rows chain (s' of a step is s of the next) except across episode ends: no step is missing.
    inside = np.setdiff1d(np.arange(n - 1), ends)
    np.testing.assert_array_equal(arrays["next_observations"][inside], arrays["observations"][inside + 1])
    assert not np.array_equal(arrays["next_observations"][ends[:-1]], arrays["observations"][ends[:-1] + 1])
    # infos/qpos, qvel are the state before the step: Hopper's observation is qpos[1:] and clipped qvel.
    np.testing.assert_array_equal(arrays["observations"][:, :5], arrays["infos/qpos"][:, 1:].astype(np.float32))
    np.testing.assert_array_equal(arrays["observations"][:, 5:], np.clip(arrays["infos/qvel"], -10, 10).astype(np.float32))
    # Warm-up: uniform actions on [-1, 1]^3, log-density -3 log 2; afterwards the policy's own log-probs.
    log_probs = arrays["infos/action_log_probs"]
    np.testing.assert_allclose(log_probs[:300], -3 * np.log(2), rtol=1e-6)
    assert np.all(np.isfinite(log_probs[300:])) and np.std(log_probs[300:]) > 0
    assert np.all(np.abs(arrays["actions"]) <= 1)

    assert meta["generated_locally"] and b"NOT D4RL" in meta["note"]
    assert meta["env_id"] == b"Hopper-v5" and meta["seed"] == 3 and meta["steps"] == n
    assert meta["reached_target"] == False and meta["target_score"] == pytest.approx(44.3)  # noqa: E712
    assert meta["last_episode_cut"]
    np.testing.assert_array_equal(meta["learning_curve_steps"], [200, 400, 600, 700])
    assert meta["stop_score"] == meta["learning_curve_scores"][-1]
    assert json.loads(meta["generator_settings"])["learning_starts"] == 300
    for key in ("gymnasium_version", "mujoco_version", "sb3_version", "wall_time_s", "algorithm"):
        assert key in meta


def test_resume_is_bit_identical(reference, tmp_path, monkeypatch):
    """A max-steps stop continued to a larger cap, then a run killed mid-way and rerun, equal one uninterrupted run."""
    out = tmp_path / "resumed.hdf5"
    ckpt = checkpoint_dir(out)
    gen.generate("hopper-medium-replay", max_steps=400, out=out, **SMALL)
    assert read(out)[1]["steps"] == 400 and (ckpt / "state.pkl").is_file()
    assert gen.unfinished("hopper-medium-replay", out) == "checkpoint at 400 steps, last score " + f"{read(out)[1]['learning_curve_scores'][-1]:.1f}"
    assert gen.unfinished("hopper-medium-replay", tmp_path / "never.hdf5") is None

    with pytest.raises(UserError, match="other settings.*seed"):
        gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **{**SMALL, "seed": 4})

    evaluate = gen._evaluate
    calls = []

    def killed_at_second_evaluation(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args)

    monkeypatch.setattr(gen, "_evaluate", killed_at_second_evaluation)
    with pytest.raises(KeyboardInterrupt):  # continues from 400, checkpoints at 600, dies evaluating at 700
        gen.generate("hopper-medium-replay", max_steps=CAP, out=out, checkpoint_every_s=0, **SMALL)
    monkeypatch.setattr(gen, "_evaluate", evaluate)
    gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)  # the same command again

    resumed, meta = read(out)
    expected, expected_meta = read(reference)
    for key in KEYS:
        np.testing.assert_array_equal(resumed[key], expected[key], err_msg=key)
    np.testing.assert_array_equal(meta["learning_curve_scores"], expected_meta["learning_curve_scores"])


def test_stop_signals_checkpoint_between_evaluations_and_resume_bit_identically(reference, tmp_path, monkeypatch):
    """SIGTERM and SIGINT, arriving between evaluations, stop the run within STOP_CHECK_STEPS steps with a checkpoint
    there (SystemExit 143; GenerationInterrupted for SIGINT); the same command then ends equal to one uninterrupted run,
    whose learn() calls ended at evaluations only."""
    monkeypatch.setattr(gen, "STOP_CHECK_STEPS", 37)
    out = tmp_path / "stopped.hdf5"
    add = gen._Recorder.add

    def signalled_at(step, signum):
        def add_then_signal(self, **row):
            add(self, **row)
            if self.n == step:
                os.kill(os.getpid(), signum)
        return add_then_signal

    def checkpointed_steps() -> int:
        return json.loads((checkpoint_dir(out) / "progress.json").read_text())["steps"]

    monkeypatch.setattr(gen._Recorder, "add", signalled_at(250, signal.SIGTERM))
    with pytest.raises(SystemExit) as stop:
        gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)
    assert stop.value.code == 128 + signal.SIGTERM and not out.exists()
    assert 250 <= checkpointed_steps() < 250 + 37 and checkpointed_steps() % SMALL["eval_every"] != 0

    monkeypatch.setattr(gen._Recorder, "add", signalled_at(450, signal.SIGINT))
    with pytest.raises(KeyboardInterrupt) as interrupt:  # a KeyboardInterrupt for Python callers, with its checkpoint
        gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)
    assert isinstance(interrupt.value, gen.GenerationInterrupted) and 450 <= interrupt.value.step < 450 + 37
    assert checkpointed_steps() == interrupt.value.step and "rerun the same command" in str(interrupt.value)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are put back

    monkeypatch.setattr(gen._Recorder, "add", add)
    gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)
    resumed, meta = read(out)
    expected, expected_meta = read(reference)
    for key in KEYS:
        np.testing.assert_array_equal(resumed[key], expected[key], err_msg=key)
    np.testing.assert_array_equal(meta["learning_curve_scores"], expected_meta["learning_curve_scores"])


def test_a_compact_checkpoint_resumes_bit_identically(reference, tmp_path):
    """compact_checkpoint drops SB3's pickled replay buffer; the run rebuilt from the record goes on exactly."""
    out = tmp_path / "compact.hdf5"
    gen.generate("hopper-medium-replay", max_steps=400, out=out, **SMALL)
    ckpt = checkpoint_dir(out)
    compact_checkpoint(ckpt)
    assert not (ckpt / "replay.pkl").exists()
    with np.load(ckpt / "replay_patch.npz") as patch:  # only the episodes' true last next observations differ
        assert len(patch["next_observations_rows"]) > 0 and len(patch["observations_rows"]) == len(patch["rewards_rows"]) == 0
    with pytest.raises(UserError, match="no generation checkpoint with a replay buffer"):
        compact_checkpoint(ckpt)  # already compact
    gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)
    resumed, expected = read(out)[0], read(reference)[0]
    for key in KEYS:
        np.testing.assert_array_equal(resumed[key], expected[key], err_msg=key)


def test_each_session_records_its_cpu_and_versions(tmp_path, monkeypatch):
    """A resume under another MuJoCo (or CPU) warns and starts a session in metadata/sessions; one from a checkpoint
    made before sessions were recorded keeps that session's CPU, its versions null."""
    out = tmp_path / "sessions.hdf5"
    gen.generate("hopper-medium-replay", max_steps=400, out=out, **SMALL)
    here = gen._versions()
    [first] = json.loads(read(out)[1]["sessions"])
    assert first == {"from_step": 0, "cpu": gen.cpu.describe(), "versions": here} and here["mujoco_version"]

    state_file = checkpoint_dir(out) / "state.pkl"  # rewritten as a checkpoint of the older format
    state = pickle.loads(state_file.read_bytes())
    state["machines"] = ["An older CPU"]
    del state["sessions"]
    state_file.write_bytes(pickle.dumps(state))
    with pytest.warns(UserWarning, match="continues at step 400, on .*, the versions it ran with before were not recorded"):
        gen.generate("hopper-medium-replay", max_steps=600, out=out, **SMALL)

    monkeypatch.setattr(gen, "_versions", lambda: {**here, "mujoco_version": "9.9.9"})
    with pytest.warns(UserWarning, match=rf"continues at step 600, mujoco {here['mujoco_version']} → 9\.9\.9"):
        gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL)
    meta = read(out)[1]
    sessions = json.loads(meta["sessions"])
    assert [(s["from_step"], s["cpu"]) for s in sessions] == [(None, "An older CPU"), (400, gen.cpu.describe()), (600, gen.cpu.describe())]
    assert sessions[0]["versions"] is None and sessions[1]["versions"] == here
    assert sessions[2]["versions"]["mujoco_version"] == meta["mujoco_version"].decode() == "9.9.9"  # the last session's
    assert meta["generated_on"].decode() == f"An older CPU; then {gen.cpu.describe()}"


def test_one_generation_of_a_file_at_a_time_and_its_checkpoint_kept(tmp_path):
    """While a generation holds a file's lock, another (resuming, or --no-resume, which would delete the checkpoint)
    is refused before it touches anything; an --out that cannot be written is refused before SAC starts."""
    out = tmp_path / "locked.hdf5"
    ckpt = checkpoint_dir(out)
    ckpt.mkdir()
    (ckpt / "state.pkl").write_bytes(b"the first generation's")
    with gen.generation_lock(out):
        for resume in (True, False):
            with pytest.raises(UserError, match=rf"{out} is in use by pid {os.getpid()} .*one process at a time"):
                gen.generate("hopper-medium-replay", max_steps=CAP, out=out, resume=resume, **SMALL)
        assert (ckpt / "state.pkl").read_bytes() == b"the first generation's"
        shutil.rmtree(ckpt)
        with h5py.File(out, "w") as f:  # a finished generation: returned as it is, without the lock (a read-only store)
            f["metadata/generated_locally"] = True
        assert gen.generate("hopper-medium-replay", max_steps=CAP, out=out, **SMALL) == out
    assert not (tmp_path / ".locked.hdf5.lock").exists()
    with gen.generation_lock(out):  # released: free to take again
        pass

    (tmp_path / "a-file").write_text("")
    with pytest.raises(UserError, match="a-file is a file, not a folder.*no SAC run started"):
        gen.generate("hopper-medium-replay", max_steps=CAP, out=tmp_path / "a-file" / "x.hdf5", **SMALL)


HOLDER = ("import sys\nfrom pathlib import Path\nfrom geo_data.generate import generation_lock\n"
          "with generation_lock(Path(sys.argv[1])):\n    print('locked', flush=True)\n    sys.stdin.read()\n")


def test_geo_data_generate_beside_another_process_generating_the_file_is_one_error_line(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from click.testing import CliRunner

    from geo_data.cli import main

    out = tmp_path / "busy.hdf5"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, cwd=Path(__file__).parents[1])
    try:
        assert holder.stdout.readline().strip() == "locked"
        result = CliRunner().invoke(main, ["generate", "hopper", "--max-steps", "150", "--out", str(out), "--no-progress"])
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert lines[0].startswith(f"error: {out} is in use by pid {holder.pid} ")
    finally:
        holder.kill()
        holder.wait()
    assert not checkpoint_dir(out).exists()  # nothing started


def test_a_replay_buffer_that_is_not_the_record_is_not_compacted(tmp_path):
    from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

    out = tmp_path / "edited.hdf5"
    gen.generate("hopper-medium-replay", max_steps=300, out=out, **SMALL)
    ckpt = checkpoint_dir(out)
    buffer = load_from_pkl(ckpt / "replay.pkl")
    buffer.rewards[5] += 1.0
    save_to_pkl(ckpt / "replay.pkl", buffer)
    files = {f.name: f.read_bytes() for f in ckpt.iterdir()}
    with pytest.raises(UserError, match="rewards are not the recorded steps"):
        compact_checkpoint(ckpt)
    assert {f.name: f.read_bytes() for f in ckpt.iterdir()} == files


def test_stops_at_target_and_keeps_finished_file(tmp_path):
    import torch

    out = tmp_path / "reached.hdf5"
    threads = torch.get_num_threads()
    path = gen.generate("hopper", max_steps=CAP, target_score=-1000, out=out, threads=3, **{**SMALL, "eval_every": 100})
    assert torch.get_num_threads() == threads  # the run's own thread count does not leak out
    arrays, meta = read(path)
    assert meta["reached_target"] and meta["steps"] == 100 and len(arrays["rewards"]) == 100
    assert not checkpoint_dir(out).exists()  # finished: the checkpoint is gone
    stamp = out.stat().st_mtime_ns
    assert gen.generate("hopper", max_steps=CAP, target_score=-1000, out=out, **{**SMALL, "eval_every": 100}) == out
    assert out.stat().st_mtime_ns == stamp  # rerunning returns the finished file untouched


def test_task_names():
    assert gen.resolve_task("walker2d") == gen.resolve_task("walker2d-medium-replay-gen") == "walker2d-medium-replay"
    assert gen.dataset_name("halfcheetah-medium-replay") == "halfcheetah-medium-replay-gen"
    with pytest.raises(UserError, match="generatable tasks are"):
        gen.resolve_task("hopper-medium-v2")


def test_registered_names_load_from_store(reference, tmp_path, monkeypatch):
    from geo_data.registry import known, load_dataset

    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path))
    info = known()["hopper-medium-replay-gen"]
    assert info.source == "generated" and info.generatable and not info.downloadable and info.locate() is None
    with pytest.raises(UserError, match="geo-data generate hopper-medium-replay"):
        load_dataset("hopper-medium-replay-gen")

    (tmp_path / "hopper-medium-replay-gen.hdf5").write_bytes(reference.read_bytes())
    data = load_dataset("hopper-medium-replay-gen")
    arrays, _ = read(reference)
    assert len(data) == CAP and data.obs_dim == 11 and data.action_dim == 3
    np.testing.assert_array_equal(data.observations, arrays["observations"])
    np.testing.assert_array_equal(data.terminals, arrays["terminals"])
    np.testing.assert_array_equal(data.episode_ends, arrays["terminals"] | arrays["timeouts"])
    assert data.metadata["generated_locally"] is True and data.metadata["env_id"] == "Hopper-v5"
    assert data.env_id == "Hopper-v5" and data.name == "hopper-medium-replay-gen"


def test_cli_generate_and_errors(tmp_path):
    from click.testing import CliRunner

    from geo_data.cli import main

    runner = CliRunner()
    out = tmp_path / "cli.hdf5"
    args = ["generate", "hopper-medium-replay", "--max-steps", "150", "--learning-starts", "100", "--eval-every", "150",
            "--eval-episodes", "1", "--buffer-size", "500", "--out", str(out), "--no-progress"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"{out}: 150 transitions" in result.output and "NOT reached" in result.output
    assert read(out)[1]["steps"] == 150

    for bad, message in ((["generate", "pong"], "cannot generate 'pong'"), (["generate", "hopper", "--max-steps", "0"], "must be positive")):
        result = runner.invoke(main, bad)
        assert result.exit_code == 2 and result.output.strip().splitlines() == [f"error: {result.output.strip()[7:]}"]
        assert message in result.output and "Traceback" not in result.output
    help_text = runner.invoke(main, ["generate", "--help"]).output
    assert "[default: 1000000]" in help_text and "--threads" in help_text


def test_cli_list_info_fetch(reference, tmp_path, monkeypatch):
    import urllib.error
    import urllib.request

    from click.testing import CliRunner

    from geo_data.cli import main

    runner = CliRunner()
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path))
    (tmp_path / "hopper-medium-replay-gen.hdf5").write_bytes(reference.read_bytes())
    shutil.copytree(checkpoint_dir(reference), tmp_path / ".halfcheetah-medium-replay-gen.ckpt")  # a run under way
    result = runner.invoke(main, ["list"])
    assert result.exit_code == 0, result.output
    rows = {line.split()[0]: line.split() for line in result.output.splitlines()[1:]}
    assert rows["hopper-medium-replay-gen"][1:3] == ["generated", str(tmp_path / "hopper-medium-replay-gen.hdf5")]
    assert rows["hopper-medium-replay-gen"][-2:] == ["no", "yes"]
    assert rows["walker2d-medium-replay-gen"][1:] == ["generated", "-", "no", "yes"]
    assert f"- (unfinished: checkpoint at {CAP} steps, last score" in result.output.split("halfcheetah-medium-replay-gen", 1)[1].splitlines()[0]
    assert rows["hopper-medium-replay-v2"][1] == "D4RL" and rows["hopper-medium-replay-v2"][-2:] == ["yes", "no"]

    result = runner.invoke(main, ["info", "hopper-medium-replay-gen", "--plot", str(tmp_path / "fig" / "hopper.png")])
    assert result.exit_code == 0, result.output
    assert f"transitions: {CAP}" in result.output and "normalised" in result.output and "generated_locally: True" in result.output
    assert (tmp_path / "fig" / "hopper.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def offline(*args, **kwargs):
        raise urllib.error.URLError("no route to host")

    monkeypatch.setattr(urllib.request, "urlopen", offline)
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    result = runner.invoke(main, ["fetch", "hopper-medium-replay-v2"])
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert result.output.startswith("error: could not download") and "no route to host" in result.output
    assert not list(tmp_path.glob("hopper_medium_replay*"))  # no half-written file
    result = runner.invoke(main, ["fetch", "hopper-medium-replay-v9"])
    assert result.exit_code == 2 and result.output.startswith("error: unknown D4RL dataset")


def test_dataset_figure_draws_every_episode_and_the_evaluation_curve(reference, tmp_path, monkeypatch):
    from geo_data import figures
    from geo_data.registry import load_dataset
    from geo_data.scores import normalized_score

    drawn = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: drawn.append(fig) or path)
    data = load_dataset(str(reference))
    scores = normalized_score("hopper", data.episode_returns())
    figures.dataset_figure(data, tmp_path / "unused.png", scores)
    left, right = drawn[0].axes
    points = left.collections[0].get_offsets()
    np.testing.assert_array_equal(points[:, 0], [s.start for s in data.episode_slices()])
    np.testing.assert_allclose(points[:, 1], scores)
    curve = left.lines[0]
    np.testing.assert_array_equal(curve.get_xdata(), data.metadata["learning_curve_steps"])
    np.testing.assert_allclose(curve.get_ydata(), data.metadata["learning_curve_scores"])
    assert sum(p.get_height() for p in right.patches) == len(scores)
    assert [line.get_label() for line in left.lines] == ["evaluation (deterministic policy)", "target"]
    data.metadata["target_score"] = np.inf  # --rule d4rl-size: no target to draw (nor to name in the legend)
    figures.dataset_figure(data, tmp_path / "unused.png", scores)
    assert [line.get_label() for line in drawn[1].axes[0].lines] == ["evaluation (deterministic policy)"]


def test_stage1_and_stage2_read_the_generated_file(reference, tmp_path, monkeypatch):
    """geo-build's build_penalties and a few geo-train steps (no evaluation env) on the generated dataset."""
    import json as json_

    from geo_data.registry import load_dataset
    from penalty_builder.build import build_penalties, build_table
    from trainer.loop import TrainConfig, train

    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path))
    (tmp_path / "hopper-medium-replay-gen.hdf5").write_bytes(reference.read_bytes())
    data = load_dataset("hopper-medium-replay-gen")
    result = build_penalties(data, k=5, progress=False)
    assert len(result.columns["penalty"]) == CAP and np.all(result.columns["penalty"] >= 0)
    assert result.meta["dataset_fingerprint"] == data.fingerprint

    table = build_table("hopper-medium-replay-gen", out=tmp_path / "table.parquet", k=5, progress=False)
    run = train(TrainConfig(penalties=str(table), env="none", steps=20, eval_every=10, log_every=5,
                            checkpoint_every=1000, out=str(tmp_path / "run"), device="cpu", progress=False))
    summary = json_.loads((run / "summary.json").read_text())
    assert summary["finished"] and summary["steps_done"] == 20 and summary["dataset"].startswith("hopper-medium-replay-gen")


def test_recording_sac_is_sb3_sac_bit_for_bit():
    """Recording changes nothing SB3's SAC does: the same seed gives the same replay buffer and weights."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    def trained(cls):
        env = DummyVecEnv([lambda: gym.make("Hopper-v5")])
        model = cls("MlpPolicy", env, learning_starts=100, buffer_size=500, batch_size=32, seed=1, device="cpu",
                    policy_kwargs={"net_arch": [32, 32]})
        model.recorder = gen._Recorder(250, 11, 3, 6, 6)
        model.learn(250)
        return model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as generate() does: many threads on small nets only contend
    try:
        recording, plain = trained(gen._recording_sac_class()), trained(SAC)
    finally:
        torch.set_num_threads(threads)
    for key in ("observations", "next_observations", "actions", "rewards", "dones"):
        np.testing.assert_array_equal(getattr(recording.replay_buffer, key), getattr(plain.replay_buffer, key), err_msg=key)
    assert all(torch.equal(p, q) for p, q in zip(recording.policy.parameters(), plain.policy.parameters()))
    recorded = recording.recorder.filled()
    np.testing.assert_array_equal(recorded["observations"], plain.replay_buffer.observations[:250, 0].astype(np.float32))
    np.testing.assert_array_equal(recorded["actions"], plain.replay_buffer.actions[:250, 0])


def test_the_registry_names_the_tasks_generate_has_a_protocol_for():
    from geo_data.generate import MEDIUM_SCORE
    from geo_data.registry import TASKS

    assert sorted(TASKS) == sorted(f"{family}-medium-replay" for family in MEDIUM_SCORE)


def test_a_generation_cut_short_is_never_taken_for_the_finished_dataset(reference, tmp_path, monkeypatch):
    """--max-steps cut the reference short of its rule's stop: geo-data list says so, a plan that wants the full
    regeneration generates (continues) it, and its provenance says UNFINISHED, where a capped plan's own does not."""
    from click.testing import CliRunner

    from geo_data.cli import main
    from geo_reproduce import plan as plans, provenance

    assert gen.complete(reference) is False and gen.complete(tmp_path / "absent.hdf5") is True
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path))
    shutil.copy(reference, tmp_path / "hopper-medium-replay-gen.hdf5")
    listed = CliRunner().invoke(main, ["list"]).output.split("hopper-medium-replay-gen ", 1)[1].splitlines()[0]
    assert "UNFINISHED: cut short by --max-steps" in listed
    monkeypatch.setattr(plans, "located", lambda name: reference)
    full = plans.DataJob("hopper-medium-replay", "generate-full", "hopper-medium-replay-d4rlsize-gen")
    assert full.needs_generation and "cut short by --max-steps before medium's score" in full.describe()
    assert "UNFINISHED" in full.describe()
    found = {"hopper-medium-replay-d4rlsize-gen": reference}  # the cut-short file where the plan looks for Table 1's
    resolved = plans.resolve_data("hopper", plans.PROFILES["cpu"], found.get)
    assert resolved.kind == "generate-full" and resolved.needs_generation
    assert plans.resolve_data("hopper", plans.PROFILES["cpu"], {"hopper-medium-replay-gen": reference}.get).kind != "full-regeneration"
    capped = plans.DataJob("hopper-medium-replay", "capped-regeneration", str(reference), cap=CAP)
    assert not capped.needs_generation and "UNFINISHED" not in capped.describe()  # cut at its cap by design
    stop = provenance.sac_stop(reference)
    assert stop["complete"] is False and "complete" not in (provenance.sac_stop(None) or {})


@pytest.mark.parametrize("flags, said", [
    (["--seed", "-1"], "--seed -1: expected 0 to 2**32 - 1"),
    (["--max-steps", "1000000000000"], "at most 20,000,000"),
    (["--buffer-size", "-5"], "--buffer-size -5"), (["--learning-starts", "-3"], "--learning-starts -3"),
    (["--target-score", "nan"], "--target-score nan"), (["--checkpoint-every", "nan"], "--checkpoint-every nan"),
    (["--out", "x.csv"], "name it .hdf5 or .h5"),
])
def test_generates_arguments_are_checked_before_sac_starts(tmp_path, monkeypatch, flags, said):
    from click.testing import CliRunner

    from geo_data.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("GEO_DATASETS_DIR", str(tmp_path / "store"))
    result = CliRunner().invoke(main, ["generate", "hopper-medium-replay", "--no-progress", *flags])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and said in result.output, result.output
    assert not list(tmp_path.iterdir())


def test_sb3s_import_says_nothing_of_the_legacy_gym(tmp_path):
    import subprocess
    import sys

    pytest.importorskip("gym", reason="the legacy gym (icu-sepsis's dependency) is what prints the notice")
    code = "from geo_common.envs import mute_gyms_notice; mute_gyms_notice(); import stable_baselines3"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert done.returncode == 0 and "Gym has been unmaintained" not in done.stderr, done.stderr
