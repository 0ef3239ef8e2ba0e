"""geo-train's parts on synthetic data: the gather, λ rescaling, splits, batched-seed independence, layering."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from geo_common.errors import UserError
from geo_data.table import rescaled_penalty
from geo_data.transitions import Transitions
from trainer.algos import algorithm_class
from trainer.config import layered, task_name
from trainer.replay import DeviceReplay, sample_generators, state_normalisation

torch.set_num_threads(1)


def synthetic(n=3000, ds=11, da=3, seed=0, **extra) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.normal(2.0, 3.0, size=(n, ds)).astype(np.float32)
    actions, rewards, next_obs = rng.uniform(-1, 1, (n, da)), rng.normal(1.0, 1.0, n), obs + rng.normal(0, 0.1, (n, ds))
    terminals = rng.random(n) < 0.01
    return Transitions(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=next_obs,
        terminals=terminals,
        episode_ends=terminals | (np.arange(n) % 100 == 99),  # a terminal ends its episode
        name="hopper-medium-replay-v2",
        **extra,
    )


def test_gather_is_c_times_r_minus_p_at_the_sampled_indices():
    t = synthetic()
    penalty = np.random.default_rng(1).exponential(0.5, len(t)).astype(np.float32)
    replay = DeviceReplay(t, "cpu", penalty=penalty, reward_scale=0.37)
    batch = replay.sample(256, sample_generators([0, 1, 2], "cpu"))
    idx = batch.indices.numpy()
    assert idx.shape == (3, 256)
    np.testing.assert_allclose(batch.rewards.numpy(), 0.37 * (t.rewards[idx] - penalty[idx]), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(batch.penalties.numpy(), penalty[idx])
    np.testing.assert_array_equal(batch.actions.numpy(), t.actions[idx])
    np.testing.assert_array_equal(batch.dones.numpy(), t.terminals[idx].astype(np.float32))
    # Observations are normalised once with μ, σ + 1e-3.
    mean, std = t.observations.mean(0), t.observations.std(0) + 1e-3
    np.testing.assert_allclose(batch.next_observations.numpy(), (t.next_observations[idx] - mean) / std, rtol=1e-4, atol=1e-4)
    # The penalty lives on the device as one contiguous tensor, moved once.
    assert replay.penalty.is_contiguous() and replay.penalty.shape == (len(t),)
    paper = DeviceReplay(t, "cpu", penalty=penalty, reward_scale=0.37, scale_penalty=False).gather(batch.indices)
    np.testing.assert_allclose(paper.rewards.numpy(), 0.37 * t.rewards[idx] - penalty[idx], rtol=1e-6, atol=1e-6)


def test_each_seed_samples_from_its_own_stream():
    replay = DeviceReplay(synthetic(), "cpu")
    both = replay.sample_indices(64, sample_generators([5, 9], "cpu"))
    alone = replay.sample_indices(64, sample_generators([9], "cpu"))
    np.testing.assert_array_equal(both[1].numpy(), alone[0].numpy())
    assert not torch.equal(both[0], both[1])


def test_split_column_restricts_sampling_to_train_rows_but_keys_the_full_table():
    split = np.repeat([0, 1, 2], 1000)
    np.random.default_rng(0).shuffle(split)
    t = synthetic(extras={"split": split})
    penalty = np.arange(len(t), dtype=np.float32)
    replay = DeviceReplay(t, "cpu", penalty=penalty)
    batch = replay.sample(4096, sample_generators([0], "cpu"))
    idx = batch.indices.numpy().ravel()
    assert set(split[idx]) == {0}
    assert len(np.unique(idx)) > 900  # covers the train rows, not a fixed few
    np.testing.assert_array_equal(batch.penalties.numpy().ravel(), penalty[idx])


def test_state_normalisation_is_fitted_on_split_0_alone():
    split = np.random.default_rng(2).choice([0, 1, 2], size=3000, p=[0.7, 0.1, 0.2])
    t = synthetic(extras={"split": split})
    train, held = split == 0, split != 0
    replay = DeviceReplay(t, "cpu")
    obs = t.observations.astype(np.float64)
    np.testing.assert_allclose(replay.obs_mean, obs[train].mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(replay.obs_std, obs[train].std(0) + 1e-3, rtol=1e-6, atol=1e-6)
    assert replay.obs_mean.dtype == replay.obs_std.dtype == np.float32
    # The held-out rows are normalised with the same μ, σ (the evaluators get replay.obs_mean / obs_std).
    np.testing.assert_allclose(replay.observations.numpy()[held], (t.observations[held] - replay.obs_mean) / replay.obs_std,
                               rtol=1e-5, atol=1e-5)
    # Moving held-out records far away changes nothing the trainer sees.
    moved = t.observations.copy()
    moved[held] += 1e3
    t2 = Transitions(observations=moved, actions=t.actions, rewards=t.rewards, next_observations=t.next_observations,
                     terminals=t.terminals, episode_ends=t.episode_ends, name=t.name, extras={"split": split})
    other = DeviceReplay(t2, "cpu")
    np.testing.assert_array_equal(other.obs_mean, replay.obs_mean)
    np.testing.assert_array_equal(other.obs_std, replay.obs_std)
    np.testing.assert_array_equal(other.observations.numpy()[train], replay.observations.numpy()[train])
    # Without a split: every row, exactly as state_normalisation always did.
    plain = DeviceReplay(synthetic(), "cpu")
    mean, std = state_normalisation(synthetic().observations)
    np.testing.assert_array_equal(plain.obs_mean, mean)
    np.testing.assert_array_equal(plain.obs_std, std)
    np.testing.assert_allclose(plain.obs_mean, obs.mean(0), rtol=1e-6, atol=1e-6)  # synthetic() is t without its split


def test_lambda_rescale_equals_a_rebuild_at_the_new_lambda():
    from penalty_builder.build import build_penalties

    t = synthetic(n=1500)
    built = {lam: build_penalties(t, k=10, alpha=0.3, lambda_base=lam, index="flat").columns["penalty"] for lam in (0.1, 0.45)}
    torch.set_num_threads(1)  # FAISS set OpenMP's (shared) thread count to every core
    assert built[0.1].max() > 0
    np.testing.assert_allclose(rescaled_penalty(built[0.1], 0.1, 0.45), built[0.45], rtol=1e-5, atol=1e-6)
    assert rescaled_penalty(built[0.1], 0.1, None) is not None
    np.testing.assert_array_equal(rescaled_penalty(built[0.1], 0.1, None), built[0.1])


@pytest.mark.parametrize("algo", ["iql", "cql", "bc"])
def test_member_zero_of_two_seeds_follows_a_one_seed_run(algo):
    """Batched seeds: same init, same sample stream, same noise ⇒ the same losses; the other member differs."""
    t = synthetic(n=2000)
    cls = algorithm_class("continuous", algo)
    small = {"iql": {"hidden": (32, 32)}, "bc": {"hidden": (32, 32)}, "cql": {"q_hidden": (32, 32), "actor_hidden": (32, 32)}}[algo]
    runs = {}
    for seeds in ([0], [0, 1]):
        model = cls(cls.Config(**small), t.obs_dim, t.action_dim, seeds, "cpu", total_steps=100)
        replay = DeviceReplay(t, "cpu", penalty=np.full(len(t), 0.2, np.float32))
        gens = sample_generators(seeds, "cpu")
        runs[len(seeds)] = [model.update(replay.sample(64, gens)) for _ in range(15)]
    for one, two in zip(runs[1], runs[2]):
        for name in one:
            torch.testing.assert_close(two[name][0], one[name][0], rtol=1e-4, atol=1e-5)
    last = runs[2][-1]
    loss = "q_loss" if algo != "bc" else "actor_loss"
    assert not torch.allclose(last[loss][0], last[loss][1])


def test_iql_learns_a_value_and_actions_within_bounds():
    t = synthetic(n=2000)
    cls = algorithm_class("continuous", "iql")
    model = cls(cls.Config(hidden=(32, 32)), t.obs_dim, t.action_dim, [0, 1], "cpu", total_steps=300)
    replay = DeviceReplay(t, "cpu")
    gens = sample_generators([0, 1], "cpu")
    first = model.update(replay.sample(128, gens))
    for _ in range(300):
        last = model.update(replay.sample(128, gens))
    assert (last["q_loss"] < first["q_loss"]).all()
    # V tracks the expectile of Q: with mean reward 1 and γ = 0.99 it rises towards positive values.
    assert (last["v_mean"] > first["v_mean"]).all()
    actions = model.act(replay.observations[:50].expand(2, -1, -1))
    assert actions.shape == (2, 50, 3) and actions.abs().max() <= 1.0
    # The cosine schedule spans the run.
    assert model.actor_optimizer.param_groups[0]["lr"] < 1e-5


def test_task_names_and_hopper_overrides(tmp_path):
    assert task_name("hopper-medium-replay-v2") == task_name("hopper-medium-replay-gen") == "hopper-medium-replay"
    iql = algorithm_class("continuous", "iql")
    cfg, settings, files = layered("geo-iql", iql.Config, "hopper-medium-replay-v2")
    assert cfg.deterministic and cfg.tau == 0.001 and settings.normalize_reward
    assert settings.lambda_base == 0.3 and files[0].endswith("hopper-medium-replay.toml")
    cfg, settings, _ = layered("iql", iql.Config, "walker2d-medium-replay-v2")
    assert not cfg.deterministic and cfg.tau == 0.005 and settings.lambda_base is None
    # --config FILE over the task file, flags over both; default.toml for unknown tasks.
    extra = tmp_path / "x.toml"
    extra.write_text("[common]\nbatch_size = 64\n[iql]\nbeta = 10\nhidden = [64, 64]\n[geo-iql]\nlambda_base = 0.7\n")
    cfg, settings, files = layered("geo-iql", iql.Config, "hopper-medium-replay-v2", extra, {"lambda_base": 2.0})
    assert (cfg.beta, cfg.hidden, cfg.tau, settings.batch_size, settings.lambda_base) == (10.0, (64, 64), 0.001, 64, 2.0)
    cfg, settings, files = layered("iql", iql.Config, "my-robot-v0")
    assert cfg == iql.Config() and files[0].endswith("default.toml")
    extra.write_text("[iql]\nbetta = 3\n")
    with pytest.raises(UserError, match="betta"):
        layered("iql", iql.Config, "hopper-medium-replay-v2", extra)
    extra.write_text("[iql]\ndeterministic = 1\n")
    with pytest.raises(UserError, match="deterministic must be bool"):
        layered("iql", iql.Config, "hopper-medium-replay-v2", extra)


def _bf16_rounds() -> bool:
    from trainer.nets import bf16_support

    return bf16_support() != "none"


# Where oneDNN's bf16 mode computes fp32, test_precision_and_jobs checks that bf16 is not claimed.
needs_bf16 = pytest.mark.skipif(not _bf16_rounds(), reason="oneDNN's bf16 mode computes fp32 on this CPU")


def _rounding(reduced: torch.Tensor, exact: torch.Tensor) -> float:
    """The bf16 mode's largest deviation from fp32, relative to the result's scale: ≈ 1e-3 where it rounds the inputs
    to bfloat16 (8 bits of mantissa), 0 or ≈ 1e-7 where it computes fp32 (on an AVX512-BF16 Zen 4 the mode takes
    another fp32 kernel, bit-different from the plain one)."""
    reduced, exact = reduced.detach(), exact.detach()
    return float((reduced - exact).abs().max() / exact.abs().max())


def test_the_bf16_probe_matches_what_the_bf16_mode_computes():
    """bf16_support() says "none" exactly where the mode computes a random 256-wide batched matmul to fp32's
    accuracy."""
    from trainer.nets import _matmul_precision

    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(3, 256, 256, generator=g), torch.randn(3, 256, 256, generator=g), torch.randn(3, 1, 256, generator=g)
    with _matmul_precision("bf16"):
        reduced = torch.baddbmm(b, x, w)
    assert (_rounding(reduced, torch.baddbmm(b, x, w)) > 1e-4) == _bf16_rounds()


# bf16 tensors round on every CPU (emulated where it has no bf16 units); oneDNN's mode only where it rounds.
BF16_PRECISIONS = [pytest.param("bf16", marks=needs_bf16), "bf16-tensors"]


@pytest.mark.parametrize("precision", BF16_PRECISIONS)
@pytest.mark.parametrize("algo", ["iql", "bc", "cql"])
def test_bf16_gives_the_fp32_losses_on_a_fixed_batch(algo, precision):
    """Both bf16 precisions (bf16 inputs, float32 accumulation in the hidden matmuls) stay within 1% of fp32."""
    from trainer.nets import set_precision

    t = synthetic(n=2000)
    cls = algorithm_class("continuous", algo)
    replay = DeviceReplay(t, "cpu", penalty=np.full(len(t), 0.2, np.float32))
    batch = replay.sample(256, sample_generators([0, 1], "cpu"))
    losses = {}
    for computed in ("fp32", precision):
        model = cls(cls.Config(), t.obs_dim, t.action_dim, [0, 1], "cpu", total_steps=100)
        set_precision(model.networks().values(), computed)
        losses[computed] = [model.update(batch) for _ in range(3)]  # the same batch: updates compound any gap
    for fp32, bf16 in zip(losses["fp32"], losses[precision]):
        for name, value in fp32.items():
            assert bf16[name].dtype == torch.float32
            torch.testing.assert_close(bf16[name], value, rtol=1e-2, atol=1e-3, msg=f"{algo} {name}")
    assert any(not torch.equal(losses[precision][-1][k], losses["fp32"][-1][k]) for k in losses["fp32"][-1])  # bf16 ran


@pytest.mark.parametrize("out", [1, 3, 6])
def test_a_narrow_layer_computes_baddbmm_with_exact_gradients(out):
    """The output layers' rearranged products (trainer.nets._NarrowBaddbmm) against torch's baddbmm, in float64."""
    from trainer.nets import _NarrowBaddbmm

    g = torch.Generator().manual_seed(out)
    b, x, w = (torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)
               for shape in ((3, 1, out), (3, 9, 7), (3, 7, out)))
    torch.testing.assert_close(_NarrowBaddbmm.apply(b, x, w), torch.baddbmm(b, x, w))
    assert torch.autograd.gradcheck(_NarrowBaddbmm.apply, (b, x, w))


@pytest.mark.parametrize("algo", ["iql", "geo-iql", "bc", "cql"])
def test_the_narrow_output_layers_give_the_losses_of_plain_baddbmm(algo, monkeypatch):
    """The fast path for the ≤ 16-wide output layers (on the CPU) changes only the order of float32 sums."""
    from trainer import nets

    t = synthetic(n=2000)
    cls = algorithm_class("continuous", algo)
    replay = DeviceReplay(t, "cpu", penalty=np.full(len(t), 0.2, np.float32))
    batch = replay.sample(64, sample_generators([0, 1], "cpu"))  # 64, not 256: CQL's sampled actions make big batches slow
    losses, calls, apply = {}, [], nets._NarrowBaddbmm.apply
    monkeypatch.setattr(nets._NarrowBaddbmm, "apply", lambda *args: calls.append(1) or apply(*args))
    for path, narrow in (("fast", nets.NARROW_OUT), ("plain", 0)):
        monkeypatch.setattr(nets, "NARROW_OUT", narrow)
        model = cls(cls.Config(), t.obs_dim, t.action_dim, [0, 1], "cpu", total_steps=100)
        before = len(calls)
        losses[path] = [model.update(batch) for _ in range(3)]
        assert (len(calls) > before) == (path == "fast")
    for fast, plain in zip(losses["fast"], losses["plain"]):
        for name, value in plain.items():
            torch.testing.assert_close(fast[name], value, rtol=1e-4, atol=1e-5, msg=f"{algo} {name}")


def test_bf16_keeps_every_tensor_float32_and_the_output_layer_exact():
    from trainer.nets import EnsembleMLP, member_generators, set_precision

    net = EnsembleMLP(5, 1, member_generators([0, 1]), hidden=(64, 64))
    x = torch.randn(2, 32, 5)
    exact = net(x)
    set_precision([net], "bf16")
    y = net(x)
    y.sum().backward()
    assert y.dtype == torch.float32 and all(p.grad.dtype == torch.float32 for p in net.parameters())
    assert (_rounding(y, exact) > 1e-4) == _bf16_rounds()  # rounded where the CPU rounds, fp32 where it cannot
    torch.testing.assert_close(y, exact, rtol=2e-2, atol=2e-2)
    with pytest.raises(ValueError):
        set_precision([net], "fp16")


def _bf16(t: torch.Tensor) -> torch.Tensor:
    """t rounded to bfloat16, held in float64: the inputs a bf16 matmul sees."""
    return t.detach().to(torch.bfloat16).double()


def test_a_bf16_tensors_layer_is_the_float64_product_of_bf16_rounded_inputs():
    """trainer.nets._Bf16Baddbmm against an independent float64 computation on the same bf16-rounded operands: the
    output within bf16's own rounding (2⁻⁸ relative), ∂W and ∂b float32 for their float32 masters."""
    from trainer.nets import _Bf16Baddbmm

    g = torch.Generator().manual_seed(3)
    b, x, w = (torch.randn(*shape, generator=g, requires_grad=True) for shape in ((2, 1, 48), (2, 40, 64), (2, 64, 48)))
    y = _Bf16Baddbmm.apply(b, x, w)
    assert y.dtype == torch.bfloat16
    expected = torch.baddbmm(_bf16(b), _bf16(x), _bf16(w))
    torch.testing.assert_close(y.double(), expected, rtol=2**-7, atol=1e-2)
    grad = torch.randn(y.shape, generator=g).to(torch.bfloat16)
    y.backward(grad)
    assert b.grad.dtype == w.grad.dtype == x.grad.dtype == torch.float32
    torch.testing.assert_close(w.grad.double(), _bf16(x).transpose(1, 2) @ grad.double(), rtol=2**-7, atol=1e-2)
    torch.testing.assert_close(x.grad.double(), grad.double() @ _bf16(w).transpose(1, 2), rtol=2**-7, atol=1e-2)
    torch.testing.assert_close(b.grad.double(), grad.double().sum(1, keepdim=True), rtol=1e-6, atol=1e-5)


