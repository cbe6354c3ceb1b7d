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

`--rl4co` runs RL4CO's PPO instead (docs/rl4co.md): the whole batch sampled in one pass,
the minibatches reshuffled in every inner epoch, the advantage recomputed in every minibatch with
the current critic, the critic's encoder a copy of the actor's, max_grad_norm 0.5, one training set
reused every epoch, and under fp16 the clip on the loss-scaled gradients.

Usage:
    python ppo.py --env tsp100 --seed 42
    python ppo.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
    tensorboard --logdir runs
"""

import math
import os
import random
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from common import Encoder, evaluate, generate, index_instances, kool_dataset, mean_over_decisions, merge_minibatches
from common import tour_cost
from common import backward_and_clip, build_policy, check_args, finish_run, install_stop_handlers, load_best
from common import lock_run_folder, minibatch_count, open_writer, parse_args, restore, save_best, save_last, stop_run
from common import Progress, apply_rl4co, log_scalars, log_step_size, set_lr_and_weight_decay, shard
from common import instances_to, stop_requested, update_is_finite, weights_snapshot


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (the algorithm), part of the run name"""
    env: str = "tsp50"
    """the problem: tsp<N> or cvrp<N> (N customers), e.g. tsp50, tsp100, cvrp50, cvrp100"""
    seed: int = 42
    """seed of python, numpy, torch and the training-instance generator"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True` (CleanRL's flag). It does not make CUDA runs
    repeatable: the AM has no convolutions, and its GPU backward has atomic adds (docs/reliability.md)"""
    device: str = "auto"
    """auto (cuda if available, else cpu), cpu, cuda or cuda:<index>"""
    dtype: Literal["auto", "fp32", "fp16", "bf16"] = "auto"
    """autocast precision: auto = fp16 on CUDA (with a GradScaler), fp32 on the CPU; or bf16 (docs/performance.md)"""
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
    weight_decay: float = 0.0
    """Adam's weight decay (L2); 0 in the paper and in RL4CO's configs"""
    lr_milestones: Tuple[int, ...] = ()
    """epochs at which the learning rate is multiplied by --lr-gamma (MultiStepLR stepped per epoch; RL4CO's
    experiment configs: 80 95); none, as the paper states"""
    lr_gamma: float = 0.1
    """the factor of each --lr-milestones step"""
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
    """torch.compile the encoder(s): meant for CUDA (slower on a small CPU, see docs/performance.md)"""
    track: bool = False
    """if toggled, the run is also tracked with Weights & Biases (optional: pip install wandb)"""
    wandb_project_name: str = "baseline-free-nco"
    """the wandb project name"""
    wandb_entity: Optional[str] = None
    """the entity (team) of the wandb project"""
    rl4co: bool = False
    """run the paper's RL4CO configuration where it differs from the textbook algorithm (docs/rl4co.md)"""
    rl4co_fp16_logits: bool = False
    """round the pointer logits, tanh and x10 to fp16 as RL4CO's fp16 run does (log-softmax fp32), at fp32
    speed on any device; not implied by --rl4co; refused with --dtype bf16"""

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
    """reproduce RL4CO: draw one set of train_size instances and train on it every epoch (on with --rl4co);
    drawn on the CPU from the seed, so the same set on any device"""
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


def ppo_loss(
    log_likelihood,
    old_log_likelihood,
    advantage,
    value,
    cost,
    entropy,
    clip_coef: float,
    vf_coef: float,
    ent_coef: float,
):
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


