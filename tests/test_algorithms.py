"""The four other algorithms: advantage and loss math on hand-made numbers, the ratio at the first
update, one real update, and subprocess runs of every script."""

import math
import os
import re

import pytest
import torch

import common
from benchmarks import ratio_check
from common import AttentionModel, generate, make_env, tour_cost
from grpo import grpo_advantage, grpo_loss, temperature_at
from helpers import RESULT_KEYS, ROOT, SHARED_TB_KEYS, TINY, exit_in_process, read_run, run_in_process
from p3o import p3o_advantage, p3o_loss
from pomo import pomo_loss
from ppo import Critic, ppo_advantage, ppo_loss

SCRIPTS = ["reinforce.py", "pomo.py", "grpo.py", "p3o.py", "ppo.py"]


def shared_args_block(script):
    with open(os.path.join(ROOT, script)) as f:
        text = f.read()
    match = re.search(r"class Args:\n(.*?)    # Algorithm specific arguments\n", text, re.S)
    assert match, f"{script}: no shared Args block before '# Algorithm specific arguments'"
    return match.group(1)


def test_shared_args_blocks_are_identical():
    reference = shared_args_block("reinforce.py")
    for name in (
        "--env",
        "seed",
        "epochs",
        "train_size",
        "batch_size",
        "lr:",
        "val_size",
        "test_size",
        "n_layers",
        "n_heads",
        "embed_dim",
        "dtype",
        "device",
        "run_dir",
    ):
        assert name.strip("-") in reference
    for script in SCRIPTS[1:]:
        assert shared_args_block(script) == reference, f"{script}'s shared Args block differs from reinforce.py's"


# What stays in every script on purpose (a reader sees it in the file), word for word: (first line,
# last line) of each block, found by a piece of each. Whitespace, line breaks and trailing commas
# are ignored, so the formatter may wrap a block differently at another indentation.
SHARED_BLOCKS = [
    ("args.total_gradient_updates =", "lock_run_folder(run)"),
    ("# TRY NOT TO MODIFY: seeding", "val_set, test_set ="),
    ("# fp16 needs loss scaling", "autocast = lambda"),
    ("writer = open_writer(run, args, loop)", "stop_signals = install_stop_handlers()"),
    ("for batch_idx in range(first_batch", "batch_size = min("),
    ("scaler.step(optimizer)", "scaler.update()"),
    ("# LOGGING (the .item() calls", '"charts/instances": loop.instances,'),
    ('"charts/learning_rate": optimizer', '"charts/SPS": loop.instances'),
    ("log_scalars(writer, scalars, loop.instances)", "log_scalars(writer, scalars, loop.instances)"),
    ("# after the .item() syncs above", "loop.epoch, loop.batch = epoch, batch_idx + 1"),
    ("train_time = time.time() - epoch_start", "torch.cuda.max_memory_allocated"),
    ('writer.add_scalar("val/cost", val_cost, epoch)', 'writer.add_scalar("val/cost_vs_updates"'),
    ('writer.add_scalar("charts/wall_time_s"', "loop.best_val_cost, loop.best_epoch = val_cost, epoch"),
    ("train_cost, loop.epoch_costs =", "loop.epoch, loop.batch = epoch + 1, 0"),
]


def shared_block(script, first, last):
    with open(os.path.join(ROOT, script)) as f:
        lines = f.read().splitlines()
    start = next((i for i, line in enumerate(lines) if first in line), None)
    assert start is not None, f"{script}: no line with {first!r}"
    end = next((i for i in range(start, len(lines)) if last in lines[i]), None)
    assert end is not None, f"{script}: no line with {last!r} after {first!r}"
    return re.sub(r",([)\]])", r"\1", re.sub(r"\s+", "", "".join(lines[start : end + 1])))


@pytest.mark.parametrize("first, last", SHARED_BLOCKS)
def test_deliberately_duplicated_blocks_are_identical(first, last):
    reference = shared_block("reinforce.py", first, last)
    for script in SCRIPTS[1:]:
        assert shared_block(script, first, last) == reference, f"{script} differs from reinforce.py in {first!r}"


# -- advantages ---------------------------------------------------------------------------------


