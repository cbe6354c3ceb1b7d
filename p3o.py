"""P3O: Pairwise Proximal Policy Optimization (Wu, Zhu, Liu, Jiao & Chen, 2023, "Pairwise Proximal
Policy Optimization: Harnessing Relative Feedback for LLM Alignment") for routing, as in
"Baseline-Free Policy Optimization for Neural Combinatorial Optimization" (Sec. 3.4).

For each instance two trajectories are sampled at temperature T; the pair advantage is their reward
difference, A = R(tau1) - R(tau2) = C(tau2) - C(tau1), and the policy maximizes A * delta with
delta = logp(tau1) - logp(tau2), delta clipped jointly to delta_old +- eps (the v2 "joint" clip,
Eq. 3): L = -mean(min(A delta, A clip(delta, delta_old - eps, delta_old + eps))). No critic, no
frozen policy: the pair is its own reference. The same K = 2 inner epochs over minibatches of a
quarter of the instances (with both trajectories) and the same temperature schedule (2.0 -> 1.0
over the first 30% of the epochs) as GRPO: 8 gradient updates per batch.

Batch norm and the ratio: the minibatches (whole pairs) are composed once per batch and each is
sampled in a forward pass of its own, then its old log-likelihoods are scored with the same
composition, under the batch-norm statistics that sampled it: delta == delta_old exactly at each
minibatch's first update. `--rl4co` samples the whole batch in one pass instead (README: RL4CO
behaviour).

Usage:
    python p3o.py --env tsp100 --seed 42
    python p3o.py --env tsp20 --epochs 3 --train-size 20000 --val-size 1000 --test-size 1000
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
import tyro
from torch.utils.tensorboard import SummaryWriter

from common import (AttentionModel, check_loss_scale, check_writable_dir, evaluate, generate, index_instances,
                    kool_dataset, make_env, mean_over_decisions, merge_minibatches, resolve_device, rng_state,
                    save_atomic, set_rng_state, tour_cost)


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
    """fraction of the batch's instances (with both trajectories) in one minibatch"""
    clip_coef: float = 0.2
    """epsilon of the joint clip of delta around delta_old"""
    temp_init: float = 2.0
    """sampling temperature at epoch 0"""
    temp_final: float = 1.0
    """sampling temperature after the annealing"""
    temp_anneal_fraction: float = 0.3
    """fraction of the epochs over which the temperature falls linearly from temp_init to temp_final"""
    rl4co_full_batch_rollout: bool = False
    """reproduce RL4CO: one sampling pass over the whole batch, the old log-likelihoods from it (on with --rl4co)"""
    rl4co_clip_scaled_gradients: bool = False
    """reproduce RL4CO's manual optimization under fp16: clip the loss-scaled gradients (on with --rl4co)"""

    # to be filled in runtime
    temp_anneal_epochs: float = 0.0
    """epochs of the temperature annealing (computed: temp_anneal_fraction x the first --epochs, kept on resume)"""
    num_minibatches: int = 0
    """minibatches per inner epoch (computed: 1 / minibatch_fraction)"""
    num_batches_per_epoch: int = 0
    """batches per epoch (computed)"""
    updates_per_batch: int = 0
    """gradient updates per batch (computed)"""
    total_gradient_updates: int = 0
    """planned gradient updates of the whole run (computed)"""


def p3o_advantage(cost: torch.Tensor) -> torch.Tensor:
    """Pair advantage of Sec. 3.4: A = R(tau1) - R(tau2) = C(tau2) - C(tau1); cost (B, 2) -> (B,).

    Positive when the first trajectory is the cheaper one; zero for a pair of equal costs.
    """
    return cost[:, 1] - cost[:, 0]


def p3o_loss(log_likelihood, old_log_likelihood, advantage, clip_coef: float):
    """P3O with the joint (v2) clip, Eq. 3: -mean(min(A delta, A clip(delta, delta_old -+ eps))).

    log_likelihood, old_log_likelihood: (b, 2); advantage: (b,); delta = logp(tau1) - logp(tau2).
    Returns (loss, approx_kl of the single trajectories, clipfrac of delta).
    """
    delta = log_likelihood[:, 0] - log_likelihood[:, 1]  # (b,)
    delta_old = old_log_likelihood[:, 0] - old_log_likelihood[:, 1]  # (b,)
    clipped = torch.clamp(delta, delta_old - clip_coef, delta_old + clip_coef)
    objective = torch.min(advantage * delta, advantage * clipped)
    with torch.no_grad():
        log_ratio = log_likelihood - old_log_likelihood  # (b, 2)
        approx_kl = (log_ratio.exp() - 1.0 - log_ratio).mean()
        clipfrac = ((delta - delta_old).abs() > clip_coef).float().mean()
    return -objective.mean(), approx_kl, clipfrac


