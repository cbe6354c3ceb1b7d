"""PPO: Proximal Policy Optimization (Schulman et al. 2017) with a learned critic, as RL4CO runs it for
combinatorial optimization in "Baseline-Free Policy Optimization for Neural Combinatorial
Optimization".

The whole construction is one action: one trajectory per instance, a trajectory-level ratio
exp(logp_new(tau) - logp_old(tau)). The critic (its own AM encoder and an MLP value head on each
node, averaged over the nodes) predicts the episode cost V(x) ~ E[C(tau) | x]; the advantage is
A = V(x) - C(tau) (= R(tau) - (-V(x)) with R = -C), computed once per batch with the critic
detached. Loss = clipped surrogate (eps 0.2) + 0.5 * Huber(V(x), C(tau)) - ent_coef * entropy
(ent_coef 0 by default), one Adam over actor and critic; K = 2 inner epochs over minibatches of a
quarter of the batch: 8 gradient updates per batch. Fresh instances every epoch.

Batch norm and the ratio: the minibatches are composed once per batch and each is sampled in a
forward pass of its own, then its old log-likelihoods (and old values) are scored with the same
composition, under the batch-norm statistics that sampled it: the ratio is exactly 1 at each
minibatch's first update.

`--rl4co` runs RL4CO's PPO instead (README: RL4CO behaviour): the whole batch sampled in one pass,
the minibatches reshuffled in every inner epoch, the advantage recomputed in every minibatch with
the current critic, the critic's encoder a copy of the actor's, max_grad_norm 0.5, one training set
reused every epoch, and under fp16 the clip on the loss-scaled gradients.

Usage:
    python ppo.py --env tsp100 --seed 42
    python ppo.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
    tensorboard --logdir runs
"""

import json
import math
import os
import random
import signal
import sys
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

from common import (AttentionModel, Encoder, check_loss_scale, check_writable_dir, evaluate, generate,
                    index_instances, kool_dataset, make_env, mean_over_decisions, merge_minibatches, resolve_device,
                    rng_state, save_atomic, set_rng_state, tour_cost)


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (the algorithm), part of the run name"""
    env: str = "tsp50"
    """the problem: tsp<N> or cvrp<N> (N customers), e.g. tsp50, tsp100, cvrp50, cvrp100"""
    seed: int = 42
    """seed of python, numpy, torch and the training-instance generator"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    device: str = "auto"
    """auto (cuda if available, else cpu), cpu, cuda or cuda:<index>"""
    dtype: Literal["auto", "fp32", "fp16", "bf16"] = "auto"
    """autocast precision: auto = fp16 on CUDA (with a GradScaler), fp32 on the CPU"""
    epochs: int = 100
    """number of training epochs"""
    train_size: int = 100_000
    """fresh training instances per epoch (the last batch may be smaller)"""
    batch_size: int = 256
    """training instances per batch"""
    lr: float = 1e-4
    """Adam learning rate"""
    max_grad_norm: float = 1.0
    """gradient norm clipping threshold"""
    n_layers: int = 6
    """encoder layers of the Attention Model"""
    n_heads: int = 8
    """attention heads"""
    embed_dim: int = 128
    """embedding dimension"""
    normalization: Literal["batch", "instance"] = "batch"
    """normalization in the encoder layers"""
    val_size: int = 10_000
    """validation instances: the first K of Kool et al.'s fixed set (seed 4321)"""
    test_size: int = 10_000
    """test instances: the first K of Kool et al.'s fixed set (seed 1234)"""
    eval_batch_size: int = 0
    """batch size of greedy evaluation; 0 = 1024 on CUDA, 128 on the CPU (its decoder keys stay in cache)"""
    run_dir: str = "runs"
    """folder that receives runs/<run_name>/ with TensorBoard logs, checkpoints and result.json"""
    resume: Optional[str] = None
    """continue the run in this folder (runs/<run_name>) from its last.pt; its flags are the defaults"""
    max_consecutive_skips: int = 10
    """stop the run after this many updates in a row with a non-finite loss or gradient"""
    compile: bool = False
    """torch.compile the encoder(s): meant for CUDA (slower on a small CPU, see the README)"""
    rl4co: bool = False
    """run the paper's RL4CO configuration where it differs from the textbook algorithm (README: RL4CO behaviour)"""

    # Algorithm specific arguments
    update_epochs: int = 2
    """K: inner epochs over the stored trajectories of each batch"""
    minibatch_fraction: float = 0.25
    """fraction of the batch's instances in one minibatch"""
    clip_coef: float = 0.2
    """PPO-clip epsilon of the trajectory-level ratio"""
    vf_coef: float = 0.5
    """weight of the critic's Huber loss"""
    ent_coef: float = 0.0
    """weight of the entropy bonus (mean per-step entropy)"""
    critic_hidden: int = 512
    """hidden units of the critic's value head"""
    reuse_train_set: bool = False
    """reproduce RL4CO: draw one set of train_size instances and train on it every epoch (on with --rl4co)"""
    rl4co_full_batch_rollout: bool = False
    """reproduce RL4CO: one sampling pass over the whole batch, the old log-likelihoods from it (on with --rl4co)"""
    rl4co_minibatch_advantage: bool = False
    """reproduce RL4CO: recompute A = V(x) - C(tau) in every minibatch with the current critic"""
    rl4co_critic_from_actor: bool = False
    """reproduce RL4CO: the critic's encoder starts as a copy of the actor's encoder"""
    rl4co_clip_scaled_gradients: bool = False
    """reproduce RL4CO's manual optimization under fp16: clip the loss-scaled gradients (on with --rl4co)"""

    # to be filled in runtime
    num_minibatches: int = 0
    """minibatches per inner epoch (computed: 1 / minibatch_fraction)"""
    num_batches_per_epoch: int = 0
    """batches per epoch (computed)"""
    updates_per_batch: int = 0
    """gradient updates per batch (computed)"""
    total_gradient_updates: int = 0
    """planned gradient updates of the whole run (computed)"""