def test_pomo_shared_baseline():
    cost = torch.tensor([[1.0, 2.0, 3.0, 6.0], [5.0, 5.0, 5.0, 5.0]])
    log_likelihood = torch.zeros(2, 4, requires_grad=True)
    loss, advantage = pomo_loss(cost, log_likelihood)
    assert advantage.tolist() == [[2.0, 1.0, 0.0, -3.0], [0.0, 0.0, 0.0, 0.0]]
    loss.backward()
    assert torch.allclose(log_likelihood.grad, -advantage / 8)


def test_grpo_advantage():
    cost = torch.tensor([[1.0, 2.0, 3.0, 4.0], [7.0, 7.0, 7.0, 7.0], [1.0, 3.0, 1.0, 3.0]])
    advantage = grpo_advantage(cost, eps=1e-4)
    sample_std = math.sqrt(5.0 / 3.0)  # of (1, 2, 3, 4), Bessel-corrected
    assert torch.allclose(advantage[0], torch.tensor([1.5, 0.5, -0.5, -1.5]) / sample_std)
    assert torch.equal(advantage[1], torch.zeros(4))  # equal costs: finite zeros, not 0/0
    assert torch.allclose(advantage.mean(1), torch.zeros(3), atol=1e-6)
    assert (advantage[2, [0, 2]] > 0).all() and (advantage[2, [1, 3]] < 0).all()  # lower cost, positive
    # Affine invariance in the cost: scaling and shifting a group does not change its advantages.
    assert torch.allclose(grpo_advantage(3.0 * cost[:1] + 10.0, 1e-4), advantage[:1], atol=1e-5)


def test_p3o_advantage():
    cost = torch.tensor([[1.0, 3.0], [4.0, 2.0], [5.0, 5.0]])
    assert p3o_advantage(cost).tolist() == [2.0, -2.0, 0.0]  # A = C(tau2) - C(tau1)


def test_ppo_advantage_is_detached_value_minus_cost():
    value = torch.tensor([5.0, 5.0], requires_grad=True)
    advantage = ppo_advantage(torch.tensor([4.0, 6.0]), value)
    assert advantage.tolist() == [1.0, -1.0] and not advantage.requires_grad


def test_temperature_schedule():
    schedule = [temperature_at(e, 30.0, 2.0, 1.0) for e in (0, 15, 30, 31, 99)]  # 0.3 x 100 epochs
    assert schedule == pytest.approx([2.0, 1.5, 1.0, 1.0, 1.0])
    assert temperature_at(0, 0.0, 2.0, 1.0) == 1.0


# -- clipped losses on hand-made ratios ---------------------------------------------------------


def test_grpo_loss_clipping():
    old = torch.zeros(1, 3)
    log_likelihood = torch.log(torch.tensor([[1.5, 1.1, 1.5]])).requires_grad_()
    advantage = torch.tensor([[1.0, 1.0, -1.0]])
    loss, approx_kl, clipfrac = grpo_loss(log_likelihood, old, advantage, 0.2)
    # min(1.5, 1.2) = 1.2 (clipped), min(1.1, 1.1) = 1.1 (inside), min(-1.5, -1.2) = -1.5 (pessimistic)
    assert loss.item() == pytest.approx(-(1.2 + 1.1 - 1.5) / 3)
    loss.backward()
    # Gradient of -r A / 3 w.r.t. log r is -r A / 3 where unclipped; zero where the clip is active.
    assert torch.allclose(log_likelihood.grad, torch.tensor([[0.0, -1.1 / 3, 1.5 / 3]]))
    assert clipfrac.item() == pytest.approx(2 / 3)
    assert approx_kl.item() == pytest.approx(((0.5 - math.log(1.5)) * 2 + 0.1 - math.log(1.1)) / 3)


def test_grpo_loss_ratio_one_gives_the_plain_policy_gradient():
    advantage = torch.tensor([[1.0, -2.0]])
    log_likelihood = torch.tensor([[-3.0, -4.0]], requires_grad=True)
    loss, approx_kl, clipfrac = grpo_loss(log_likelihood, log_likelihood.detach(), advantage, 0.2)
    loss.backward()
    assert torch.allclose(log_likelihood.grad, -advantage / 2)
    assert approx_kl.item() == 0.0 and clipfrac.item() == 0.0


