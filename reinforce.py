"""REINFORCE with a greedy rollout baseline (Kool, van Hoof & Welling, "Attention, Learn to Solve Routing
Problems!", ICLR 2019), as RL4CO runs it in "Baseline-Free Policy Optimization for Neural Combinatorial Optimization".

One sampled solution per instance; advantage = C_greedy(x) - C(tau), where C_greedy is the cost of a frozen copy
of the policy decoding greedily. During the first `bl_warmup_epochs` the baseline is blended with an exponential
moving average of the batch cost (beta 0.8; epoch 0 uses it alone). At each epoch end the policy replaces the
frozen copy if it is better on a baseline evaluation set by a one-sided paired t-test (p < 0.05); the evaluation
sets come from a generator of their own, so the training instances are those of the other four scripts for the
same seed. One gradient update per batch. `--rl4co` leaves the policy in eval mode after epoch 0, as RL4CO's
rollout baseline does (batch-norm statistics frozen; docs/rl4co.md).

Usage:
    python reinforce.py --env tsp100 --seed 42
    python reinforce.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
    tensorboard --logdir runs
"""

import copy
import math
import os
import random
import time
from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import numpy as np
import torch
import torch.nn as nn

from common import Progress, evaluate, generate, index_instances, init_state, instances_to, kool_dataset, step_state
from common import mean_over_decisions, tour_cost, backward_and_clip, build_policy, check_args, fail, finish_run
from common import install_stop_handlers, load_best, lock_run_folder, log_scalars, open_writer, parse_args, restore
from common import save_best, save_last, stop_run, update_is_finite, apply_rl4co, global_mean, log_step_size
from common import resume_seed, set_generator_state, set_lr_and_weight_decay, shard, stop_requested, weights_snapshot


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
    bl_warmup_epochs: int = 1
    """epochs of blending the exponential baseline into the rollout baseline (0: rollout only)"""
    bl_ema_beta: float = 0.8
    """decay of the exponential moving-average baseline used during warm-up"""
    bl_alpha: float = 0.05
    """significance level of the one-sided paired t-test that replaces the baseline policy"""
    bl_eval_size: int = 10_000
    """fresh instances on which the policy and the baseline policy are compared each epoch"""
    rl4co_eval_mode: bool = False
    """reproduce RL4CO: after epoch 0 train with the policy in eval mode (batch-norm stats frozen); on with --rl4co"""

    # to be filled in runtime
    num_batches_per_epoch: int = 0
    """batches per epoch (computed)"""
    updates_per_batch: int = 0
    """gradient updates per batch (computed)"""
    total_gradient_updates: int = 0
    """planned gradient updates of the whole run (computed)"""


def reinforce_loss(cost: torch.Tensor, baseline_cost: torch.Tensor, log_likelihood: torch.Tensor):
    """Policy-gradient loss of Sec. 3.2: -mean((b(x) - C(tau)) * log pi(tau|x)).

    The advantage is baseline cost minus sampled cost (= R(tau) - b_R(x) with R = -C), so a tour
    cheaper than the baseline has a positive advantage and its log-likelihood is pushed up.
    Returns (loss, advantage); the advantage carries no gradient.
    """
    advantage = (baseline_cost - cost).detach()  # (B,)
    return -(advantage * log_likelihood).mean(), advantage


def exponential_baseline(previous, batch_mean_cost: torch.Tensor, beta: float) -> torch.Tensor:
    """Kool's warm-up baseline: the first batch's mean cost, then beta * previous + (1 - beta) * mean."""
    batch_mean_cost = batch_mean_cost.detach()
    return batch_mean_cost if previous is None else beta * previous + (1.0 - beta) * batch_mean_cost


def warmup_alpha(epoch: int, warmup_epochs: int) -> float:
    """Weight of the rollout baseline in epoch `epoch` (0-based): 0 at epoch 0, 1 after warm-up."""
    return 1.0 if warmup_epochs <= 0 else min(1.0, epoch / warmup_epochs)


def one_sided_paired_ttest(candidate: torch.Tensor, baseline: torch.Tensor):
    """(t, p) of the paired t-test with H1: mean(candidate) < mean(baseline).

    p is taken from the normal CDF instead of Student's t: with the default 10,000 pairs (9,999
    degrees of freedom) the two differ by less than 1e-4 in p, and we need no scipy.
    """
    diff = (candidate - baseline).double()  # (n,)
    std = diff.std() if diff.numel() > 1 else diff.new_tensor(0.0)
    if std == 0:
        t = -math.inf if diff.mean() < 0 else (math.inf if diff.mean() > 0 else 0.0)
    else:
        t = float(diff.mean() / (std / math.sqrt(diff.numel())))
    return t, 0.5 * math.erfc(-t / math.sqrt(2.0))