def test_bf16_tensors_round_only_between_hidden_layers():
    """Hidden activations between the hidden matmuls are bfloat16; the input layer's output, the output and every
    parameter and gradient float32; the result within bf16 rounding of fp32's."""
    from trainer.nets import EnsembleMLP, member_generators, set_precision

    net = EnsembleMLP(5, 1, member_generators([0, 1]), hidden=(64, 64, 64))
    x = torch.randn(2, 32, 5)
    exact = net(x)
    seen = []
    for layer in net.linears:
        layer.register_forward_hook(lambda module, args, out: seen.append(out.dtype))
    set_precision([net], "bf16-tensors")
    y = net(x)
    y.sum().backward()
    assert seen == [torch.float32, torch.bfloat16, torch.bfloat16, torch.float32]
    assert y.dtype == torch.float32 and all(p.dtype == p.grad.dtype == torch.float32 for p in net.parameters())
    assert _rounding(y, exact) > 1e-4  # it rounded
    torch.testing.assert_close(y, exact, rtol=3e-2, atol=3e-2)


@pytest.mark.parametrize("algo", ["iql", "geo-iql", "cql"])
def test_fp32_training_never_enters_a_bf16_path(algo, monkeypatch):
    """fp32 runs (the long runs resumed across commits among them) compute as before the bf16 paths existed: neither
    bf16 Function is called in an update."""
    from trainer import nets

    def refuse(*args):
        raise AssertionError("a bf16 path in an fp32 update")

    for fn in (nets._Bf16Baddbmm, nets._ReducedPrecisionBaddbmm):
        monkeypatch.setattr(fn, "apply", refuse)
    t = synthetic(n=500)
    cls = algorithm_class("continuous", algo)
    batch = DeviceReplay(t, "cpu", penalty=np.full(len(t), 0.2, np.float32)).sample(32, sample_generators([0], "cpu"))
    cls(cls.Config(), t.obs_dim, t.action_dim, [0], "cpu", total_steps=10).update(batch)


THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


@pytest.mark.parametrize("user_value", [None, "0"])
def test_the_trainer_asks_torch_for_huge_pages_unless_the_user_said_otherwise(user_value):
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"} | ({"THP_MEM_ALLOC_ENABLE": user_value} if user_value else {})
    # a 64 MB tensor, touched: whether the kernel backs half of it or more with huge pages (AnonHugePages, in kB)
    probe = ("import os, trainer.loop, torch\n"
             "rollup = '/proc/self/smaps_rollup'\n"
             "huge = lambda: next((int(l.split()[1]) for l in open(rollup) if l.startswith('AnonHugePages')), 0) if os.path.exists(rollup) else 0\n"
             "before = huge(); t = torch.ones(2**24); print(os.environ['THP_MEM_ALLOC_ENABLE'], huge() - before > 2**15)")
    setting, backed = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True).stdout.split()
    assert setting == (user_value or "1")
    # Where the kernel gives huge pages only to memory that asks for them, torch asks exactly when the setting is on.
    if THP_MODE.is_file() and "[madvise]" in THP_MODE.read_text():
        assert backed == str(user_value is None)