def test_p3o_loss_joint_clip():
    old = torch.zeros(3, 2)
    # delta = 0.5 (outside +-0.2), 0.1 (inside), 0.5 with a negative advantage
    log_likelihood = torch.tensor([[0.5, 0.0], [0.1, 0.0], [0.5, 0.0]], requires_grad=True)
    advantage = torch.tensor([1.0, 1.0, -1.0])
    loss, approx_kl, clipfrac = p3o_loss(log_likelihood, old, advantage, 0.2)
    # min(0.5, 0.2) = 0.2 (clipped), min(0.1, 0.1) = 0.1, min(-0.5, -0.2) = -0.5 (unclipped side)
    assert loss.item() == pytest.approx(-(0.2 + 0.1 - 0.5) / 3)
    loss.backward()
    assert torch.allclose(log_likelihood.grad, torch.tensor([[0.0, 0.0], [-1 / 3, 1 / 3], [1 / 3, -1 / 3]]))
    assert clipfrac.item() == pytest.approx(2 / 3)
    # The clip is around delta_old, not around 0.
    shifted_old = torch.tensor([[0.4, 0.0], [0.0, 0.0], [0.0, 0.0]])
    loss_shifted, _, clipfrac_shifted = p3o_loss(log_likelihood.detach(), shifted_old, advantage, 0.2)
    assert loss_shifted.item() == pytest.approx(-(0.5 + 0.1 - 0.5) / 3)


def test_ppo_loss_parts():
    log_likelihood = torch.log(torch.tensor([1.5, 1.0]))
    advantage = torch.tensor([1.0, -1.0])
    value, cost = torch.tensor([3.0, 5.0]), torch.tensor([3.5, 8.0])
    entropy = torch.ones(2, 4)
    loss, policy_loss, value_loss, approx_kl, clipfrac = ppo_loss(
        log_likelihood, torch.zeros(2), advantage, value, cost, entropy, 0.2, 0.5, 0.01
    )
    assert policy_loss.item() == pytest.approx(-(1.2 - 1.0) / 2)
    assert value_loss.item() == pytest.approx((0.5 * 0.5**2 + (3.0 - 0.5)) / 2)  # Huber, delta 1
    assert loss.item() == pytest.approx(policy_loss.item() + 0.5 * value_loss.item() - 0.01)
    assert clipfrac.item() == 0.5


# -- batch norm and the ratio -------------------------------------------------------------------


def test_minibatch_composition_changes_batch_norm_log_likelihoods():
    """Why the scripts score old log-probs per minibatch: under batch norm in train mode the
    full-batch rollout's log-likelihoods differ from the minibatch's, the minibatch's own do not."""
    env = make_env("tsp10")
    inst = generate(env, 32, "cpu", torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    policy = AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4).train()
    with torch.no_grad():
        out = policy.sample(inst, num_traj=4)
        mb = torch.arange(8)
        sub = {k: v[mb] for k, v in inst.items()}
        old = policy.score(sub, out.actions[mb]).log_likelihood
    new = policy.score(sub, out.actions[mb]).log_likelihood
    assert torch.equal(new, old)  # same composition: the ratio is exactly 1
    assert (out.log_likelihood[mb] - old).abs().max() > 1e-4  # full-batch statistics: it would not be


@pytest.mark.parametrize("script", ["grpo.py", "p3o.py", "ppo.py"])
@pytest.mark.parametrize("normalization", ["batch", "instance"])
def test_ratio_is_exactly_one_without_parameter_change(tmp_path, script, normalization):
    # With lr 0 the parameters never move, so every update sees ratio 1 if and only if the old
    # log-likelihoods were scored exactly as the update scores the new ones.
    _, run_path = run_in_process(
        script, tmp_path, "--env", "tsp10", *TINY, "--epochs", "1", "--lr", "0", "--normalization", normalization
    )
    _, scalars, _, _ = read_run(run_path)
    for key in ("approx_kl", "clipfrac", "first_approx_kl", "first_clipfrac"):
        assert all(v == 0.0 for _, v in scalars[f"losses/{key}"]), key


def sampled_and_updated_log_likelihoods(tmp_path, script, *flags):
    # Batch norm, 6 layers; GRPO and P3O sample at T = 2 in epoch 0, PPO at T = 1.
    records = ratio_check.sampled_and_updated_log_likelihoods(
        script,
        str(tmp_path),
        "--env",
        "tsp20",
        "--n-layers",
        "6",
        "--embed-dim",
        "32",
        "--n-heads",
        "4",
        "--batch-size",
        "64",
        "--train-size",
        "64",
        "--epochs",
        "1",
        "--val-size",
        "16",
        "--test-size",
        "16",
        "--normalization",
        "batch",
        *flags,
    )
    assert len(records) >= 64  # every trajectory of the batch was sampled and updated on
    return records


