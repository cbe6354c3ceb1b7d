"""RL4CO 0.7.0 itself on TSP-100, the paper's stated set-up (issue 30, item 3), resumable at any batch.

RL4CO's own AttentionModel (REINFORCE, rollout baseline after one exponential warm-up epoch) trained by its
own RL4COTrainer: 6 encoder layers, 8 heads, dim 128, batch 256, 100,000 fresh instances per epoch,
Adam lr 1e-4, no scheduler, gradient clip 1.0, float32 matmuls at "highest", one thread.

    .rl4co_venv/bin/python results/rl4co_tsp100/driver.py --out results/rl4co_tsp100/runs/seed42  # or run.sh

Lightning's checkpoint cannot resume this faithfully: RL4CO rebuilds, not restores, the warm-up's alpha, the
exponential baseline's moving average, the rollout baseline's policy and its values, and the epoch's data
with its baseline column, so a restart would redo the warm-up. `state.pt` in --out holds all of it (each
dataset as the RNG state that made it and its baseline column: a resume makes it again and checks it), the
RNG states and the logs; SIGINT/SIGTERM (or --stop-after-batches) writes it at the end of a batch, so do every
--save-every batches and each epoch's end (at the next epoch's first batch), and a rerun with the same --out
continues at the next batch. Logs: batches.jsonl (epoch, batch, train reward = -cost, loss, gradient norm
before clipping) and epochs.jsonl (greedy cost on RL4CO's own validation set and on Kool's seed-4321 set,
the rollout baseline's t-test and whether it was replaced).
"""

import copy
import json
import math
import os
import random
import sys
import time
import warnings

import lightning as L
import numpy as np
import torch
from rl4co.data.dataset import ExtraKeyDataset
from rl4co.envs import TSPEnv
from rl4co.models import AttentionModel
from rl4co.utils.lightning import get_lightning_device
from rl4co.utils.trainer import RL4COTrainer
from scipy.stats import ttest_rel
from tensordict import TensorDict

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)  # the script runs from results/; common.py is at the root (as in results/large_n)
from benchmarks.cli import ArgumentParser  # noqa: E402
from common import check_args, fail, install_stop_handlers, kool_dataset, make_env  # noqa: E402
from common import save_atomic, write_atomic  # noqa: E402

STATE = "state.pt"
# Must match for a resume: they fix the model, the data and the optimisation (--epochs may grow).
KEEP = "seed num_loc layers heads embed_dim batch_size train_size val_size kool_size lr precision device".split()