if __name__ == "__main__":
    args, run = parse_args(Args, __file__, keep=("critic_hidden",))
    env, device, amp_dtype = run.env, run.device, run.amp_dtype
    # --rl4co: the paper's RL4CO runs (docs/rl4co.md); flags given explicitly win; RL4CO's PPO clips at 0.5
    apply_rl4co(
        args,
        run,
        reuse_train_set=True,
        rl4co_full_batch_rollout=True,
        rl4co_minibatch_advantage=True,
        rl4co_critic_from_actor=True,
        rl4co_clip_scaled_gradients=True,
        max_grad_norm=0.5,
    )
    # Algorithm specific checks
    check_args(args, ["update_epochs"], lambda v: v >= 1, "an integer >= 1")
    check_args(args, ["clip_coef", "critic_hidden"], lambda v: v > 0, "a number > 0")
    check_args(args, ["vf_coef", "ent_coef"], lambda v: v >= 0, "a number >= 0")
    # GRADIENT UPDATES: K inner epochs over k minibatches per batch
    args.num_minibatches = minibatch_count(args, run.world)
    args.num_batches_per_epoch = math.ceil(args.train_size / args.batch_size)
    args.updates_per_batch = args.update_epochs * args.num_minibatches
    args.total_gradient_updates = args.epochs * args.num_batches_per_epoch * args.updates_per_batch
    print(
        f"{'resuming' if run.resumed else 'run'} {run.path}: {device}, {run.precision}, "
        f"{args.num_batches_per_epoch} batches/epoch, {args.updates_per_batch} gradient update(s)/batch, "
        f"{args.total_gradient_updates} planned in total"
    )
    lock_run_folder(run)  # one process per run folder: a second one exits 2

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.backends.cudnn.benchmark = not args.torch_deterministic
    generator = torch.Generator(device).manual_seed(args.seed)
    val_set, test_set = kool_dataset(env, "val", args.val_size), kool_dataset(env, "test", args.test_size)

    policy = build_policy(env, args).to(device)
    if args.compile:
        policy.encoder.compile()  # in place: checkpoints keep the plain parameter names
    critic = Critic(env, args.embed_dim, args.n_layers, args.n_heads, args.normalization, args.critic_hidden).to(device)
    if args.rl4co_critic_from_actor:
        critic.encoder.load_state_dict(policy.encoder.state_dict())
    if args.compile:
        critic.encoder.compile()
    parameters = list(policy.parameters()) + list(critic.parameters())
    # one optimizer for actor and critic, as RL4CO
    optimizer = torch.optim.Adam(parameters, lr=args.lr, weight_decay=args.weight_decay)
    # fp16 needs loss scaling against gradient underflow; bf16 and fp32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    autocast = lambda: torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731
    # RL4CO's fixed training set: drawn on the CPU from the seed, then moved, so that it is one set on any
    # device and after a resume on another (a CUDA generator's stream is not the CPU's for the same seed).
    if args.reuse_train_set:
        train_set = generate(env, args.train_size, "cpu", torch.Generator().manual_seed(args.seed))
        train_set = instances_to(train_set, device)
    # A resumed run takes the weights, the optimizer, every random state and the loop state from last.pt.
    loop = restore(run, generator, optimizer, scaler, model=policy, critic=critic)
    writer = open_writer(run, args, loop)
    stop_signals = install_stop_handlers()  # Ctrl-C / SIGTERM: stop after the batch with last.pt saved

    def save_checkpoint():  # last.pt: everything a resumed run needs to continue where this one stands
        save_last(
            run, args, loop, generator, optimizer, scaler, writer, model=policy.state_dict(), critic=critic.state_dict()
        )

    for epoch in range(loop.epoch, args.epochs):
        set_lr_and_weight_decay(optimizer, args, epoch)  # the epoch's lr (--lr-milestones), exact on resume
        if device.type == "cuda":  # charts/peak_memory_gb is each epoch's own peak
            torch.cuda.reset_peak_memory_stats(device)
        policy.train()
        critic.train()
        epoch_start, first_batch = time.time(), loop.batch if epoch == loop.epoch else 0
        later_batches = (args.epochs - epoch - 1) * args.num_batches_per_epoch
        progress = Progress(f"epoch {epoch}", args.num_batches_per_epoch, first_batch, later_batches)
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            if args.reuse_train_set:
                first = batch_idx * args.batch_size
                instance = index_instances(train_set, slice(first, first + batch_size))
            else:
                instance = generate(env, batch_size, device, generator)
            instance, batch_size = shard(instance, run)  # torchrun: this rank's instances of the batch

            # ROLLOUT: one sample per instance at T = 1, without gradients, each minibatch in a forward
            # pass of its own: batch norm normalizes over one pass, so the old log-likelihoods and values
            # come from the very networks that sampled (docstring). --rl4co: one pass.
            minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)  # (b,) each
            mb_instances = [index_instances(instance, mb) for mb in minibatches]  # gathered once for K epochs
            with torch.no_grad(), autocast():
                if args.rl4co_full_batch_rollout:
                    rollout = policy.sample(instance)
                    actions, old_log_likelihood = rollout.actions, rollout.log_likelihood  # (B, 1, T), (B, 1)
                else:
                    # One encoder pass per minibatch serves its sampling and its old log-likelihoods.
                    caches = [policy.encode(mb_instance) for mb_instance in mb_instances]
                    parts = [
                        policy.sample(mb_inst, cache=cache, need_log_likelihood=False).actions
                        for mb_inst, cache in zip(mb_instances, caches)
                    ]  # (b, 1, T_j)
                    actions = merge_minibatches(parts, minibatches, batch_size)  # (B, 1, T)
                    old_log_likelihood = torch.empty(actions.shape[:2], device=device)  # (B, 1)
                    for mb, mb_inst, cache in zip(minibatches, mb_instances, caches):
                        old_log_likelihood[mb] = policy.score(mb_inst, actions[mb], cache=cache).log_likelihood
                old_value = torch.empty(batch_size, device=device)  # (B,), per minibatch: the critic has batch norm too
                for mb, mb_inst in zip(minibatches, mb_instances):
                    old_value[mb] = critic(mb_inst)
            old_log_likelihood = old_log_likelihood[:, 0]  # (B,)
            cost = tour_cost(env, instance, actions)[:, 0]  # (B,)

            # ADVANTAGES over the full batch, with the critic as it was before the updates
            advantage = ppo_advantage(cost, old_value)  # (B,)

            before = weights_snapshot(parameters)  # charts/update_norm: this batch's step
            # UPDATE: K inner epochs over the same minibatches, in a fresh order each time
            stats = defaultdict(list)
            for update_epoch in range(args.update_epochs):
                if args.rl4co_full_batch_rollout and update_epoch > 0:  # RL4CO reshuffles its minibatches
                    minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)
                    mb_instances = [index_instances(instance, mb) for mb in minibatches]
                for j in torch.randperm(args.num_minibatches).tolist():
                    mb, mb_inst = minibatches[j], mb_instances[j]
                    with autocast():
                        out = policy.score(mb_inst, actions[mb])
                        value = critic(mb_inst)  # (b,)
                    # RL4CO: the advantage from the current critic, after the updates so far.
                    mb_advantage = ppo_advantage(cost[mb], value) if args.rl4co_minibatch_advantage else advantage[mb]
                    loss, policy_loss, value_loss, approx_kl, clipfrac = ppo_loss(
                        out.log_likelihood[:, 0],
                        old_log_likelihood[mb],
                        mb_advantage,
                        value,
                        cost[mb],
                        out.entropy[:, 0],
                        args.clip_coef,
                        args.vf_coef,
                        args.ent_coef,
                    )
                    grad_norm = backward_and_clip(
                        loss, parameters, optimizer, scaler, args.max_grad_norm, args.rl4co_clip_scaled_gradients
                    )
                    # A non-finite loss or gradient skips the step and is counted (common.update_is_finite).
                    if update_is_finite(loss, grad_norm, scaler, loop, args.max_consecutive_skips, epoch, batch_idx):
                        scaler.step(optimizer)  # optimizer.step() at the current loss scale
                        loop.gradient_updates += 1
                    scaler.update()
                    entropy = mean_over_decisions(out.entropy, out.decisions)
                    batch_stats = dict(
                        policy_loss=policy_loss,
                        value_loss=value_loss,
                        grad_norm=grad_norm,
                        approx_kl=approx_kl,
                        clipfrac=clipfrac,
                        entropy=entropy,
                    )
                    for key, scalar in batch_stats.items():
                        stats[key].append(scalar.detach())
            loop.instances += batch_size * run.world

            # LOGGING (the .item() calls sync with the GPU once per batch)
            loop.epoch_costs.append(cost.mean().item())
            scalars = {
                "charts/cost": loop.epoch_costs[-1],
                "charts/gradient_updates": loop.gradient_updates,
                "charts/skipped_updates": loop.skipped_updates,
                "charts/scaler_skips": loop.scaler_skips,
                "charts/instances": loop.instances,
                "charts/temperature": 1.0,
                "charts/learning_rate": optimizer.param_groups[0]["lr"],
                "charts/SPS": loop.instances / loop.wall_time(),
                # the mean over the batch's minibatches; first_*: its first update, before any step (batch norm)
                **{f"losses/{key}": torch.stack(values).float().mean().item() for key, values in stats.items()},
                **{f"losses/first_{key}": stats[key][0].float().item() for key in ("approx_kl", "clipfrac")},
                "losses/advantage_std": advantage.std().item(),
            }
            log_scalars(writer, scalars, loop.instances)
            log_step_size(writer, scaler, parameters, before, loop.instances)  # charts/update_norm: actor and critic
            policy.logit_stats.log(writer, loop.instances)  # diagnostics/saturated_positive, _ties, nonfinite_logits
            # after the .item() syncs above, so on a GPU this is the batch's real time
            writer.add_scalar("charts/batch_time_ms", 1000 * (time.time() - batch_start), loop.instances)
            progress.update(batch_idx + 1, loop.epoch_costs[-1])  # a line every 30 s or tenth of the epoch
            if stop_requested(stop_signals):  # on any rank under torchrun
                loop.epoch, loop.batch = epoch, batch_idx + 1
                save_checkpoint()
                stop_run(run, writer, stop_signals)

        train_time = time.time() - epoch_start
        if device.type == "cuda":
            writer.add_scalar("charts/peak_memory_gb", torch.cuda.max_memory_allocated(device) / 2**30, epoch)
        # VALIDATION, CHECKPOINTS
        val_cost = evaluate(policy, val_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
        writer.add_scalar("val/cost", val_cost, epoch)
        writer.add_scalar("val/cost_vs_updates", val_cost, loop.gradient_updates)
        writer.add_scalar("charts/wall_time_s", loop.wall_time(), epoch)  # x-axis of cost vs time
        if val_cost < loop.best_val_cost:
            loop.best_val_cost, loop.best_epoch = val_cost, epoch
            save_best(run, args, loop, writer, model=policy.state_dict(), critic=critic.state_dict())
        train_cost, loop.epoch_costs = np.mean(loop.epoch_costs), []
        loop.epoch, loop.batch = epoch + 1, 0
        save_checkpoint()  # the epoch's last act
        print(
            f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} (best {loop.best_val_cost:.4f} "
            f"@ {loop.best_epoch}), {loop.gradient_updates} updates, "
            f"{1000 * train_time / max(1, args.num_batches_per_epoch - first_batch):.0f} ms/batch, "
            f"epoch {time.time() - epoch_start:.1f}s",
            flush=True,
        )

    # TEST: reload the best checkpoint from disk and evaluate it on the fixed test set
    best_policy, best = load_best(run, args)
    test_cost = evaluate(best_policy, test_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
    finish_run(run, args, loop, writer, best, test_cost)