class Diagnostics:
    """The collapse diagnostics that take more than a line of the loop. bn_drift (`batch`): the mean over batch-norm
    layers and channels of |batch mean - running mean| / running std in the training forward (pre-hooks, grad
    enabled); in eval mode (--rl4co after epoch 0) the running statistics stop following the policy. saturated_logits
    (`epoch`): the share of feasible logits with |tanh| > 0.99 along greedy tours: nothing left for the gradient."""

    def __init__(self, policy):
        self.drift, self.norms = [], [module for module in policy.modules() if isinstance(module, nn.BatchNorm1d)]
        for norm in self.norms:  # none with instance norm
            norm.register_forward_pre_hook(self.record_drift)

    def record_drift(self, module, inputs):
        if torch.is_grad_enabled():  # the training pass, not sampling, validation or the frozen baseline
            batch_mean = inputs[0].detach().float().mean(0)  # (D,) over the B*n rows
            std = (module.running_var + module.eps).sqrt()
            self.drift.append(((batch_mean - module.running_mean).abs() / std).mean())

    def batch(self) -> dict:
        drift = torch.stack(self.drift).mean().item() if self.drift else 0.0
        self.drift = []
        return {"diagnostics/bn_drift": drift} if self.norms else {}  # instance norm has no running statistics

    @torch.no_grad()
    def epoch(self, policy, env, instance) -> dict:
        was_training = policy.training
        policy.eval()  # a train-mode pass would move batch norm's running statistics
        cache = policy.encode(instance)
        actions = policy.greedy(instance, cache=cache).actions  # (B, 1, T)
        state, saturated, feasible = init_state(env, instance, 1), 0, 0
        for t in range(actions.shape[-1]):
            at_start = torch.full_like(state.done, t == 0)  # (B, 1)
            logits = policy.logits(cache, state.first, state.last, state.used, at_start, state.feasible)  # (B, 1, n)
            saturated += ((logits.abs() > 0.99 * policy.tanh_clipping) & state.feasible).sum()
            feasible += state.feasible.sum()
            state = step_state(env, instance, state, actions[..., t])
        policy.train(was_training)
        return {"diagnostics/saturated_logits": float(saturated / feasible)}


class RolloutBaseline:
    """Frozen greedy policy + its costs on an evaluation set; replaced when the policy beats it."""

    def __init__(self, policy, env, args, device, amp_dtype, state=None, reseed=0):
        self.env, self.args, self.device, self.amp_dtype = env, args, device, amp_dtype
        # Its own generator: the evaluation sets do not consume the training generator, so for the
        # same seed REINFORCE trains on the same instances as the other four scripts.
        self.generator = torch.Generator(device).manual_seed(args.seed + 2**40)  # no training seed's stream
        self.ema = None
        if state is None:
            self.update(policy)
        else:  # resuming: the saved frozen policy, evaluation set, costs and generator
            self.policy = self.frozen_copy(policy)
            self.policy.load_state_dict(state["policy"])
            self.eval_set, self.eval_costs, self.ema = state["eval_set"], state["eval_costs"], state["ema"]
            # Absent in checkpoints written before it had one; re-seeded where a state cannot move
            # between devices (a CUDA run resumed on a CPU), as common.restore does with the others.
            if "generator" in state and not set_generator_state(self.generator, state["generator"], reseed):
                print("resume: the baseline's evaluation-set generator re-seeded (saved on another device)")

    def update(self, policy):
        self.policy = self.frozen_copy(policy)
        # A fresh evaluation set at every replacement, so the next test is not on the data it won on.
        self.eval_set = generate(self.env, self.args.bl_eval_size, self.device, self.generator)
        self.eval_costs = evaluate(self.policy, self.eval_set, self.args.eval_batch_size, amp_dtype=self.amp_dtype)

    def frozen_copy(self, policy):
        """A copy of the policy in eval mode, without gradients, and without the policy's forward
        hooks (Diagnostics', which deepcopy would carry over with a copy of its recorder)."""
        frozen = copy.deepcopy(policy).eval().requires_grad_(False)
        frozen.logit_stats = None  # the policy's training-logit counts stay the policy's
        for module in frozen.modules():
            module._forward_pre_hooks.clear()
        return frozen

    @torch.no_grad()
    def __call__(self, instance, cost, epoch):
        """Baseline cost for a batch: (B,) or a scalar broadcast over it."""
        alpha = warmup_alpha(epoch, self.args.bl_warmup_epochs)
        rollout = ema = 0.0
        if alpha < 1.0:
            self.ema = ema = exponential_baseline(self.ema, global_mean(cost.mean()), self.args.bl_ema_beta)
        if alpha > 0.0:
            with torch.autocast(self.device.type, dtype=self.amp_dtype, enabled=self.amp_dtype is not None):
                actions = self.policy.greedy(instance).actions  # (B, 1, T)
            rollout = tour_cost(self.env, instance, actions)[:, 0]  # (B,)
        return alpha * rollout + (1.0 - alpha) * ema

    def epoch_callback(self, policy):
        """Compare the policy with the frozen one; replace it if better at p < bl_alpha."""
        candidate = evaluate(policy, self.eval_set, self.args.eval_batch_size, amp_dtype=self.amp_dtype)
        t, p = one_sided_paired_ttest(candidate, self.eval_costs)
        info = {"candidate_cost": candidate.mean().item(), "baseline_cost": self.eval_costs.mean().item(), "p_value": p}
        info["updated"] = float(t < 0 and p < self.args.bl_alpha)
        if info["updated"]:
            self.update(policy)
        return info

    def state_dict(self):
        return {
            "policy": self.policy.state_dict(),
            "eval_set": self.eval_set,
            "eval_costs": self.eval_costs,
            "ema": self.ema,
            "generator": self.generator.get_state(),
        }


