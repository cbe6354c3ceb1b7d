"""Does the ratio's old policy equal the policy that sampled? Per trajectory, with lr 0.

    python -m benchmarks.ratio_check --script grpo.py --env tsp50
    python -m benchmarks.ratio_check --script ppo.py --env tsp50 --flags=--rl4co

Runs one batch of the script (lr 0, so the parameters never move) with `AttentionModel.decode`
and `.score` wrapped: each sampled trajectory's log-likelihood as the sampler computed it (step by
step, under the sampling pass's batch-norm statistics) is compared with the one every update pass
scores it with, which at lr 0 is the old log-likelihood of its ratio. Prints the mean and max of
|log pi_sampler(tau) - log pi_update(tau)|: float32 rounding when old log-likelihoods come from the
policy that sampled; under train-mode batch norm with full-batch sampling (--rl4co) it is the gap
between the sampling policy and the one the ratio is taken against.
"""

import argparse
import contextlib
import io
import os
import runpy
import signal
import sys
import tempfile

import torch

import common
from benchmarks.cli import ArgumentParser

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sampled_and_updated_log_likelihoods(script: str, run_dir: str, *flags: str) -> dict:
    """Run `script` in this process with `flags`; return {trajectory: (sampled, [updated, ...])},
    a trajectory being (instance coordinates as bytes, its actions)."""
    sampled, updated = {}, {}
    decode, score = common.AttentionModel.decode, common.AttentionModel.score

    def key(instance, actions, b, m):
        return instance["locs"][b].cpu().numpy().tobytes(), tuple(actions[b, m].tolist())

    def recording_decode(
        self, instance, cache, decode_type, num_traj=1, multistart=False, temperature=1.0, need_log_likelihood=True
    ):
        # The sampler's own step-by-step log-likelihood, even where the script did not ask for it:
        # computing it draws no random numbers, so the actions are the ones the script gets.
        out = decode(self, instance, cache, decode_type, num_traj, multistart, temperature, True)
        if decode_type == "sample" and self.training:
            for b in range(out.actions.shape[0]):
                for m in range(out.actions.shape[1]):
                    sampled[key(instance, out.actions, b, m)] = out.log_likelihood[b, m].item()
        return out

    def recording_score(self, instance, actions, multistart=False, temperature=1.0, cache=None):
        scored = score(self, instance, actions, multistart, temperature, cache)
        log_likelihood = scored.log_likelihood
        if torch.is_grad_enabled():  # an update pass
            for b in range(actions.shape[0]):
                for m in range(actions.shape[1]):
                    updated.setdefault(key(instance, actions, b, m), []).append(log_likelihood[b, m].item())
        return scored

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    argv = sys.argv
    common.AttentionModel.decode, common.AttentionModel.score = recording_decode, recording_score
    sys.argv = [script, "--run-dir", run_dir, "--lr", "0", *flags]
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            runpy.run_path(os.path.join(ROOT, script), run_name="__main__")
    finally:
        common.AttentionModel.decode, common.AttentionModel.score = decode, score
        sys.argv = argv
        for s, handler in handlers.items():
            signal.signal(s, handler)
    return {k: (sampled[k], v) for k, v in updated.items() if k in sampled}


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="grpo.py", choices=["grpo.py", "p3o.py", "ppo.py"])
    parser.add_argument("--env", default="tsp50")
    parser.add_argument("--flags", default="", help="more flags for the script, e.g. --flags=--rl4co")
    opts = parser.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    with tempfile.TemporaryDirectory() as run_dir:
        # One batch of the paper's config (6 layers, batch 256, 4 minibatches, K = 2; T = 2 in epoch 0).
        records = sampled_and_updated_log_likelihoods(
            opts.script,
            run_dir,
            "--env",
            opts.env,
            "--train-size",
            "256",
            "--epochs",
            "1",
            "--val-size",
            "16",
            "--test-size",
            "16",
            "--device",
            "cpu",
            *opts.flags.split(),
        )
    gaps = torch.tensor([abs(s - u) for s, updated in records.values() for u in updated])
    print(
        f"{opts.script} {opts.env} {opts.flags or '(defaults)'}: {len(records)} trajectories, "
        f"|log pi_sampler - log pi_update| mean {gaps.mean():.4g}, max {gaps.max():.4g}, "
        f"share > 0.01: {(gaps > 0.01).float().mean():.3f}"
    )


if __name__ == "__main__":
    main()