@pytest.mark.parametrize("script", ["grpo.py", "p3o.py", "ppo.py"])
def test_old_log_likelihoods_come_from_the_policy_that_sampled(tmp_path, script):
    # Every trajectory is sampled under the batch-norm statistics its updates score it with, so the
    # ratio at lr 0 compares a trajectory with the very policy that drew it.
    records = sampled_and_updated_log_likelihoods(tmp_path, script)
    updates_per_trajectory = 2  # K = 2 inner epochs, each minibatch once per inner epoch
    assert all(len(updated) == updates_per_trajectory for _, updated in records.values())
    worst = max(abs(s - u) for s, updated in records.values() for u in updated)
    assert worst < 1e-4


@pytest.mark.parametrize("script", ["grpo.py", "ppo.py"])
def test_rl4co_samples_the_full_batch_under_other_statistics(tmp_path, script):
    # --rl4co reproduces RL4CO: one sampling pass over the whole batch, minibatch updates.
    records = sampled_and_updated_log_likelihoods(tmp_path, script, "--rl4co")
    gaps = [abs(s - u) for s, updated in records.values() for u in updated]
    assert sum(gaps) / len(gaps) > 1e-3
    # and the ratio at each batch's first update, before any step, is off 1 (lr 0: nothing else moves it)
    _, run_path = run_in_process(
        script, tmp_path / "kl", "--env", "tsp10", *TINY, "--epochs", "1", "--lr", "0", "--rl4co-full-batch-rollout"
    )
    assert all(v > 0.0 for _, v in read_run(run_path)[1]["losses/first_approx_kl"])


# -- one real update lowers the loss it optimises -----------------------------------------------


def loss_before_and_after_one_update(algorithm):
    env = make_env("tsp10")
    inst = generate(env, 64, "cpu", torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    policy = AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4)
    critic = Critic(env, 32, 2, 4, "batch", 64)
    optimizer = torch.optim.Adam(list(policy.parameters()) + list(critic.parameters()), lr=1e-4)
    num_traj = {"pomo": 4, "grpo": 4, "p3o": 2, "ppo": 1}[algorithm]
    with torch.no_grad():
        actions = policy.sample(inst, num_traj, multistart=algorithm == "pomo").actions
        old = policy.score(inst, actions, multistart=algorithm == "pomo").log_likelihood
        old_value = critic(inst)
    cost = tour_cost(env, inst, actions)

    def loss_now():
        out = policy.score(inst, actions, multistart=algorithm == "pomo")
        if algorithm == "pomo":
            return pomo_loss(cost, out.log_likelihood)[0]
        if algorithm == "grpo":
            return grpo_loss(out.log_likelihood, old, grpo_advantage(cost, 1e-4), 0.2)[0]
        if algorithm == "p3o":
            return p3o_loss(out.log_likelihood, old, p3o_advantage(cost), 0.2)[0]
        return ppo_loss(
            out.log_likelihood[:, 0],
            old[:, 0],
            ppo_advantage(cost[:, 0], old_value),
            critic(inst),
            cost[:, 0],
            out.entropy[:, 0],
            0.2,
            0.5,
            0.0,
        )[0]

    before = loss_now()
    optimizer.zero_grad()
    before.backward()
    optimizer.step()
    return before.item(), loss_now().item()


@pytest.mark.parametrize("algorithm", ["pomo", "grpo", "p3o", "ppo"])
def test_one_update_lowers_the_loss(algorithm):
    before, after = loss_before_and_after_one_update(algorithm)
    assert after < before - 1e-4, (before, after)


# -- subprocess runs of every script ------------------------------------------------------------

