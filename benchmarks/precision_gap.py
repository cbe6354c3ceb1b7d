"""How far apart are a low-precision sampler and a float32 scorer? Per trajectory, on a trained model.

    python -m benchmarks.precision_gap checkpoints/tsp20/best.pt --dtype bf16
    python -m benchmarks.precision_gap checkpoints/kool/tsp_50/epoch-99.pt --dtype bf16 --instances 512

Samples trajectories with the policy under autocast to `--dtype` (the step loop's own log-likelihoods,
as a sampler that also keeps its log-probs would), rescores the same actions in float32
(`AttentionModel.score`), both in eval mode on Kool's test instances, and prints the mean and max of
|log pi_dtype(tau) - log pi_fp32(tau)| and the share above 0.01: what a user who samples in one
precision and trains (takes ratios) in another would see.
"""

import argparse

import torch

import common
from benchmarks.checkpoints import load_policy
from benchmarks.cli import ArgumentParser
from common import bf16_emulation_note, kool_dataset, machine_info, make_env


def main():
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument(
        "--dtype",
        choices=["bf16", "fp16"],
        help="the sampler's precision; default: bf16 where the CPU has bf16 matrix units, else fp16 (not an "
        "emulated bf16, ~400x slower; naming bf16 there says so and runs)",
    )
    parser.add_argument("--instances", type=int, default=1024)
    parser.add_argument("--samples", type=int, default=4, help="trajectories per instance")
    parser.add_argument("--env", help="Kool's test set of this env; default: the checkpoint's (if it says one)")
    opts = parser.parse_args()
    try:
        policy = load_policy(opts.checkpoint)
        env = make_env(opts.env) if opts.env else policy.env
    except ValueError as error:
        parser.error(str(error))
    if env.num_loc is None:  # Kool et al.'s TSP model without its args.json
        parser.error(f"--env is needed: {opts.checkpoint} does not say the size it was trained on (e.g. --env tsp20)")
    if env.problem != policy.env.problem:
        parser.error(f"--env {env.name}: the checkpoint is a {policy.env.problem.upper()} policy")
    opts.dtype = opts.dtype or ("bf16" if common.bf16_matrix_units() else "fp16")
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[opts.dtype]
    if dtype == torch.bfloat16 and (note := bf16_emulation_note()):
        print(note)
    instance = kool_dataset(env, "test", opts.instances)
    torch.manual_seed(0)
    with torch.inference_mode():
        with torch.autocast("cpu", dtype=dtype):
            sampled = policy.sample(instance, opts.samples)  # (B, M) log-likelihoods in the step loop
        rescored = policy.score(instance, sampled.actions)  # float32
    gap = (sampled.log_likelihood - rescored.log_likelihood).abs()  # (B, M)
    print(
        f"{opts.checkpoint} ({policy.env.name}), {opts.dtype} sampler vs fp32 scorer, {gap.numel()} trajectories: "
        f"|delta log pi| mean {gap.mean():.3g}, max {gap.max():.3g}, share > 0.01: {(gap > 0.01).float().mean():.3f}; "
        f"mean log pi {rescored.log_likelihood.mean():.3f}; on {machine_info()['cpu']}, torch {torch.__version__}"
    )


if __name__ == "__main__":
    main()
