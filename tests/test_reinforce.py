"""reinforce.py: the loss, the warm-up and rollout baselines, the t-test, and real runs."""

import math

import pytest
import torch

import common
from common import AttentionModel, generate, make_env
from helpers import RESULT_KEYS, SHARED_TB_KEYS, TINY, read_run, run_in_process
from reinforce import Args, Diagnostics, RolloutBaseline, exponential_baseline, one_sided_paired_ttest, reinforce_loss
from reinforce import warmup_alpha


def test_reinforce_loss_on_hand_made_numbers():
    cost = torch.tensor([1.0, 2.0])
    baseline = torch.tensor([1.5, 1.5])
    log_likelihood = torch.tensor([-1.0, -2.0], requires_grad=True)
    loss, advantage = reinforce_loss(cost, baseline, log_likelihood)
    assert advantage.tolist() == [0.5, -0.5]  # the cheaper tour gets the positive advantage
    assert loss.item() == pytest.approx(-(0.5 * -1.0 + -0.5 * -2.0) / 2)
    loss.backward()
    assert log_likelihood.grad.tolist() == [-0.25, 0.25]  # descent raises the cheaper tour's log-prob


def test_exponential_baseline_and_warmup_blend():
    first = exponential_baseline(None, torch.tensor(10.0), 0.8)
    assert first.item() == 10.0
    assert exponential_baseline(first, torch.tensor(5.0), 0.8).item() == pytest.approx(0.8 * 10 + 0.2 * 5)
    assert [warmup_alpha(e, 1) for e in range(3)] == [0.0, 1.0, 1.0]
    assert [warmup_alpha(e, 2) for e in range(3)] == [0.0, 0.5, 1.0]
    assert warmup_alpha(0, 0) == 1.0


def test_one_sided_paired_ttest():
    candidate = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    baseline = candidate + torch.tensor([1.0, 2.0, 3.0, 0.0, -1.0])  # differences -1, -2, -3, 0, 1
    t, p = one_sided_paired_ttest(candidate, baseline)
    assert t == pytest.approx(-1.0 / (math.sqrt(2.5) / math.sqrt(5)))  # mean -1, sample std sqrt(2.5)
    assert p == pytest.approx(0.0786496, abs=1e-6)  # Phi(t)
    # The normal approximation at 10K pairs: Student's t with 9,999 dof has its 5% quantile at
    # -1.64500 and its 1% quantile at -2.32662 (t tables); the normal CDF gives p within 1e-4.
    g = torch.Generator().manual_seed(0)
    diff = torch.randn(10_000, generator=g, dtype=torch.float64)
    for quantile, level in [(-1.64500, 0.05), (-2.32662, 0.01)]:
        shifted = diff - diff.mean() + quantile * diff.std() / 100.0  # makes t exactly `quantile`
        t, p = one_sided_paired_ttest(shifted, torch.zeros_like(shifted))
        assert t == pytest.approx(quantile) and p == pytest.approx(level, abs=1e-4)
    assert one_sided_paired_ttest(torch.ones(4), torch.ones(4)) == (0.0, 0.5)


def test_rollout_baseline_warmup_rollout_and_replacement():
    env = make_env("tsp10")
    args = Args(env="tsp10", bl_eval_size=64, eval_batch_size=32)
    torch.manual_seed(0)
    policy = AttentionModel(env, embed_dim=32, n_layers=1, n_heads=4)
    gen = torch.Generator().manual_seed(0)
    baseline = RolloutBaseline(policy, env, args, torch.device("cpu"), None)
    inst = generate(env, 8, "cpu", gen)
    cost = torch.arange(8.0)
    assert baseline(inst, cost, epoch=0).item() == pytest.approx(3.5)  # epoch 0: the batch mean alone
    rollout = baseline(inst, cost, epoch=1)  # afterwards: the frozen policy's greedy cost per instance
    with torch.no_grad():
        greedy = policy.eval().greedy(inst).actions
    from common import tour_cost

    assert torch.allclose(rollout, tour_cost(env, inst, greedy)[:, 0])
    # An identical policy is not significantly better: the baseline stays.
    info = baseline.epoch_callback(policy)
    assert info["updated"] == 0.0 and info["p_value"] == 0.5
    # A baseline made worse on purpose is beaten: it is replaced and its evaluation set redrawn.
    old_set = baseline.eval_set["locs"].clone()
    baseline.eval_costs = baseline.eval_costs + 1.0
    info = baseline.epoch_callback(policy)
    assert info["updated"] == 1.0 and info["p_value"] < 1e-6
    assert not torch.equal(baseline.eval_set["locs"], old_set)
    assert baseline.eval_costs.mean().item() == pytest.approx(info["candidate_cost"], rel=0.3)


@pytest.mark.parametrize("env", ["tsp10", pytest.param("cvrp10", marks=pytest.mark.slow)])
def test_smoke_run_writes_checkpoints_result_and_tensorboard(tmp_path, env):
    stdout, run_path = run_in_process("reinforce.py", tmp_path, "--env", env, *TINY, "--bl-eval-size", "64")
    assert "8 planned in total" in stdout and "1 gradient update(s)/batch" in stdout
    result, scalars, best, last = read_run(run_path)
    assert RESULT_KEYS <= set(result) and result["env"] == env and result["algorithm"] == "reinforce"
    assert result["gradient_updates"] == 8 == result["args"]["total_gradient_updates"]
    assert result["instances"] == 400  # 2 epochs of 64+64+64+8
    diagnostics = {"baseline_cost", "positive_advantages", "bn_drift", "saturated_logits"}
    assert SHARED_TB_KEYS | {"losses/entropy"} | {f"diagnostics/{key}" for key in diagnostics} <= set(scalars)
    assert all(
        0 <= v <= 1 for key in ("positive_advantages", "saturated_logits") for _, v in scalars[f"diagnostics/{key}"]
    )
    assert scalars["charts/gradient_updates"][-1][1] == 8
    assert [step for step, _ in scalars["val/cost_vs_updates"]] == [4, 8]
    assert best["val_cost"] == pytest.approx(result["best_val_cost"]) and best["epoch"] == result["best_epoch"]
    assert last["epoch"] == 1 and {"optimizer", "baseline"} <= set(last)
    assert scalars["test/cost"][0][1] == pytest.approx(result["test_cost"])