FIRST_UPDATE_KEYS = {"losses/first_approx_kl", "losses/first_clipfrac"}
EXTRA_TB_KEYS = {
    "reinforce.py": {"losses/entropy"},
    "pomo.py": {"val/cost_single", "test/cost_single"},
    "grpo.py": {"losses/approx_kl", "losses/clipfrac", "losses/entropy", *FIRST_UPDATE_KEYS},
    "p3o.py": {"losses/approx_kl", "losses/clipfrac", "losses/entropy", *FIRST_UPDATE_KEYS},
    "ppo.py": {"losses/approx_kl", "losses/clipfrac", "losses/entropy", "losses/value_loss", *FIRST_UPDATE_KEYS},
}
UPDATES_PER_BATCH = {"reinforce.py": 1, "pomo.py": 1, "grpo.py": 8, "p3o.py": 8, "ppo.py": 8}


@pytest.mark.parametrize("script", SCRIPTS[1:])
@pytest.mark.parametrize("env", ["tsp10", pytest.param("cvrp10", marks=pytest.mark.slow)])
def test_smoke_run(tmp_path, script, env):
    stdout, run_path = run_in_process(script, tmp_path, "--env", env, *TINY)
    planned = 2 * 4 * UPDATES_PER_BATCH[script]  # 2 epochs of 4 batches (64, 64, 64, 8)
    assert f"{UPDATES_PER_BATCH[script]} gradient update(s)/batch, {planned} planned in total" in stdout
    result, scalars, best, last = read_run(run_path)
    assert RESULT_KEYS <= set(result) and result["env"] == env and result["algorithm"] == script[:-3]
    assert result["machine"] == common.machine_info("cpu")  # the run names the machine its wall time is from
    assert result["gradient_updates"] == planned == result["args"]["total_gradient_updates"]
    assert result["args"]["updates_per_batch"] == UPDATES_PER_BATCH[script]
    assert scalars["charts/gradient_updates"][-1][1] == planned and result["instances"] == 400
    assert SHARED_TB_KEYS | EXTRA_TB_KEYS[script] <= set(scalars)
    assert [step for step, _ in scalars["val/cost_vs_updates"]] == [planned // 2, planned]
    assert best["epoch"] == result["best_epoch"] and last["epoch"] == 1 and "optimizer" in last
    assert scalars["test/cost"][0][1] == pytest.approx(result["test_cost"])
    if script in ("grpo.py", "p3o.py"):
        assert [v for _, v in scalars["charts/temperature"]][0] == 2.0
    if script == "ppo.py":
        assert "critic" in best


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS[1:])
def test_short_training_beats_a_random_policy(tmp_path, script):
    # A random tsp10 tour is about 5.2 long, the optimum about 2.87.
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
        "1280",
        "--epochs",
        "2",
        "--val-size",
        "500",
        "--test-size",
        "500",
    ]
    _, run_path = run_in_process(script, tmp_path, *flags)
    result, _, _, _ = read_run(run_path)
    assert result["test_cost"] < 3.6, result["test_cost"]


@pytest.mark.parametrize(
    "script, flags, message",
    [
        ("grpo.py", ["--minibatch-fraction", "0.3"], "--minibatch-fraction 0.3 is invalid"),
        ("p3o.py", ["--minibatch-fraction", "0.125", "--batch-size", "100"], "divides the batch size"),
        ("ppo.py", ["--minibatch-fraction", "0"], "--minibatch-fraction 0.0 is invalid"),
        ("grpo.py", ["--train-size", "258"], "last batch (here 2)"),
        ("pomo.py", ["--num-starts", "1"], "--num-starts 1 is invalid"),
    ],
)
def test_impossible_settings_fail_before_any_work(tmp_path, script, flags, message):
    code, stderr = exit_in_process(script, "--run-dir", str(tmp_path), "--env", "tsp10", *flags)
    assert code == 2 and message in stderr, stderr
    assert os.listdir(tmp_path) == []  # nothing was written


@pytest.mark.parametrize("env", ["tsp10", "cvrp10"])
def test_pomo_with_every_node_as_a_start(tmp_path, env):
    # --num-starts N is the original POMO: every node (CVRP: every customer) starts one trajectory.
    _, run_path = run_in_process("pomo.py", tmp_path, "--env", env, *TINY, "--epochs", "1", "--num-starts", "10")
    result, scalars, _, _ = read_run(run_path)
    assert result["args"]["num_starts"] == 10 and result["args"]["epochs"] == 1
    assert result["gradient_updates"] == 4 and "val/cost_single" in scalars


# -- --rl4co: the paper's RL4CO configuration ---------------------------------------------------