if __name__ == "__main__":
    args, run = parse_args(Args, __file__)
    env, device, amp_dtype = run.env, run.device, run.amp_dtype
    # --rl4co: the paper's RL4CO runs (docs/rl4co.md); flags given explicitly win
    apply_rl4co(args, run, rl4co_eval_mode=True)
    # Algorithm specific checks
    check_args(args, ["bl_eval_size"], lambda v: v >= 1, "an integer >= 1")
    if not 0 <= args.bl_ema_beta < 1 or not 0 < args.bl_alpha < 1 or args.bl_warmup_epochs < 0:
        fail(
            f"--bl-ema-beta {args.bl_ema_beta}, --bl-alpha {args.bl_alpha}, --bl-warmup-epochs "
            f"{args.bl_warmup_epochs}: expected beta in [0, 1), alpha in (0, 1), warm-up epochs >= 0"
        )
    # GRADIENT UPDATES: one per batch
    args.num_batches_per_epoch = math.ceil(args.train_size / args.batch_size)
    args.updates_per_batch = 1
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
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    diagnostics = Diagnostics(policy)  # of a collapse (results/tsp100_collapse)
    # fp16 needs loss scaling against gradient underflow; bf16 and fp32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    autocast = lambda: torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731
    # Resuming: the saved frozen policy and evaluation set; reseed for a generator state that cannot move.
    baseline_state, reseed = (run.resumed["baseline"], resume_seed(run) + 2) if run.resumed else (None, 0)
    baseline = RolloutBaseline(policy, env, args, device, amp_dtype, baseline_state, reseed)
    # A resumed run takes the weights, the optimizer, every random state and the loop state from last.pt.
    loop = restore(run, generator, optimizer, scaler, model=policy)
    writer = open_writer(run, args, loop)
    stop_signals = install_stop_handlers()  # Ctrl-C / SIGTERM: stop after the batch with last.pt saved

    def save_checkpoint():  # last.pt: everything a resumed run needs to continue where this one stands
        parts = {"model": policy.state_dict(), "baseline": baseline.state_dict()}
        save_last(run, args, loop, generator, optimizer, scaler, writer, **parts)

    for epoch in range(loop.epoch, args.epochs):
        set_lr_and_weight_decay(optimizer, args, epoch)  # the epoch's lr (--lr-milestones), exact on resume
        if device.type == "cuda":  # charts/peak_memory_gb is each epoch's own peak
            torch.cuda.reset_peak_memory_stats(device)
        policy.train(not (args.rl4co_eval_mode and epoch > 0))
        epoch_start, first_batch = time.time(), loop.batch if epoch == loop.epoch else 0
        later_batches = (args.epochs - epoch - 1) * args.num_batches_per_epoch
        progress = Progress(f"epoch {epoch}", args.num_batches_per_epoch, first_batch, later_batches)
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            instance = generate(env, batch_size, device, generator)
            instance, batch_size = shard(instance, run)  # torchrun: this rank's instances of the batch

            # ROLLOUT: encode once with gradients, sample without building a graph, then score the
            # sampled actions with gradients in one parallel pass (cheaper than a graph per step).
            # Three autocast blocks, not one: autocast caches its low-precision copy of each weight until
            # the block ends, and on torch 2.3-2.9 (fixed since) a copy first made under no_grad (the
            # decoder's, while sampling) is reused by `score` without gradient history: no gradient.
            with autocast():
                cache = policy.encode(instance)
            with torch.no_grad(), autocast():
                actions = policy.sample(instance, cache=cache.detach(), need_log_likelihood=False).actions  # (B, 1, T)
            with autocast():
                scored = policy.score(instance, actions, cache=cache)  # log-likelihood (B, 1), entropy (B, 1, T)
            cost = tour_cost(env, instance, actions)[:, 0]  # (B,)

            before = weights_snapshot(policy.parameters())  # charts/update_norm: this batch's step
            # ADVANTAGE AND UPDATE
            baseline_cost = baseline(instance, cost, epoch)  # (B,) or scalar
            loss, advantage = reinforce_loss(cost, baseline_cost, scored.log_likelihood[:, 0])
            grad_norm = backward_and_clip(loss, policy.parameters(), optimizer, scaler, args.max_grad_norm)
            # A non-finite loss or gradient skips the step and is counted (common.update_is_finite).
            if update_is_finite(loss, grad_norm, scaler, loop, args.max_consecutive_skips, epoch, batch_idx):
                scaler.step(optimizer)  # optimizer.step() at the current loss scale
                loop.gradient_updates += 1
            scaler.update()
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
                "losses/policy_loss": loss.item(),
                "losses/grad_norm": grad_norm.item(),
                "losses/advantage_std": advantage.std().item() if batch_size > 1 else 0.0,
                "losses/entropy": mean_over_decisions(scored.entropy, scored.decisions).item(),
                # DIAGNOSTICS of a collapse: the baseline against the samples, advantages, batch-norm drift
                "diagnostics/baseline_cost": baseline_cost.mean().item(),
                "diagnostics/positive_advantages": (advantage > 0).float().mean().item(),
                **diagnostics.batch(),
            }
            log_scalars(writer, scalars, loop.instances)
            log_step_size(writer, scaler, policy.parameters(), before, loop.instances)  # charts/update_norm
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
        # VALIDATION, BASELINE UPDATE, CHECKPOINTS
        val_cost = evaluate(policy, val_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
        writer.add_scalar("val/cost", val_cost, epoch)
        writer.add_scalar("val/cost_vs_updates", val_cost, loop.gradient_updates)
        bl_info = baseline.epoch_callback(policy)
        diagnostic_set = instances_to(index_instances(val_set, slice(0, 256)), device)
        log_scalars(writer, diagnostics.epoch(policy, env, diagnostic_set), epoch)  # diagnostics/saturated_logits
        log_scalars(writer, {f"baseline/{key}": value for key, value in bl_info.items()}, epoch)
        writer.add_scalar("charts/wall_time_s", loop.wall_time(), epoch)  # x-axis of cost vs time
        if val_cost < loop.best_val_cost:
            loop.best_val_cost, loop.best_epoch = val_cost, epoch
            save_best(run, args, loop, writer, model=policy.state_dict())
        train_cost, loop.epoch_costs = np.mean(loop.epoch_costs), []
        loop.epoch, loop.batch = epoch + 1, 0
        save_checkpoint()  # the epoch's last act
        print(
            f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} (best {loop.best_val_cost:.4f} "
            f"@ {loop.best_epoch}), baseline {'updated' if bl_info['updated'] else 'kept'} "
            f"(p={bl_info['p_value']:.3g}), {loop.gradient_updates} updates, "
            f"{1000 * train_time / max(1, args.num_batches_per_epoch - first_batch):.0f} ms/batch, "
            f"epoch {time.time() - epoch_start:.1f}s",
            flush=True,
        )

    # TEST: reload the best checkpoint from disk and evaluate it on the fixed test set
    best_policy, best = load_best(run, args)
    test_cost = evaluate(best_policy, test_set, args.eval_batch_size, amp_dtype=amp_dtype).mean().item()
    finish_run(run, args, loop, writer, best, test_cost)