class StopRun(Exception):
    """Raised after state.pt is written on a stop request: ends trainer.fit at a batch boundary."""


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="run folder: state.pt, batches.jsonl, epochs.jsonl")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--num-loc", type=int, default=100, help="TSP size")
    p.add_argument("--layers", type=int, default=6, help="encoder layers (RL4CO's default is 3)")
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--embed-dim", type=int, default=128)
    p.add_argument("--batch-size", type=int, default=256, help="also RL4CO's validation and baseline batch")
    p.add_argument("--train-size", type=int, default=100_000, help="fresh instances per epoch")
    p.add_argument("--val-size", type=int, default=10_000, help="RL4CO's validation set and its baseline's set")
    p.add_argument("--kool-size", type=int, default=10_000, help="first K of Kool's 10,000 seed-4321 instances")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--precision", default="32-true", choices=["32-true", "16-mixed"], help="16-mixed: CUDA only")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--stop-after-batches", type=int, default=0, help="act as if a signal came after N batches")
    p.add_argument("--save-every", type=int, default=50, help="also write state.pt every N batches (0: never)")
    args = p.parse_args(argv)
    check_args(
        args,
        "epochs num_loc layers heads embed_dim batch_size train_size val_size".split(),
        lambda v: v > 0,
        "a positive integer",
    )
    check_args(args, ["num_loc"], lambda v: v >= 2, "an integer >= 2 (a tour needs two cities)")
    check_args(args, ["kool_size"], lambda v: 1 <= v <= 10_000, "1..10000 (the first K of Kool's 10K)")
    check_args(args, ["stop_after_batches", "save_every"], lambda v: v >= 0, "0 (never) or a positive integer")
    check_args(args, ["lr"], lambda v: v > 0, "a positive number")
    if args.embed_dim % args.heads or (args.embed_dim // args.heads) % 8 or args.embed_dim // args.heads > 128:
        fail(
            f"--embed-dim {args.embed_dim} / --heads {args.heads}: RL4CO needs a head size divisible by 8, at most 128"
        )
    if args.device == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: no CUDA device is available here; use --device cpu")
    if args.precision == "16-mixed" and args.device == "cpu":
        # Lightning turns 16-mixed on a CPU into bf16-mixed, and CPU fp16 autocast is not CUDA's.
        fail("--precision 16-mixed needs --device cuda: on a CPU Lightning would run bf16-mixed instead")
    return args


# ---- what RL4CO rebuilds instead of restoring: datasets, baseline, RNG, module modes -------------------------
RECIPES = {}  # id(dataset.data) -> how env.dataset made it (a wrapped dataset shares its `data` list)


def record_recipes(env) -> None:
    """env.dataset, each dataset it makes remembered by the RNG state that made it: state.pt then holds that
    state, its size and the baseline column, not the instances (an epoch of tsp100 is 80 MB), and a resume
    makes them again (`remake_dataset`, checked against a checksum)."""
    make = env.dataset

    def dataset(batch_size=[], phase="train", filename=None):
        assert filename is None, "the driver generates every dataset"
        rng = rng_states(env)
        made = make(batch_size, phase)
        RECIPES[id(made.data)] = {"rng": rng, "size": batch_size, "phase": phase, "checksum": checksum(made)}
        return made

    env.dataset = dataset


def checksum(dataset) -> float:
    return torch.stack([row["locs"] for row in dataset.data]).double().sum().item()  # (N, n, 2) summed


def dataset_recipe(dataset) -> dict:
    """How to make the dataset again: its recipe, with the rollout baseline's column ("extra") if it has one."""
    recipe = dict(RECIPES[id(dataset.data)])
    if isinstance(dataset, ExtraKeyDataset):
        recipe["extra"] = dataset.extra  # (N,) the rollout baseline's reward per instance
    return recipe


def remake_dataset(env, recipe: dict, start: int = 0):
    """dataset_recipe's inverse, from row `start` on (the rest of an interrupted epoch, in the same order);
    the run's RNG state is left as it was."""
    current = rng_states(env)
    set_rng_states(env, recipe["rng"])
    dataset = env.dataset(recipe["size"], recipe["phase"])
    set_rng_states(env, current)
    if checksum(dataset) != recipe["checksum"]:
        fail(f"a resumed dataset ({recipe['phase']}) is not the one saved: its RNG state made other instances")
    if start:
        rows = dataset.data[start:]
        dataset = env.dataset_cls(TensorDict({k: torch.stack([r[k] for r in rows]) for k in rows[0]}, [len(rows)]))
    return dataset.add_key("extra", recipe["extra"][start:]) if "extra" in recipe else dataset


def baseline_state(baseline) -> dict:
    """WarmupBaseline(RolloutBaseline) in full: alpha, the exponential average, the frozen policy, its set."""
    rollout = baseline.baseline
    return {
        "alpha": baseline.alpha,
        "n_epochs": baseline.n_epochs,
        "exp_beta": baseline.warmup_baseline.beta,
        "exp_v": baseline.warmup_baseline.v,
        "bl_alpha": rollout.bl_alpha,
        "policy": rollout.policy.state_dict(),
        "policy_modes": module_modes(rollout.policy),
        "dataset": dataset_recipe(rollout.dataset),
        "bl_vals": rollout.bl_vals,
        "mean": rollout.mean,
    }


def restore_baseline(model, state: dict, device) -> None:
    baseline, rollout = model.baseline, model.baseline.baseline
    baseline.alpha, baseline.n_epochs = state["alpha"], state["n_epochs"]
    baseline.warmup_baseline.beta, baseline.warmup_baseline.v = state["exp_beta"], state["exp_v"]
    rollout.bl_alpha = state["bl_alpha"]
    rollout.policy = copy.deepcopy(model.policy).to(device)  # as RolloutBaseline._update_policy makes it
    rollout.policy.load_state_dict(state["policy"])
    set_module_modes(rollout.policy, state["policy_modes"])
    rollout.dataset = remake_dataset(model.env, state["dataset"])
    rollout.bl_vals, rollout.mean = state["bl_vals"], state["mean"]


def module_modes(module) -> dict:
    # RolloutBaseline.rollout leaves the trained policy in eval mode from epoch 1 on (batch norm!): keep it.
    return {name: m.training for name, m in module.named_modules()}


def set_module_modes(module, modes: dict) -> None:
    for name, m in module.named_modules():
        m.training = modes[name]


def rng_states(env) -> dict:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": np.random.get_state(),
        "random": random.getstate(),
        "env": env.rng.get_state(),  # RL4CO's env.rng is torch's default generator (torch.manual_seed's)
    }