@pytest.mark.slow
def test_short_training_beats_a_random_policy(tmp_path):
    # A random tsp10 tour is about 10 * 0.52 = 5.2 long; the optimum is about 2.87.
    flags = [
        "--env",
        "tsp10",
        "--n-layers",
        "2",
        "--embed-dim",
        "64",
        "--batch-size",
        "128",
        "--train-size",
        "2560",
        "--epochs",
        "2",
        "--val-size",
        "500",
        "--test-size",
        "500",
        "--bl-eval-size",
        "500",
    ]
    _, run_path = run_in_process("reinforce.py", tmp_path, *flags)
    result, scalars, _, _ = read_run(run_path)
    assert result["test_cost"] < 3.6
    train_cost = [v for _, v in scalars["charts/cost"]]
    assert sum(train_cost[-5:]) / 5 < sum(train_cost[:5]) / 5 - 0.8


def test_rl4co_eval_mode_freezes_batch_norm_statistics_after_epoch_0(tmp_path):
    def last_checkpoint(epochs, *flags):
        _, run_path = run_in_process(
            "reinforce.py",
            tmp_path / f"{epochs}{''.join(flags)}",
            "--env",
            "tsp10",
            *TINY,
            "--bl-eval-size",
            "64",
            "--epochs",
            str(epochs),
            *flags,
        )
        return read_run(run_path)[3]["model"]

    one, two = last_checkpoint(1, "--rl4co"), last_checkpoint(2, "--rl4co")  # --rl4co sets --rl4co-eval-mode
    default_two = last_checkpoint(2)
    stats = [k for k in one if k.endswith("running_mean") or k.endswith("running_var")]
    assert stats
    # With the quirk, epoch 1 trains in eval mode: the weights move but the statistics do not.
    assert all(torch.equal(one[k], two[k]) for k in stats)
    assert not torch.equal(one["encoder.init_embed.weight"], two["encoder.init_embed.weight"])
    # By default epoch 1 trains in train mode and updates them.
    assert not any(torch.equal(one[k], default_two[k]) for k in stats)


def test_the_baseline_evaluation_set_does_not_consume_the_training_generator(tmp_path, monkeypatch):
    # Same seed, same training instances as the other four scripts: the rollout baseline draws its
    # evaluation sets from a generator of its own.
    original, first_batch = common.generate, []

    def generate(env, batch_size, device, generator):
        instance = original(env, batch_size, device, generator)
        if batch_size == 64 and len(first_batch) < 1:  # TINY's training batch; the baseline's sets have 32
            first_batch.append(instance["locs"].clone())
        return instance

    monkeypatch.setattr(common, "generate", generate)
    run_in_process("reinforce.py", tmp_path / "r", "--env", "tsp10", *TINY, "--epochs", "1", "--bl-eval-size", "32")
    reinforce_batch = first_batch.pop()
    run_in_process("pomo.py", tmp_path / "p", "--env", "tsp10", *TINY, "--epochs", "1")
    assert torch.equal(reinforce_batch, first_batch.pop())


def test_batch_norm_drift_measures_running_statistics_against_the_batch():
    torch.manual_seed(0)
    policy = AttentionModel(make_env("tsp10"), embed_dim=16, n_layers=1, n_heads=4)
    diagnostics = Diagnostics(policy)
    norm = policy.encoder.layers[0].norm1.norm  # running mean 0, var 1 at the start
    norm(torch.randn(4096, 16) + 3.0)  # grad enabled: recorded, the batch mean is 3 running stds away
    assert diagnostics.batch()["diagnostics/bn_drift"] == pytest.approx(3.0, abs=0.1) and diagnostics.drift == []
    with torch.no_grad():
        norm(torch.randn(64, 16))  # sampling and evaluation passes are not recorded
    assert diagnostics.batch() == {"diagnostics/bn_drift": 0.0}
    instance_norm = AttentionModel(make_env("tsp10"), embed_dim=16, n_layers=1, n_heads=4, normalization="instance")
    assert Diagnostics(instance_norm).batch() == {}  # no running statistics to drift
    frozen = RolloutBaseline.frozen_copy(None, policy)  # the rollout baseline's copy records nothing
    assert all(not m._forward_pre_hooks for m in frozen.modules()) and norm._forward_pre_hooks


def test_saturated_logits_count_feasible_logits_at_the_clip():
    torch.manual_seed(0)
    env = make_env("tsp10")
    policy = AttentionModel(env, embed_dim=16, n_layers=1, n_heads=4, tanh_clipping=10.0)
    instance = generate(env, 8, "cpu", torch.Generator().manual_seed(0))
    diagnostics = Diagnostics(policy)
    assert diagnostics.epoch(policy, env, instance)["diagnostics/saturated_logits"] < 0.05  # untrained: small logits
    with torch.no_grad():  # huge glimpses: tanh at +-1 on (nearly) every node
        policy.project_out.weight.mul_(1e6)
    assert diagnostics.epoch(policy, env, instance)["diagnostics/saturated_logits"] > 0.9 and policy.training