def ppo_advantage(cost: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """A = V(x) - C(tau) with the critic's predicted cost V(x) detached; cost, value (B,) -> (B,).

    Positive when the sampled tour is cheaper than the critic expected.
    """
    return value.detach() - cost


def ppo_loss(log_likelihood, old_log_likelihood, advantage, value, cost, entropy,
             clip_coef: float, vf_coef: float, ent_coef: float):
    """Clipped surrogate on the trajectory-level ratio + vf_coef * Huber(V, C) - ent_coef * entropy.

    log_likelihood, old_log_likelihood, advantage, value, cost: (b,); entropy: (b, T) per step.
    Surrogate: -mean(min(r A, clip(r, 1 -+ eps) A)), r = exp(logp_new - logp_old) (Schulman et al.
    2017, Eq. 7). Returns (loss, policy_loss, value_loss, approx_kl, clipfrac).
    """
    log_ratio = log_likelihood - old_log_likelihood  # (b,)
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * advantage, ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef) * advantage)
    policy_loss = -surrogate.mean()
    value_loss = F.huber_loss(value, cost)
    loss = policy_loss + vf_coef * value_loss - ent_coef * entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return loss, policy_loss, value_loss, approx_kl, clipfrac


class Critic(nn.Module):
    """V(x): the expected cost of the policy's tour on x. Its own AM encoder; an MLP on every node
    embedding, averaged over the nodes (RL4CO's critic for CO)."""

    def __init__(self, env, embed_dim, n_layers, n_heads, normalization, hidden):
        super().__init__()
        self.encoder = Encoder(env, embed_dim, n_layers, n_heads, normalization=normalization)
        self.head = nn.Sequential(nn.Linear(embed_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, instance: dict) -> torch.Tensor:
        return self.head(self.encoder(instance)).mean(dim=(1, 2)).float()  # (B, n, 1) -> (B,)


def fail(message: str):
    """Bad input: one line on stderr, exit status 2, before any work."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    script = os.path.basename(__file__)
    args = tyro.cli(Args)
    resumed = None
    if args.resume:
        # The resumed run's flags are the defaults; flags given now override them (e.g. --epochs).
        try:
            resumed = torch.load(os.path.join(args.resume, "last.pt"), map_location="cpu", weights_only=True)
            saved_args = {k: v for k, v in resumed["args"].items() if k in Args.__dataclass_fields__}
        except Exception as error:  # missing, truncated or foreign file: say which
            fail(f"--resume {args.resume}: cannot read {os.path.join(args.resume, 'last.pt')} ({type(error).__name__}: {error})")
        if resumed.get("script") != script:
            fail(f"--resume {args.resume} is a run of {resumed.get('script')}, not {script}: resume it with that script")
        args = tyro.cli(Args, default=Args(**{**saved_args, "resume": args.resume}))
        for name in ("env", "train_size", "batch_size", "n_layers", "n_heads", "embed_dim", "normalization", "critic_hidden"):
            if getattr(args, name) != saved_args[name]:
                fail(f"--{name.replace('_', '-')} {getattr(args, name)} does not match the run in --resume {args.resume}, "
                     f"which has {saved_args[name]}: a resumed run keeps its env, epoch and model size")
    try:
        env = make_env(args.env)
        device, amp_dtype = resolve_device(args.device, args.dtype)
        check_writable_dir(args.resume or args.run_dir)
    except ValueError as error:
        fail(str(error))
    args.eval_batch_size = args.eval_batch_size or (1024 if device.type == "cuda" else 128)
    for name in ("epochs", "train_size", "batch_size", "val_size", "test_size", "eval_batch_size", "n_layers", "n_heads",
                 "embed_dim", "max_consecutive_skips"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is invalid: expected an integer >= 1")
    for name in ("val_size", "test_size"):
        if getattr(args, name) > 10_000:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is too large: the fixed sets have 10000 instances")
    if args.embed_dim % args.n_heads:
        fail(f"--embed-dim {args.embed_dim} is invalid with --n-heads {args.n_heads}: expected a multiple of it")
    if not args.lr >= 0 or not args.max_grad_norm > 0:
        fail(f"--lr {args.lr} / --max-grad-norm {args.max_grad_norm} are invalid: expected lr >= 0 and max-grad-norm > 0")
    if args.rl4co:  # the paper's RL4CO runs (README: RL4CO behaviour); RL4CO's PPO clips at 0.5
        args.reuse_train_set = args.rl4co_full_batch_rollout = args.rl4co_minibatch_advantage = True
        args.rl4co_critic_from_actor = args.rl4co_clip_scaled_gradients = True
        args.max_grad_norm = 0.5
        print("--rl4co: --reuse-train-set --rl4co-full-batch-rollout --rl4co-minibatch-advantage "
              "--rl4co-critic-from-actor --rl4co-clip-scaled-gradients --max-grad-norm 0.5")
    # Algorithm specific checks
    if args.update_epochs < 1:
        fail(f"--update-epochs {args.update_epochs} is invalid: expected an integer >= 1")
    for name in ("clip_coef", "critic_hidden"):
        if not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is invalid: expected a number > 0")
    for name in ("vf_coef", "ent_coef"):
        if not getattr(args, name) >= 0:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is invalid: expected a number >= 0")
    args.num_minibatches = round(1 / args.minibatch_fraction) if 0 < args.minibatch_fraction <= 1 else 0
    last_batch = args.train_size % args.batch_size
    if (not 0 < args.minibatch_fraction <= 1 or abs(args.num_minibatches * args.minibatch_fraction - 1) > 1e-9
            or args.batch_size % args.num_minibatches or 0 < last_batch < args.num_minibatches):
        fail(f"--minibatch-fraction {args.minibatch_fraction} is invalid with --batch-size {args.batch_size}: "
             "expected 1/k for an integer k that divides the batch size (e.g. 1, 0.5, 0.25)"
             + (f", and a last batch (here {last_batch}) of at least k instances" if last_batch else ""))
    args.num_batches_per_epoch = math.ceil(args.train_size / args.batch_size)
    args.updates_per_batch = args.update_epochs * args.num_minibatches
    args.total_gradient_updates = args.epochs * args.num_batches_per_epoch * args.updates_per_batch
    run_path = args.resume or os.path.join(args.run_dir, f"{env.name}__{args.exp_name}__{args.seed}__{int(time.time())}")
    print(f"{'resuming' if resumed else 'run'} {run_path}: {device}, autocast {amp_dtype}, {args.num_batches_per_epoch} "
          f"batches/epoch, {args.updates_per_batch} gradient update(s)/batch, {args.total_gradient_updates} planned in total")

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = not args.torch_deterministic
    generator = torch.Generator(device).manual_seed(args.seed)
    val_set, test_set = kool_dataset(env, "val", args.val_size), kool_dataset(env, "test", args.test_size)

    policy = AttentionModel(env, args.embed_dim, args.n_layers, args.n_heads, normalization=args.normalization).to(device)
    if args.compile:
        policy.encoder.compile()  # in place: checkpoints keep the plain parameter names
    critic = Critic(env, args.embed_dim, args.n_layers, args.n_heads, args.normalization, args.critic_hidden).to(device)
    if args.rl4co_critic_from_actor:
        critic.encoder.load_state_dict(policy.encoder.state_dict())
    if args.compile:
        critic.encoder.compile()
    parameters = list(policy.parameters()) + list(critic.parameters())
    optimizer = torch.optim.Adam(parameters, lr=args.lr)  # one optimizer for actor and critic, as RL4CO
    # fp16 needs loss scaling against gradient underflow; bf16 and fp32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    autocast = lambda: torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731

    # RL4CO's fixed training set, drawn before a resume restores the generator (same set again).
    train_set = generate(env, args.train_size, device, generator) if args.reuse_train_set else None

    # Loop state; a resumed run takes it, the weights and every random state from last.pt.
    loop = {"epoch": 0, "batch": 0, "gradient_updates": 0, "instances": 0, "skipped_updates": 0, "scaler_skips": 0,
            "best_val_cost": math.inf, "best_epoch": -1, "wall_time_s": 0.0, "epoch_costs": []}
    if resumed:
        policy.load_state_dict(resumed["model"])
        critic.load_state_dict(resumed["critic"])
        optimizer.load_state_dict(resumed["optimizer"])
        scaler.load_state_dict(resumed["scaler"])
        loop = resumed["loop"]
        set_rng_state(resumed["rng"], generator)
    gradient_updates, instances, skipped_updates = loop["gradient_updates"], loop["instances"], loop["skipped_updates"]
    scaler_skips = loop.get("scaler_skips", 0)
    best_val_cost, best_epoch, epoch_costs = loop["best_val_cost"], loop["best_epoch"], loop["epoch_costs"]
    # purge_step hides the batch scalars a killed run logged after its last checkpoint.
    writer = SummaryWriter(run_path, purge_step=instances + 1 if resumed else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))

    def training_state(next_epoch, next_batch):
        """Everything a resumed run needs to continue exactly where this one stands."""
        state = {"epoch": next_epoch, "batch": next_batch, "gradient_updates": gradient_updates, "instances": instances,
                "skipped_updates": skipped_updates, "scaler_skips": scaler_skips, "best_val_cost": best_val_cost, "best_epoch": best_epoch,
                "wall_time_s": loop_start_wall + time.time() - start_time, "epoch_costs": epoch_costs}
        return {"model": policy.state_dict(), "critic": critic.state_dict(), "args": asdict(args), "script": script, "epoch": next_epoch - (next_batch == 0),
                "gradient_updates": gradient_updates, "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict(),
                "loop": state, "rng": rng_state(generator)}

    # SIGINT/SIGTERM (Ctrl-C, a preempted node) stop at the end of the current batch with last.pt saved.
    stop_signals = []

    def request_stop(signum, frame):
        if stop_signals:
            raise KeyboardInterrupt  # a second signal stops at once
        stop_signals.append(signum)
        print(f"{signal.Signals(signum).name} received: stopping after this batch (send again to stop at once)", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)

    skips_in_a_row, loop_start_wall = 0, loop["wall_time_s"]
    start_time = time.time()
    for epoch in range(loop["epoch"], args.epochs):
        policy.train()
        critic.train()
        epoch_start = time.time()
        first_batch = loop["batch"] if epoch == loop["epoch"] else 0
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            if args.reuse_train_set:
                first = batch_idx * args.batch_size
                instance = index_instances(train_set, slice(first, first + batch_size))
            else:
                instance = generate(env, batch_size, device, generator)

            # ROLLOUT: one sample per instance at T = 1, without gradients, one minibatch at a time. In
            # train mode batch norm normalizes with the statistics of the instances in one forward pass, so
            # each minibatch is sampled in a pass of its own, and its old log-likelihoods are scored with
            # that same composition by the scorer the updates use: the ratio compares each trajectory with
            # the policy that drew it, and is exactly 1 at the first update in any precision. (--rl4co: the
            # whole batch in one pass, as RL4CO does.)
            minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)  # (b,) each
            mb_instances = [index_instances(instance, mb) for mb in minibatches]  # gathered once for K epochs
            with torch.no_grad(), autocast():
                if args.rl4co_full_batch_rollout:
                    rollout = policy(instance, "sample")
                    actions, old_log_likelihood = rollout.actions, rollout.log_likelihood  # (B, 1, T), (B, 1)
                else:
                    # One encoder pass per minibatch serves its sampling and its old log-likelihoods.
                    caches = [policy.encode(mb_instance) for mb_instance in mb_instances]
                    parts = [policy.decode(mb_instance, cache, "sample", 1, need_log_likelihood=False).actions
                             for mb_instance, cache in zip(mb_instances, caches)]  # (b, 1, T_j)
                    actions = merge_minibatches(parts, minibatches, batch_size)  # (B, 1, T)
                    old_log_likelihood = torch.empty(actions.shape[:2], device=device)  # (B, 1)
                    for mb, mb_instance, cache in zip(minibatches, mb_instances, caches):
                        old_log_likelihood[mb] = policy.score(mb_instance, cache, actions[mb]).log_likelihood
                old_value = torch.empty(batch_size, device=device)  # (B,), per minibatch: the critic has batch norm too
                for mb, mb_instance in zip(minibatches, mb_instances):
                    old_value[mb] = critic(mb_instance)
            old_log_likelihood = old_log_likelihood[:, 0]  # (B,)
            cost = tour_cost(env, instance, actions)[:, 0]  # (B,)

            # ADVANTAGES over the full batch, with the critic as it was before the updates
            advantage = ppo_advantage(cost, old_value)  # (B,)

            # UPDATE: K inner epochs over the same minibatches, in a fresh order each time
            stats = defaultdict(list)
            for update_epoch in range(args.update_epochs):
                if args.rl4co_full_batch_rollout and update_epoch > 0:  # RL4CO reshuffles its minibatches
                    minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)
                    mb_instances = [index_instances(instance, mb) for mb in minibatches]
                for j in torch.randperm(args.num_minibatches).tolist():
                    mb, mb_instance = minibatches[j], mb_instances[j]
                    with autocast():
                        out = policy(mb_instance, actions=actions[mb])
                        value = critic(mb_instance)  # (b,)
                    # RL4CO: the advantage from the current critic, after the updates so far.
                    mb_advantage = ppo_advantage(cost[mb], value) if args.rl4co_minibatch_advantage else advantage[mb]
                    loss, policy_loss, value_loss, approx_kl, clipfrac = ppo_loss(
                        out.log_likelihood[:, 0], old_log_likelihood[mb], mb_advantage, value, cost[mb],
                        out.entropy[:, 0], args.clip_coef, args.vf_coef, args.ent_coef)
                    optimizer.zero_grad(set_to_none=True)
                    scaler.scale(loss).backward()
                    if not args.rl4co_clip_scaled_gradients:
                        scaler.unscale_(optimizer)  # clip the true gradients, not the fp16-scaled ones
                    grad_norm = torch.nn.utils.clip_grad_norm_(parameters, args.max_grad_norm)
                    if args.rl4co_clip_scaled_gradients:
                        scaler.unscale_(optimizer)  # RL4CO: unscaled after the clip (Lightning's optimizer_step)
                    # A non-finite loss or gradient skips the step instead of poisoning the weights (one host
                    # sync per update). Under fp16 a finite loss with non-finite gradients is an overflow: the
                    # GradScaler skips the step and halves its scale; counted apart, and fatal once the scale
                    # has collapsed (then the gradients are not finite at any scale).
                    if torch.isfinite(loss) and torch.isfinite(grad_norm):
                        scaler.step(optimizer)  # optimizer.step() at the current loss scale
                        gradient_updates += 1
                        skips_in_a_row = 0
                    elif scaler.is_enabled() and torch.isfinite(loss):
                        scaler_skips += 1
                        check_loss_scale(scaler, scaler_skips, f"epoch {epoch}, batch {batch_idx}")
                    else:
                        skipped_updates, skips_in_a_row = skipped_updates + 1, skips_in_a_row + 1
                        if skips_in_a_row >= args.max_consecutive_skips:
                            sys.exit(f"error: {skips_in_a_row} updates in a row had a non-finite loss or gradient (epoch {epoch}, "
                                     f"batch {batch_idx}); stopping. They did not change the weights; last.pt and best.pt hold "
                                     f"the last good epoch. Try a lower --lr or --dtype fp32.")
                    scaler.update()

                    for key, scalar in [("policy_loss", policy_loss), ("value_loss", value_loss), ("grad_norm", grad_norm),
                                       ("approx_kl", approx_kl), ("clipfrac", clipfrac), ("entropy", mean_over_decisions(out.entropy, out.decisions))]:
                        stats[key].append(scalar.detach())
            instances += batch_size

            # LOGGING (the .item() calls sync with the GPU once per batch)
            epoch_costs.append(cost.mean().item())
            writer.add_scalar("charts/cost", epoch_costs[-1], instances)
            writer.add_scalar("charts/gradient_updates", gradient_updates, instances)
            writer.add_scalar("charts/skipped_updates", skipped_updates, instances)
            writer.add_scalar("charts/scaler_skips", scaler_skips, instances)
            writer.add_scalar("charts/instances", instances, instances)
            writer.add_scalar("charts/temperature", 1.0, instances)
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], instances)
            writer.add_scalar("charts/SPS", instances / (loop_start_wall + time.time() - start_time), instances)
            for key, values in stats.items():  # the mean over all minibatches of the batch
                writer.add_scalar(f"losses/{key}", torch.stack(values).float().mean().item(), instances)
            writer.add_scalar("losses/advantage_std", advantage.std().item(), instances)
            # after the .item() syncs above, so on a GPU this is the batch's real time
            writer.add_scalar("charts/batch_time_ms", 1000 * (time.time() - batch_start), instances)
            if stop_signals:
                save_atomic(training_state(epoch, batch_idx + 1), os.path.join(run_path, "last.pt"))
                writer.close()
                print(f"stopped: saved {os.path.join(run_path, 'last.pt')}; continue with: python {script} --resume {run_path}")
                sys.exit(128 + stop_signals[0])

        train_time = time.time() - epoch_start
        if device.type == "cuda":
            writer.add_scalar("charts/peak_memory_gb", torch.cuda.max_memory_allocated(device) / 2**30, epoch)
        # VALIDATION, CHECKPOINTS
        val_cost = evaluate(policy, val_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
        writer.add_scalar("val/cost", val_cost, epoch)
        writer.add_scalar("val/cost_vs_updates", val_cost, gradient_updates)
        writer.add_scalar("charts/wall_time_s", loop_start_wall + time.time() - start_time, epoch)  # x-axis of cost vs time
        if val_cost < best_val_cost:
            best_val_cost, best_epoch = val_cost, epoch
            save_atomic({"model": policy.state_dict(), "critic": critic.state_dict(), "args": asdict(args), "script": script, "epoch": epoch,
                         "gradient_updates": gradient_updates, "val_cost": val_cost}, os.path.join(run_path, "best.pt"))
        train_cost, epoch_costs = np.mean(epoch_costs), []
        save_atomic(training_state(epoch + 1, 0), os.path.join(run_path, "last.pt"))  # the last thing in an epoch
        print(f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} "
              f"(best {best_val_cost:.4f} @ {best_epoch}), {gradient_updates} updates, "
              f"{1000 * train_time / max(1, args.num_batches_per_epoch - first_batch):.0f} ms/batch, "
              f"epoch {time.time() - epoch_start:.1f}s", flush=True)

    # TEST: reload the best checkpoint from disk and evaluate it on the fixed test set
    best = torch.load(os.path.join(run_path, "best.pt"), map_location=device, weights_only=True)
    best_policy = AttentionModel(env, args.embed_dim, args.n_layers, args.n_heads, normalization=args.normalization)
    best_policy.load_state_dict(best["model"])
    test_cost = evaluate(best_policy.to(device), test_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
    writer.add_scalar("test/cost", test_cost, best["epoch"])
    wall_time = loop_start_wall + time.time() - start_time
    result = {"env": env.name, "algorithm": args.exp_name, "seed": args.seed, "best_epoch": best["epoch"],
              "best_val_cost": best["val_cost"], "test_cost": test_cost, "gradient_updates": gradient_updates,
              "skipped_updates": skipped_updates, "scaler_skips": scaler_skips, "instances": instances, "wall_time_s": wall_time, "args": asdict(args)}
    with open(os.path.join(run_path, "result.json"), "w") as f:
        json.dump(result, f, indent=2)
    print(f"{env.name} {args.exp_name} seed {args.seed}: test cost {test_cost:.4f} (best epoch {best['epoch']}, "
          f"val {best['val_cost']:.4f}), {gradient_updates} gradient updates, {wall_time:.0f}s -> {run_path}")
    writer.close()