def set_rng_states(env, states: dict) -> None:
    env.rng.set_state(states["env"])
    torch.set_rng_state(states["torch"])
    if states["cuda"] is not None:
        torch.cuda.set_rng_state_all(states["cuda"])
    np.random.set_state(states["numpy"])
    random.setstate(states["random"])


def greedy_cost(policy, env, locs: torch.Tensor, batch_size: int, device, autocast) -> float:
    """Mean greedy tour length of RL4CO's policy on `locs` (N, n, 2), in eval mode as its validation runs.
    Sliced by hand, not by a DataLoader: a DataLoader draws from torch's RNG and would shift the run's."""
    modes = module_modes(policy)
    policy.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(locs), batch_size):
            chunk = locs[start : start + batch_size].to(device)  # (b, n, 2)
            td = env.reset(TensorDict({"locs": chunk}, batch_size=[len(chunk)]))
            with autocast():
                total -= policy(td, env, decode_type="greedy")["reward"].double().sum().item()
    set_module_modes(policy, modes)
    return total / len(locs)


# ---- the module: RL4CO's AttentionModel, with hooks that only record, save and restore -----------------------
class ResumableAttentionModel(AttentionModel):
    """RL4CO's AttentionModel; the training math is RL4CO's, the hooks log, save state.pt and restore it."""

    def attach(self, args, kool_locs, resume, log_files):
        self.args, self.kool_locs, self.resume, self.log_files = args, kool_locs, resume, log_files
        self.batches = resume["batches"] if resume else []
        self.epochs_log = resume["epochs"] if resume else []
        self.epoch_recipe, self.row_offset = None, 0  # the epoch's full data while a resumed epoch runs
        self.pending_rng, self.stop, self.batches_run, self.new_epoch = None, [], 0, False

    def setup(self, stage="fit"):
        if self.resume is None:
            return super().setup(stage)
        # RL4COLitModule.setup, with restored data and baseline instead of new ones (and no test set: fit only)
        state, device = self.resume, get_lightning_device(self)
        self.train_batch_size = self.val_batch_size = self.test_batch_size = self.data_cfg["batch_size"]
        self.val_dataset, self.test_dataset = remake_dataset(self.env, state["val_data"]), None
        self.dataloader_names = None
        restore_baseline(self, state["baseline"], device)
        self.row_offset = state["batch"] * self.train_batch_size
        self.pending_rng = state["rng"]
        if state["train_data"] is None:  # saved at the end of what was then the last epoch: RL4CO made no new data
            # Make it now, as RL4CO would have; Lightning's own RNG draws before batch 0 then follow as in one run.
            set_rng_states(self.env, state["rng"])
            self.train_dataset = self.wrap_dataset(self.env.dataset(self.data_cfg["train_data_size"], "train"))
            self.pending_rng = None
        else:
            self.epoch_recipe = state["train_data"]
            self.train_dataset = remake_dataset(self.env, self.epoch_recipe, self.row_offset)

    def on_train_start(self):
        self.stop = install_stop_handlers()  # after Lightning's own: its SIGTERM would stop mid-validation
        if self.resume is not None:
            self.trainer.optimizers[0].load_state_dict(self.resume["optimizer"])
            scaler = getattr(self.trainer.precision_plugin, "scaler", None)
            if scaler is not None and self.resume["scaler"] is not None:
                scaler.load_state_dict(self.resume["scaler"])

    def on_train_epoch_start(self):
        self.batch = self.first_batch = self.row_offset // self.train_batch_size
        self.epoch_start = time.time()

    def on_train_batch_start(self, batch, batch_idx):
        # The RNG is saved and restored here, right before a batch samples: between an epoch's end and its
        # next batch, Lightning creates DataLoader iterators, and each draws a seed from torch's RNG.
        if self.pending_rng is not None:
            set_rng_states(self.env, self.pending_rng)
            self.pending_rng = None
        if self.new_epoch:  # the state at an epoch's end, complete now that the next batch's RNG is known
            self.new_epoch = False
            self.save(self.current_epoch, 0, dataset_recipe(self.train_dataset))
            if self.stop:
                raise StopRun(f"stopped at the end of epoch {self.current_epoch - 1}")
        self.batch_start = time.time()

    def on_before_optimizer_step(self, optimizer):
        # Lightning calls this before it clips (and, under 16-mixed, after it unscales).
        self.grad_norm = torch.nn.utils.get_total_norm([p.grad for p in self.parameters() if p.grad is not None])

    def on_train_batch_end(self, outputs, batch, batch_idx):
        row = {
            "epoch": self.current_epoch,
            "batch": self.batch,
            "reward": outputs["train/reward"].item(),
            "loss": outputs["loss"].item(),
            "grad_norm": self.grad_norm.item(),
            "seconds": round(time.time() - self.batch_start, 3),
        }
        self.batches.append(row)
        self.append_log("batches", row)
        self.batch += 1
        self.batches_run += 1
        if self.batches_run == self.args.stop_after_batches:
            self.stop.append("--stop-after-batches")
        if self.batch % 20 == 0:
            print(
                f"epoch {row['epoch']} batch {self.batch}: cost {-row['reward']:.3f}, loss {row['loss']:.3f}, "
                f"{(time.time() - self.epoch_start) / (self.batch - self.first_batch):.2f} s/batch",
                flush=True,
            )
        total = math.ceil((len(self.train_dataset) + self.row_offset) / self.train_batch_size)
        if self.batch == total:  # the epoch's end saves (and stops, if asked) after RL4CO's epoch end
            return
        every = self.args.save_every and self.batch % self.args.save_every == 0  # against a SIGKILL
        if self.stop or every:
            full = self.epoch_recipe if self.epoch_recipe is not None else dataset_recipe(self.train_dataset)
            self.save(self.current_epoch, self.batch, full)
        if self.stop:
            raise StopRun(f"stopped at epoch {self.current_epoch}, batch {self.batch}")

    def on_validation_epoch_start(self):
        self.val_sum, self.val_count = 0.0, 0

    def on_validation_batch_end(self, outputs, batch, batch_idx, dataloader_idx=0):
        self.val_sum += outputs["val/reward"].item() * len(batch)  # the batch's mean, weighted by its size
        self.val_count += len(batch)

    def on_train_epoch_end(self):
        epoch, device = self.current_epoch, get_lightning_device(self)
        kool = greedy_cost(
            self.policy,
            self.env,
            self.kool_locs,
            self.val_batch_size,
            device,
            self.trainer.precision_plugin.forward_context,
        )
        # RL4CO logs its t-test, it does not return it: record the candidate's values as they pass by.
        rollout = self.baseline.baseline
        old_policy, old_vals, old_mean, seen = rollout.policy, rollout.bl_vals, rollout.mean, []
        rollout.rollout = lambda *a, **k: seen.append(type(rollout).rollout(rollout, *a, **k)) or seen[-1]
        try:
            super().on_train_epoch_end()  # the baseline's epoch callback, then the next epoch's data
        finally:
            del rollout.rollout
        candidate = seen[0].cpu().numpy()
        t, p = ttest_rel(-candidate, -old_vals)  # costs, as RL4CO's epoch_callback
        train = [-b["reward"] for b in self.batches if b["epoch"] == epoch]
        row = {
            "epoch": epoch,
            "val_cost": -self.val_sum / self.val_count,
            "kool_val_cost": kool,
            "train_cost": sum(train) / len(train),
            "bl_candidate_cost": -float(candidate.mean()),
            "bl_baseline_cost": -float(old_mean),
            "bl_p_one_sided": float(p / 2 if t < 0 else 1 - p / 2),
            "bl_replaced": rollout.policy is not old_policy,
            "warmup_alpha": self.baseline.alpha,
            "seconds": round(time.time() - self.epoch_start, 1),
        }
        self.epochs_log.append(row)
        self.append_log("epochs", row)
        print(json.dumps(row), flush=True)
        self.epoch_recipe, self.row_offset = None, 0
        if epoch == self.trainer.max_epochs - 1:
            self.save(epoch + 1, 0, None)  # finished: RL4CO made no data for a next epoch
        else:
            self.new_epoch = True  # saved (and stopped, if asked) at the next batch's start

    def append_log(self, name, row):
        with open(self.log_files[name], "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()

    def save(self, epoch, batch, train_data):
        """state.pt: everything a resume at (epoch, batch) needs; train_data None: not made (the last epoch)."""
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        state = {
            "args": vars(self.args),
            "epoch": epoch,
            "batch": batch,
            "policy": self.policy.state_dict(),
            "policy_modes": module_modes(self.policy),
            "optimizer": self.trainer.optimizers[0].state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "baseline": baseline_state(self.baseline),
            "train_data": train_data,
            "val_data": dataset_recipe(self.val_dataset),
            "rng": rng_states(self.env),
            "batches": self.batches,
            "epochs": self.epochs_log,
        }
        save_atomic(state, os.path.join(self.args.out, STATE))


def write_logs(path: str, rows: list) -> None:
    write_atomic(path, lambda f: f.write("".join(json.dumps(r) + "\n" for r in rows)), mode="w")


def main(argv=None):
    args = parse_args(argv)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    torch.set_num_threads(1)
    torch.set_float32_matmul_precision("highest")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, STATE)
    resume = None
    if os.path.exists(path):
        try:  # weights_only=False: the state holds numpy's and Python's RNG states; it is the run's own file
            resume = torch.load(path, weights_only=False)
            saved = {name: resume["args"][name] for name in KEEP}
        except Exception as error:  # truncated, foreign or from another version of this driver: say which
            fail(
                f"{path}: cannot resume from it ({type(error).__name__}: {error}); start from scratch with another --out"
            )
    if resume is not None:
        for name in KEEP:
            if saved[name] != getattr(args, name):
                fail(
                    f"--{name.replace('_', '-')} {getattr(args, name)} differs from {saved[name]} of the "
                    f"run in {args.out}; rerun with it, or start from scratch with another --out"
                )
        if resume["epoch"] >= args.epochs:
            print(f"{args.out} has finished {resume['epoch']} epochs (to redo them: remove {args.out})")
            return
    log_files = {name: os.path.join(args.out, f"{name}.jsonl") for name in ("batches", "epochs")}
    for name, file in log_files.items():  # what the state holds, no more: a crash may have appended past it
        write_logs(file, resume[name] if resume else [])

    L.seed_everything(args.seed, verbose=False)
    env = TSPEnv(generator_params={"num_loc": args.num_loc})
    record_recipes(env)
    model = ResumableAttentionModel(
        env,
        baseline="rollout",
        # get_reinforce_baseline("rollout") reads these three names; others would be ignored silently.
        baseline_kwargs={"n_epochs": 1, "exp_beta": 0.8, "bl_alpha": 0.05},
        policy_kwargs={"num_encoder_layers": args.layers, "num_heads": args.heads, "embed_dim": args.embed_dim},
        batch_size=args.batch_size,
        train_data_size=args.train_size,
        val_data_size=args.val_size,
        optimizer="Adam",
        optimizer_kwargs={"lr": args.lr},
        lr_scheduler=None,
    )
    bl = model.baseline
    assert (bl.n_epochs, bl.warmup_baseline.beta, bl.baseline.bl_alpha) == (1, 0.8, 0.05), "baseline kwargs lost"
    kool_locs = kool_dataset(make_env(f"tsp{args.num_loc}"), "val", args.kool_size)["locs"]  # (K, n, 2)
    model.attach(args, kool_locs, resume, log_files)
    if resume is not None:
        model.policy.load_state_dict(resume["policy"])
        set_module_modes(model.policy, resume["policy_modes"])
        print(f"resuming {args.out} at epoch {resume['epoch']}, batch {resume['batch']}", flush=True)
    trainer = RL4COTrainer(
        max_epochs=args.epochs,
        accelerator=args.device,
        devices=1,
        precision=args.precision,
        gradient_clip_val=1.0,
        matmul_precision="highest",  # its default "medium" may run float32 matmuls in bf16
        logger=False,
        enable_checkpointing=False,  # state.pt instead
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=args.out,
    )
    if resume is not None:  # start Lightning's epoch loop at the saved epoch (a fresh loop counts from 0)
        for progress in (trainer.fit_loop.epoch_progress.current, trainer.fit_loop.epoch_progress.total):
            progress.ready = progress.started = progress.processed = progress.completed = resume["epoch"]
    try:
        trainer.fit(model)
    except StopRun as stop:
        print(f"{stop}: state saved in {path}; rerun the same command to continue", flush=True)


if __name__ == "__main__":
    main()