def temperature_at(epoch: int, anneal_epochs: float, temp_init: float, temp_final: float) -> float:
    """Linear from temp_init at epoch 0 to temp_final at epoch `anneal_epochs`, then flat."""
    if anneal_epochs <= 0:
        return temp_final
    return temp_init + (temp_final - temp_init) * min(1.0, epoch / anneal_epochs)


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
        for name in ("env", "train_size", "batch_size", "n_layers", "n_heads", "embed_dim", "normalization"):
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
    if args.rl4co:  # the paper's RL4CO runs (README: RL4CO behaviour)
        args.rl4co_full_batch_rollout = args.rl4co_clip_scaled_gradients = True
        print("--rl4co: --rl4co-full-batch-rollout --rl4co-clip-scaled-gradients")
    # Algorithm specific checks
    if args.update_epochs < 1:
        fail(f"--update-epochs {args.update_epochs} is invalid: expected an integer >= 1")
    for name in ("clip_coef", "temp_init", "temp_final"):
        if not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is invalid: expected a number > 0")
    if not 0 <= args.temp_anneal_fraction <= 1:
        fail(f"--temp-anneal-fraction {args.temp_anneal_fraction} is invalid: expected a number in [0, 1]")
    args.num_minibatches = round(1 / args.minibatch_fraction) if 0 < args.minibatch_fraction <= 1 else 0
    last_batch = args.train_size % args.batch_size
    if (not 0 < args.minibatch_fraction <= 1 or abs(args.num_minibatches * args.minibatch_fraction - 1) > 1e-9
            or args.batch_size % args.num_minibatches or 0 < last_batch < args.num_minibatches):
        fail(f"--minibatch-fraction {args.minibatch_fraction} is invalid with --batch-size {args.batch_size}: "
             "expected 1/k for an integer k that divides the batch size (e.g. 1, 0.5, 0.25)"
             + (f", and a last batch (here {last_batch}) of at least k instances" if last_batch else ""))
    if not resumed or "temp_anneal_epochs" not in resumed["args"]:
        # Fixed when the run starts: resuming with more --epochs must not stretch the schedule.
        args.temp_anneal_epochs = args.temp_anneal_fraction * (saved_args["epochs"] if resumed else args.epochs)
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
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr)
    # fp16 needs loss scaling against gradient underflow; bf16 and fp32 do not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp_dtype == torch.float16)
    autocast = lambda: torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None)  # noqa: E731

    # Loop state; a resumed run takes it, the weights and every random state from last.pt.
    loop = {"epoch": 0, "batch": 0, "gradient_updates": 0, "instances": 0, "skipped_updates": 0, "scaler_skips": 0,
            "best_val_cost": math.inf, "best_epoch": -1, "wall_time_s": 0.0, "epoch_costs": []}
    if resumed:
        policy.load_state_dict(resumed["model"])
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
        return {"model": policy.state_dict(), "args": asdict(args), "script": script, "epoch": next_epoch - (next_batch == 0),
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
        temperature = temperature_at(epoch, args.temp_anneal_epochs, args.temp_init, args.temp_final)
        epoch_start = time.time()
        first_batch = loop["batch"] if epoch == loop["epoch"] else 0
        for batch_idx in range(first_batch, args.num_batches_per_epoch):
            batch_start = time.time()
            batch_size = min(args.batch_size, args.train_size - batch_idx * args.batch_size)
            instance = generate(env, batch_size, device, generator)

            # ROLLOUT: a pair of samples per instance at temperature T, without gradients, one minibatch
            # (whole pairs) at a time. In train mode batch norm normalizes with the statistics of the
            # instances in one forward pass, so each minibatch is sampled in a pass of its own, and its old
            # log-likelihoods are scored with that same composition by the scorer the updates use: the ratio
            # compares each trajectory with the policy that drew it, and is exactly 1 at the first update in
            # any precision. (--rl4co: the whole batch in one pass, as RL4CO does.)
            minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)  # (b,) each
            mb_instances = [index_instances(instance, mb) for mb in minibatches]  # gathered once for K epochs
            with torch.no_grad(), autocast():
                if args.rl4co_full_batch_rollout:
                    rollout = policy(instance, "sample", 2, temperature=temperature)
                    actions, old_log_likelihood = rollout.actions, rollout.log_likelihood  # (B, 2, T), (B, 2)
                else:
                    # One encoder pass per minibatch serves its sampling and its old log-likelihoods.
                    caches = [policy.encode(mb_instance) for mb_instance in mb_instances]
                    parts = [policy.decode(mb_instance, cache, "sample", 2, temperature=temperature,
                                           need_log_likelihood=False).actions
                             for mb_instance, cache in zip(mb_instances, caches)]  # (b, 2, T_j)
                    actions = merge_minibatches(parts, minibatches, batch_size)  # (B, 2, T)
                    old_log_likelihood = torch.empty(actions.shape[:2], device=device)  # (B, 2)
                    for mb, mb_instance, cache in zip(minibatches, mb_instances, caches):
                        old_log_likelihood[mb] = policy.score(mb_instance, cache, actions[mb],
                                                              temperature=temperature).log_likelihood
            cost = tour_cost(env, instance, actions)  # (B, 2)

            # ADVANTAGES over the full batch
            advantage = p3o_advantage(cost)  # (B,)

            # UPDATE: K inner epochs over the same minibatches, in a fresh order each time
            stats = defaultdict(list)
            for update_epoch in range(args.update_epochs):
                if args.rl4co_full_batch_rollout and update_epoch > 0:  # RL4CO reshuffles its minibatches
                    minibatches = torch.randperm(batch_size, device=device).tensor_split(args.num_minibatches)
                    mb_instances = [index_instances(instance, mb) for mb in minibatches]
                for j in torch.randperm(args.num_minibatches).tolist():
                    mb, mb_instance = minibatches[j], mb_instances[j]
                    with autocast():
                        out = policy(mb_instance, actions=actions[mb], temperature=temperature)
                    loss, approx_kl, clipfrac = p3o_loss(out.log_likelihood, old_log_likelihood[mb], advantage[mb],
                                                         args.clip_coef)
                    optimizer.zero_grad(set_to_none=True)
                    scaler.scale(loss).backward()
                    if not args.rl4co_clip_scaled_gradients:
                        scaler.unscale_(optimizer)  # clip the true gradients, not the fp16-scaled ones
                    grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), args.max_grad_norm)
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

                    for key, scalar in [("policy_loss", loss), ("grad_norm", grad_norm), ("approx_kl", approx_kl),
                                       ("clipfrac", clipfrac), ("entropy", mean_over_decisions(out.entropy, out.decisions))]:
                        stats[key].append(scalar.detach())
            instances += batch_size

            # LOGGING (the .item() calls sync with the GPU once per batch)
            epoch_costs.append(cost.mean().item())
            writer.add_scalar("charts/cost", epoch_costs[-1], instances)
            writer.add_scalar("charts/gradient_updates", gradient_updates, instances)
            writer.add_scalar("charts/skipped_updates", skipped_updates, instances)
            writer.add_scalar("charts/scaler_skips", scaler_skips, instances)
            writer.add_scalar("charts/instances", instances, instances)
            writer.add_scalar("charts/temperature", temperature, instances)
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
            save_atomic({"model": policy.state_dict(), "args": asdict(args), "script": script, "epoch": epoch,
                         "gradient_updates": gradient_updates, "val_cost": val_cost}, os.path.join(run_path, "best.pt"))
        train_cost, epoch_costs = np.mean(epoch_costs), []
        save_atomic(training_state(epoch + 1, 0), os.path.join(run_path, "last.pt"))  # the last thing in an epoch
        print(f"epoch {epoch}: train cost {train_cost:.4f}, val cost {val_cost:.4f} "
              f"(best {best_val_cost:.4f} @ {best_epoch}), temperature {temperature:.2f}, {gradient_updates} updates, "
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
