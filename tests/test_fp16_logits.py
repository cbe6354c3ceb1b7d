"""--rl4co-fp16-logits: the pointer logits rounded as RL4CO's fp16 run computes them, and the
saturation diagnostics (common.rl4co_fp16_logits, common.LogitStats)."""

import math

import pytest
import torch

from common import AttentionModel, LogitStats, check_tours, generate, init_state, make_env, rl4co_fp16_logits

from tests.helpers import TINY, exit_in_process, read_run, run_in_process


def small_policy(env, **kwargs):
    torch.manual_seed(0)
    return AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4, ff_hidden=64, **kwargs)


def fp16_ulp(x: torch.Tensor) -> torch.Tensor:
    """The spacing of fp16 values at |x| (x finite)."""
    return (torch.nextafter(x.abs().half(), torch.tensor(math.inf, dtype=torch.half)) - x.abs().half()).float()


def test_the_emulation_equals_the_fp16_op_sequence_and_its_derivatives():
    torch.manual_seed(0)
    dim = 128
    # pre-clip logits from -8 to 8 (products up to ~90): the range where fp16 tanh saturates
    product = (torch.randn(64, 3, 50) * 30.0).requires_grad_()
    emulated = rl4co_fp16_logits(product, dim, 10.0)
    # RL4CO's own order of fp16 ops, written out on fp16 tensors: bmm output, / sqrt(D), tanh, x10
    pre_clip = product.detach().half() / math.sqrt(dim)
    tanh = torch.tanh(pre_clip)
    by_hand = tanh * 10.0
    assert by_hand.dtype == torch.half
    assert torch.equal(emulated, by_hand.float())  # each op computed in float32 and rounded, as the CPU's fp16 ops
    # backward: the derivative of fp16 tanh at its rounded output, 0 where it rounded to +-1; no fp16 underflow
    upstream = torch.rand_like(emulated) * 1e-6  # small enough that an fp16 cast's backward would flush most of it
    emulated.backward(upstream)
    expected = upstream * 10.0 * (1 - tanh.float() ** 2) / math.sqrt(dim)
    assert torch.allclose(product.grad, expected, rtol=1e-5, atol=0)
    assert (product.grad[tanh.abs() == 1] == 0).all() and (product.grad[tanh.abs() < 1] != 0).all()
    # fp16 resolves tanh to 2^-11 near 1: from pre-clip ~4.51 on the logit is exactly 10
    pre = torch.tensor([3.75, 4.0, 4.5, 4.51, 4.75, 6.0])
    logits = rl4co_fp16_logits(pre * math.sqrt(dim), dim, 10.0)
    assert (logits[:3] < 10).all() and logits[3:].tolist() == [10.0, 10.0, 10.0]
    # float32 tells them apart
    assert (10 * torch.tanh(pre)).unique().numel() == 6


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: compares with CUDA's fp16 autocast itself")
def test_the_emulation_equals_cuda_fp16_autocast():
    torch.manual_seed(0)
    glimpse, key = torch.randn(32, 1, 128).cuda() * 3, torch.randn(32, 50, 128).cuda() * 3
    with torch.autocast("cuda", dtype=torch.float16):  # RL4CO's PointerAttention and process_logits
        logits = torch.bmm(glimpse, key.transpose(-2, -1)) / math.sqrt(128)
        logits = torch.tanh(logits) * 10.0
        reference = torch.log_softmax(logits, -1)
    assert logits.dtype == torch.half and reference.dtype == torch.float32
    product = torch.bmm(glimpse.half().float(), key.half().float().transpose(-2, -1))
    emulated = rl4co_fp16_logits(product, 128, 10.0)
    assert ((emulated - logits.float()).abs() <= fp16_ulp(logits.float())).all()


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_the_policy_rounds_its_logits_and_scores_what_it_samples(name):
    env = make_env(name)
    instance = generate(env, 8, "cpu", torch.Generator().manual_seed(0))
    plain, rounded = small_policy(env), small_policy(env, fp16_logits=True)
    state = init_state(env, instance, 1)
    at_start = torch.ones_like(state.done)
    args = (state.first, state.last, state.used, at_start, state.feasible)
    with torch.no_grad():
        exact = plain.logits(plain.encode(instance), *args)
        emulated = rounded.logits(rounded.encode(instance), *args)
    feasible = state.feasible
    assert torch.equal(emulated[feasible].half().float(), emulated[feasible])  # on the fp16 grid
    assert not torch.equal(emulated[feasible], exact[feasible])
    # three roundings of a value below 10: within 2 ulps of the float32 logit
    assert ((emulated - exact)[feasible].abs() <= 2 * fp16_ulp(exact[feasible]) + 1e-6).all()
    assert torch.isinf(emulated[~feasible]).all()
    # sampling and scoring go through the same rounding: the log-likelihoods agree
    torch.manual_seed(1)
    cache = rounded.encode(instance)
    with torch.no_grad():
        out = rounded.sample(instance, num_traj=4, cache=cache.detach())
    check_tours(env, instance, out.actions)
    scored = rounded.score(instance, out.actions, cache=cache)
    assert torch.allclose(scored.log_likelihood, out.log_likelihood, atol=1e-4)


def test_logit_stats_count_the_top_value_of_the_training_pass():
    stats = LogitStats()
    feasible = torch.tensor([[[True, True, True, False], [True, True, False, False]]])  # (1, 2, 4)
    logits = torch.tensor([[[10.0, 9.999, 3.0, 10.0], [10.0, -2.0, 10.0, 0.0]]])  # 9.999 rounds to 10 in fp16
    raw = torch.tensor([[[math.inf, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]]])
    stats.record(raw, logits, feasible, 10.0)
    # a step with one feasible node (forced, or a finished CVRP trajectory at the depot) is not counted
    one = torch.tensor([[[True, False, False, False]]])
    stats.record(torch.ones(1, 1, 4), torch.full((1, 1, 4), 10.0), one, 10.0)
    stats.record(raw, logits, feasible, 10.0)

    class Writer:
        values = {}

        def add_scalar(self, key, value, step):
            self.values[key] = value

    writer = Writer()
    stats.log(writer, 0)
    # per record: 3 feasible logits at +10 of 5 feasible; 1 of 2 steps has two at the top; 1 non-finite
    assert writer.values == {
        "diagnostics/saturated_positive": 3 / 5,
        "diagnostics/saturated_ties": 1 / 2,
        "diagnostics/nonfinite_logits": 2,
    }
    assert stats.counts is None  # reset for the next batch


def test_the_flag_is_refused_with_bf16_and_logs_the_diagnostics(tmp_path):
    code, err = exit_in_process(
        "reinforce.py", "--run-dir", str(tmp_path), "--env", "tsp10", "--rl4co-fp16-logits", "--dtype", "bf16", *TINY
    )
    assert code == 2 and "--rl4co-fp16-logits" in err and "bf16" in err and "Traceback" not in err
    _, run = run_in_process("grpo.py", tmp_path, "--env", "tsp10", "--rl4co-fp16-logits", *TINY)
    result, logged, _, _ = read_run(run)
    assert result["args"]["rl4co_fp16_logits"] is True
    batches = len(logged["charts/cost"])
    for key in ("diagnostics/saturated_positive", "diagnostics/saturated_ties", "diagnostics/nonfinite_logits"):
        assert len(logged[key]) == batches  # one value per batch
    assert all(0 <= value <= 1 for _, value in logged["diagnostics/saturated_positive"])
    assert all(value == 0 for _, value in logged["diagnostics/nonfinite_logits"])