def test_pomo_rl4co_takes_rl4cos_pomo_defaults_and_the_papers_four_starts(tmp_path):
    from benchmarks.checkpoints import load_policy

    _, run_path = run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY, "--rl4co")
    result, _, best, _ = read_run(run_path)
    args = result["args"]
    assert (args["normalization"], args["graph_context"], args["augment"], args["num_starts"]) == (
        "instance",
        False,
        True,
        4,
    )
    assert not any(name.startswith("project_graph") for name in best["model"])  # no graph context in the query
    policy = load_policy(os.path.join(run_path, "best.pt"), "cpu")
    test_set = common.kool_dataset(make_env("tsp10"), "test", 64)
    augmented = common.evaluate(policy, test_set, 64, num_starts=4, augment=True)
    assert augmented.mean().item() == pytest.approx(result["test_cost"], abs=1e-5)  # test = x8 augmented multi-start
    assert (augmented <= common.evaluate(policy, test_set, 64, num_starts=4) + 1e-6).all()


def test_ppo_rl4co_critic_starts_from_the_actors_encoder(tmp_path):
    _, run_path = run_in_process("ppo.py", tmp_path, "--env", "tsp10", *TINY, "--epochs", "1", "--lr", "0", "--rl4co")
    result, _, _, last = read_run(run_path)
    args = result["args"]
    assert args["max_grad_norm"] == 0.5 and args["reuse_train_set"] and args["rl4co_minibatch_advantage"]
    actor = {k[len("encoder.") :]: v for k, v in last["model"].items() if k.startswith("encoder.")}
    critic = {k[len("encoder.") :]: v for k, v in last["critic"].items() if k.startswith("encoder.")}
    weights = [k for k in actor if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert weights and all(torch.equal(actor[k], critic[k]) for k in weights)  # lr 0: still the copy
    _, default_path = run_in_process("ppo.py", tmp_path / "d", "--env", "tsp10", *TINY, "--epochs", "1", "--lr", "0")
    default_critic = read_run(default_path)[3]["critic"]
    assert not torch.equal(default_critic["encoder.init_embed.weight"], last["model"]["encoder.init_embed.weight"])


def test_rl4co_keeps_a_flag_given_explicitly_also_on_resume(tmp_path):
    # `--rl4co --no-rl4co-clip-scaled-gradients`: RL4CO's set-up without that one part (issue 22's
    # fp16 step-size runs), and `--max-grad-norm 2` beats the 0.5 that --rl4co implies for PPO.
    flags = ["--env", "tsp10", *TINY, "--epochs", "1", "--rl4co", "--no-rl4co-clip-scaled-gradients"]
    out, run_path = run_in_process("ppo.py", tmp_path, *flags, "--max_grad_norm=2")  # tyro's other spellings
    assert "--no-rl4co-clip-scaled-gradients --max-grad-norm 2.0" in out and "--reuse-train-set" in out
    args = read_run(run_path)[0]["args"]
    assert not args["rl4co_clip_scaled_gradients"] and args["max_grad_norm"] == 2.0 and args["reuse_train_set"]
    # a resume keeps the run's own choice, without repeating the flags
    out, _ = run_in_process("ppo.py", tmp_path, "--resume", run_path, "--epochs", "2")
    args = read_run(run_path)[0]["args"]
    assert "--no-rl4co-clip-scaled-gradients --max-grad-norm 2.0" in out and args["epochs"] == 2
    assert not args["rl4co_clip_scaled_gradients"] and args["max_grad_norm"] == 2.0
    # without an explicit flag, --rl4co sets them all (GRPO)
    out, run_path = run_in_process("grpo.py", tmp_path / "g", "--env", "tsp10", *TINY, "--epochs", "1", "--rl4co")
    args = read_run(run_path)[0]["args"]
    assert "--rl4co: --rl4co-full-batch-rollout --rl4co-clip-scaled-gradients" in out
    assert args["rl4co_clip_scaled_gradients"] and args["rl4co_full_batch_rollout"]
    # --rl4co cannot be added to a run that started without it: one line, exit 2
    _, plain = run_in_process("grpo.py", tmp_path / "p", "--env", "tsp10", *TINY, "--epochs", "1")
    code, err = exit_in_process("grpo.py", "--resume", plain, "--epochs", "2", "--rl4co")
    assert code == 2 and "--rl4co cannot be added on --resume" in err
