"""In-process tests of common.py: envs, generators, dynamics, costs, validity checks, the AM."""

import math

import numpy as np
import pytest
import torch

from common import (
    attention,
    textbook_attention,
    AttentionModel,
    check_tours,
    cvrp_capacity,
    evaluate,
    generate,
    gumbel_max_sample,
    init_state,
    kool_dataset,
    make_env,
    mean_over_decisions,
    resolve_device,
    save_atomic,
    step_state,
    tour_cost,
)


def small_policy(env, **kwargs):
    torch.manual_seed(0)
    return AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4, ff_hidden=64, **kwargs)


def batch(name, size=16, seed=0):
    env = make_env(name)
    return env, generate(env, size, "cpu", torch.Generator().manual_seed(seed))


# -- envs and generators -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, problem, num_loc, capacity",
    [
        ("tsp10", "tsp", 10, None),
        ("tsp200", "tsp", 200, None),
        ("cvrp10", "cvrp", 10, 20.0),
        ("cvrp20", "cvrp", 20, 30.0),
        ("cvrp50", "cvrp", 50, 40.0),
        ("cvrp100", "cvrp", 100, 50.0),
        ("cvrp200", "cvrp", 200, 80.0),
        ("CVRP15", "cvrp", 15, 30.0),
    ],
)
def test_make_env(name, problem, num_loc, capacity):
    env = make_env(name)
    assert (env.problem, env.num_loc, env.capacity) == (problem, num_loc, capacity)
    assert env.num_nodes == num_loc + (problem == "cvrp")


@pytest.mark.parametrize("name", ["tsp", "tsp1", "vrp50", "tsp-5", "tsp50x", "", "cvrp0"])
def test_make_env_rejects_bad_names(name):
    with pytest.raises(ValueError, match=r"expected tsp<N> or cvrp<N>"):
        make_env(name)


def test_capacity_rule_for_unlisted_sizes():
    assert cvrp_capacity(15) == 30.0  # tie between 10 and 20 goes to the larger size
    assert (
        cvrp_capacity(75) == 50.0
        and cvrp_capacity(60) == 40.0
        and cvrp_capacity(300) == 80.0
        and cvrp_capacity(500) == 100.0
    )


def test_generator_ranges_and_seeding():
    env, inst = batch("cvrp20", 512)
    locs, demand = inst["locs"], inst["demand"]
    assert locs.shape == (512, 21, 2) and demand.shape == (512, 21)
    assert 0 <= locs.min() and locs.max() <= 1
    assert (demand[:, 0] == 0).all()
    units = demand[:, 1:] * env.capacity
    assert torch.allclose(units, units.round()) and units.min() == 1 and units.max() == 9
    _, again = batch("cvrp20", 512)
    assert torch.equal(again["locs"], locs)
    _, other = batch("cvrp20", 512, seed=1)
    assert not torch.equal(other["locs"], locs)


def test_kool_datasets_match_numpy_legacy_draws():
    env = make_env("tsp20")
    test = kool_dataset(env, "test", 5)
    assert test["locs"].shape == (5, 20, 2)
    assert test["locs"][0, 0, 0].item() == pytest.approx(0.1915194503788923)  # np.random.seed(1234); rand()
    np.random.seed(4321)
    expected = np.random.uniform(size=(10_000, 20, 2))[:7]
    assert torch.equal(kool_dataset(env, "val", 7)["locs"], torch.tensor(expected, dtype=torch.float32))

    env = make_env("cvrp50")
    np.random.seed(1234)
    depot = np.random.uniform(size=(10_000, 2))
    customers = np.random.uniform(size=(10_000, 50, 2))
    demand = np.random.randint(1, 10, size=(10_000, 50))
    got = kool_dataset(env, "test", 3)
    assert torch.equal(got["locs"][:, 0], torch.tensor(depot[:3], dtype=torch.float32))
    assert torch.equal(got["locs"][:, 1:], torch.tensor(customers[:3], dtype=torch.float32))
    assert torch.allclose(got["demand"][:, 1:] * 40.0, torch.tensor(demand[:3], dtype=torch.float32))
    # The first K are a prefix of the full set.
    assert torch.equal(kool_dataset(env, "test", 10)["locs"][:3], got["locs"])
    with pytest.raises(ValueError, match="1..10000"):
        kool_dataset(env, "test", 10_001)


# -- dynamics, costs, validity -------------------------------------------------------------------


def random_rollout(env, inst, num_traj=3, seed=0):
    """Uniformly random feasible actions, with the dynamics alone (no model)."""
    gen = torch.Generator().manual_seed(seed)
    state, actions = init_state(env, inst, num_traj), []
    max_steps = env.num_loc if env.problem == "tsp" else 2 * env.num_loc
    for _ in range(max_steps):
        assert state.feasible.any(-1).all(), "every state must leave some node to choose"
        if env.problem == "cvrp":
            depot_twice = (state.last == 0) & state.feasible[..., 0] & state.feasible[..., 1:].any(-1)
            assert not depot_twice.any()
        scores = torch.rand(state.feasible.shape, generator=gen).masked_fill(~state.feasible, -1)
        action = scores.argmax(-1)
        state = step_state(env, inst, state, action)
        actions.append(action)
        if state.done.all():
            break
    return torch.stack(actions, -1), state


@pytest.mark.parametrize("name", ["tsp10", "tsp20", "cvrp10", "cvrp20"])
def test_random_feasible_rollouts_are_valid(name):
    env, inst = batch(name, 64)
    actions, state = random_rollout(env, inst)
    assert state.done.all()
    check_tours(env, inst, actions)  # raises if a node is missed or repeated, or capacity is exceeded
    if env.problem == "cvrp":
        padded = torch.nn.functional.pad(actions, (0, 5))  # idle at the depot
        check_tours(env, inst, padded)
        assert torch.allclose(tour_cost(env, inst, padded), tour_cost(env, inst, actions))
        # The capacity constraint is active: routes are split.
        assert ((actions == 0).sum(-1) >= 1).all()


def test_tsp_cost_on_a_square():
    env = make_env("tsp4")
    inst = {"locs": torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])}
    actions = torch.tensor([[[0, 1, 2, 3], [0, 2, 1, 3], [2, 3, 0, 1]]])
    assert torch.allclose(tour_cost(env, inst, actions), torch.tensor([[4.0, 2 + 2 * math.sqrt(2), 4.0]]))


def test_cvrp_cost_counts_every_depot_return():
    env = make_env("cvrp2")  # capacity 20
    inst = {
        "locs": torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]]),
        "demand": torch.tensor([[0.0, 9.0, 9.0]]) / env.capacity,
    }
    actions = torch.tensor([[[1, 0, 2, 0], [1, 2, 0, 0], [2, 1, 0, 0]]])
    assert torch.allclose(tour_cost(env, inst, actions), torch.tensor([[4.0, 2 + math.sqrt(2), 2 + math.sqrt(2)]]))
    check_tours(env, inst, actions)


def test_check_tours_rejects_broken_solutions():
    env, inst = batch("tsp5", 2)
    good = torch.tensor([[0, 1, 2, 3, 4], [4, 3, 2, 1, 0]])
    check_tours(env, inst, good)
    with pytest.raises(ValueError, match=r"visited more than once \[1\]"):
        check_tours(env, inst, torch.tensor([[0, 1, 2, 3, 4], [1, 1, 2, 3, 4]]))
    with pytest.raises(ValueError, match="0..4"):
        check_tours(env, inst, torch.tensor([[0, 1, 2, 3, 5], [0, 1, 2, 3, 4]]))

    env = make_env("cvrp3")  # capacity 20
    inst = {"locs": torch.rand(1, 4, 2), "demand": torch.tensor([[0.0, 9.0, 9.0, 5.0]]) / env.capacity}
    check_tours(env, inst, torch.tensor([[1, 2, 0, 3]]))
    with pytest.raises(ValueError, match=r"missed \[3\]"):
        check_tours(env, inst, torch.tensor([[1, 2, 0, 0]]))
    with pytest.raises(ValueError, match=r"a route delivers 1.15 times the capacity: more than 1$"):
        check_tours(env, inst, torch.tensor([[1, 2, 3, 0]]))
    # A file's instance, demands divided by its own capacity 100: the policy's env (capacity 20) is not its
    # capacity, so the overload is told as a fraction, not as 22 "units" of another vehicle.
    inst = {"locs": torch.rand(1, 3, 2), "demand": torch.tensor([[0.0, 60.0, 50.0]]) / 100}
    with pytest.raises(ValueError, match=r"a route delivers 1.1 times the capacity: more than 1$"):
        check_tours(env, inst, torch.tensor([[1, 2, 0]]))


def test_capacity_mask_and_refill():
    env = make_env("cvrp3")  # capacity 20
    inst = {"locs": torch.rand(1, 4, 2), "demand": torch.tensor([[0.0, 9.0, 9.0, 5.0]]) / env.capacity}
    state = init_state(env, inst, 1)
    assert state.feasible.tolist() == [[[False, True, True, True]]]  # no depot at the start
    state = step_state(env, inst, step_state(env, inst, state, torch.tensor([[1]])), torch.tensor([[2]]))
    assert state.feasible.tolist() == [[[True, False, False, False]]]  # 18 used: customer 3 (5) does not fit
    state = step_state(env, inst, state, torch.tensor([[0]]))
    assert state.used.item() == 0 and state.feasible.tolist() == [[[False, False, False, True]]]
    state = step_state(env, inst, state, torch.tensor([[3]]))
    assert not state.done.any() and state.feasible.tolist() == [[[True, False, False, False]]]
    state = step_state(env, inst, state, torch.tensor([[0]]))
    assert state.done.all() and state.feasible.tolist() == [[[True, False, False, False]]]


# -- the Attention Model ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
@pytest.mark.parametrize("num_traj, multistart, temperature", [(1, False, 1.0), (4, False, 2.0), (5, True, 1.0)])
@pytest.mark.parametrize("normalization", ["batch", "instance"])
def test_scored_log_likelihood_equals_sampled(name, num_traj, multistart, temperature, normalization):
    env, inst = batch(name, 8)
    policy = small_policy(env, normalization=normalization)
    torch.manual_seed(1)
    cache = policy.encode(inst)
    with torch.no_grad():
        out = policy.decode(inst, cache.detach(), "sample", num_traj, multistart, temperature)
    check_tours(env, inst, out.actions)
    log_likelihood, entropy = policy.score(inst, out.actions, multistart, temperature, cache=cache)[1:3]
    assert log_likelihood.shape == (8, num_traj) and log_likelihood.requires_grad
    assert torch.allclose(log_likelihood, out.log_likelihood, atol=1e-4)
    assert torch.allclose(entropy, out.entropy, atol=1e-4)
    assert torch.equal(policy.score(inst, out.actions, multistart, temperature, cache=cache).decisions, out.decisions)
    assert (out.log_likelihood < 0).all() and (entropy >= -1e-6).all()
    # without a cache, score runs the encoder itself
    again = policy.score(inst, out.actions, multistart=multistart, temperature=temperature)
    assert torch.allclose(again.log_likelihood, out.log_likelihood, atol=1e-4)


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
@pytest.mark.parametrize("graph_context", [True, False])
def test_decoding_step_matches_the_textbook_attention_model(name, graph_context):
    env, inst = batch(name, 6)
    policy = small_policy(env, graph_context=graph_context).eval()
    with torch.no_grad():
        # A sampled trajectory's states supply realistic (first, last, used, mask) queries.
        actions = policy.sample(inst, num_traj=3, need_log_likelihood=False).actions  # (B, 3, T)
        state = init_state(env, inst, 3)
        for t in range(actions.shape[-1] - 1):
            at_start = torch.full_like(state.done, t == 0)  # (B, 3)
            expected = policy.textbook_log_probs(
                policy.encoder(inst), state.first, state.last, state.used, at_start, state.feasible
            )
            got = policy.log_probs(policy.encode(inst), state.first, state.last, state.used, at_start, state.feasible)
            assert torch.equal(got.isinf(), expected.isinf())
            finite = expected.isfinite()
            assert torch.allclose(got[finite], expected[finite], atol=1e-5), t
            state = step_state(env, inst, state, actions[..., t])


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
@pytest.mark.parametrize(
    "decode_type, num_traj, multistart, temperature",
    [("greedy", 1, False, 1.0), ("greedy", 4, True, 1.0), ("sample", 4, False, 1.0), ("sample", 3, True, 2.0)],
)
def test_decoding_without_log_likelihood_takes_the_same_actions(name, decode_type, num_traj, multistart, temperature):
    env, inst = batch(name, 8)
    policy = small_policy(env)
    with torch.no_grad():
        torch.manual_seed(3)
        full = policy.decode(inst, policy.encode(inst), decode_type, num_traj, multistart, temperature)
        torch.manual_seed(3)
        lean = policy.decode(
            inst, policy.encode(inst), decode_type, num_traj, multistart, temperature, need_log_likelihood=False
        )
    assert torch.equal(lean.actions, full.actions)
    assert lean.log_likelihood is None and lean.entropy is None
    assert full.log_likelihood.shape == (8, num_traj)


def test_finished_cvrp_trajectories_idle_at_the_depot_with_log_prob_zero():
    env, inst = batch("cvrp10", 16)
    policy = small_policy(env)
    with torch.no_grad():
        out = policy.sample(inst, num_traj=4)
    actions = torch.nn.functional.pad(out.actions, (0, 3))  # three extra idle steps
    log_likelihood, entropy = policy.score(inst, actions, cache=policy.encode(inst))[1:3]
    assert torch.allclose(log_likelihood, out.log_likelihood, atol=1e-4)
    assert (entropy[..., -3:] == 0).all()


@pytest.mark.parametrize("name, offset", [("tsp10", 0), ("cvrp10", 1)])
def test_multistart_starts_at_distinct_forced_nodes(name, offset):
    env, inst = batch(name, 4)
    policy = small_policy(env)
    with torch.no_grad():
        out = policy.greedy(inst, num_traj=env.num_loc, multistart=True)
    assert out.actions.shape[1] == env.num_loc
    assert torch.equal(out.actions[:, :, 0], torch.arange(env.num_loc).expand(4, -1) + offset)
    check_tours(env, inst, out.actions)
    with pytest.raises(ValueError, match="start nodes"):
        policy.greedy(inst, num_traj=env.num_loc + 1, multistart=True)


def test_greedy_is_argmax_and_deterministic():
    env, inst = batch("tsp10", 8)
    policy = small_policy(env).eval()
    with torch.no_grad():
        one, two = policy.greedy(inst), policy.greedy(inst)
        cold = policy.sample(inst, num_traj=3, temperature=1e-4)
    assert torch.equal(one.actions, two.actions)
    # Sampling at a temperature near 0 is the argmax at every step.
    assert torch.equal(cold.actions, one.actions.expand_as(cold.actions))


def test_evaluate_is_deterministic_restores_mode_and_checks_tours():
    env = make_env("cvrp10")
    data = kool_dataset(env, "val", 50)
    policy = small_policy(env).train()
    first = evaluate(policy, data, batch_size=16)
    assert policy.training
    policy.eval()
    assert torch.equal(evaluate(policy, data, batch_size=50), first)
    assert not policy.training
    assert first.shape == (50,) and (first > 0).all()
    single = evaluate(policy, data, batch_size=50)  # one batch: still a normal tensor, usable in place
    assert not single.is_inference() and not first.is_inference()
    single += 1.0
    best_of_starts = evaluate(policy, data, batch_size=16, num_starts=4)
    with torch.no_grad():
        starts = policy.greedy(data, num_traj=4, multistart=True).actions  # (50, 4, T)
    assert torch.allclose(best_of_starts, tour_cost(env, data, starts).min(1).values)


def test_evaluate_refuses_an_invalid_policy_output():
    env = make_env("tsp10")
    policy = small_policy(env)

    class Broken(torch.nn.Module):  # a policy that repeats node 0
        env = policy.env

        def greedy(self, inst, *args, **kwargs):
            out = policy.greedy(inst)
            return out._replace(actions=torch.zeros_like(out.actions))

    broken = Broken()
    broken.dummy = torch.nn.Parameter(torch.zeros(1))
    with pytest.raises(ValueError, match="invalid solution"):
        evaluate(broken, kool_dataset(env, "val", 4))


def test_resolve_device_and_atomic_save(tmp_path):
    assert resolve_device("cpu", "auto") == (torch.device("cpu"), None)
    with pytest.raises(ValueError, match="needs CUDA"):
        resolve_device("cpu", "fp16")
    assert resolve_device("cpu", "bf16") == (torch.device("cpu"), torch.bfloat16)  # a CPU option of its own
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu", "auto")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda", "auto")
    path = str(tmp_path / "x.pt")
    save_atomic({"a": 1}, path)
    save_atomic({"a": 2}, path)
    assert torch.load(path)["a"] == 2 and not (tmp_path / "x.pt.tmp").exists()


def test_a_cuda_index_beyond_the_visible_devices_is_refused(monkeypatch):
    # A run saved with --device cuda:1 resumed where one GPU is visible: one line, not a CUDA error later.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("cuda:0", "auto") == (torch.device("cuda", 0), torch.float16)
    with pytest.raises(
        ValueError, match=r"--device cuda:1: 1 CUDA device\(s\) are visible here: expected cuda:0..cuda:0"
    ):
        resolve_device("cuda:1", "auto")


def test_attention_equals_its_textbook_form_with_and_without_a_mask():
    torch.manual_seed(0)
    q, k, v = torch.randn(2, 8, 5, 16), torch.randn(2, 8, 7, 16), torch.randn(2, 8, 7, 16)  # (B, H, m or n, d)
    mask = torch.where(torch.rand(2, 1, 5, 7) < 0.3, float("-inf"), 0.0)
    mask[..., 0] = 0.0  # every query sees at least one key
    for kwargs in ({}, {"attn_mask": mask, "scale": 1.0}):
        fused = attention(q, k, v, **kwargs)  # float32: SDPA's fused kernel
        assert torch.allclose(fused, textbook_attention(q, k, v, **kwargs), atol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # bf16 on a CPU: the two matmuls
            low = attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), **kwargs)
        assert low.dtype == torch.bfloat16 and torch.allclose(low.float(), fused, atol=0.05)


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_mixed_precision_decoding_and_scoring(name):
    # bf16 autocast on the CPU takes the same casts as fp16 on a GPU: the encoder and glimpse run
    # in low precision, the logits and log-probs stay float32.
    env, inst = batch(name, 8)
    policy = small_policy(env)
    # Three blocks, as in the scripts: one block would reuse the no_grad pass's cached bf16 weights in
    # `score` on torch 2.3-2.9, and they would get no gradient.
    with torch.autocast("cpu", dtype=torch.bfloat16):
        cache = policy.encode(inst)
        assert cache.nodes.dtype == torch.bfloat16 and cache.logit_key.dtype == torch.float32
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = policy.decode(inst, cache.detach(), "sample", 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        log_likelihood, entropy = policy.score(inst, out.actions, cache=cache)[1:3]
    check_tours(env, inst, out.actions)
    assert log_likelihood.dtype == torch.float32 and log_likelihood.requires_grad
    assert torch.allclose(log_likelihood, out.log_likelihood, atol=0.05 * env.num_loc)
    log_likelihood.sum().backward()
    assert all(p.grad is not None and p.grad.isfinite().all() for p in policy.parameters() if p.requires_grad)
    fp32 = evaluate(policy, inst, 8)
    bf16 = evaluate(policy, inst, 8, amp_dtype=torch.bfloat16)
    assert bf16.dtype == torch.float32 and (bf16 - fp32).abs().max() < 0.5 * fp32.max()


def test_gumbel_max_never_picks_an_infeasible_node_even_with_zero_noise():
    logits = torch.tensor([[0.0, 1.0, float("-inf"), 2.0]])
    feasible = torch.tensor([[True, True, False, True]])
    zero_on_masked = torch.tensor([[1.0, 1.0, 0.0, 1.0]])  # E = 0 exactly on the infeasible node
    assert (logits - zero_on_masked.log()).argmax(-1).item() == 2  # the unmasked formula picks it (NaN)
    assert gumbel_max_sample(logits, feasible, zero_on_masked).item() == 3  # the mask applied after the noise
    # and it samples softmax(logits)
    torch.manual_seed(0)
    draws = gumbel_max_sample(logits.expand(40_000, -1), feasible.expand(40_000, -1))
    share = torch.bincount(draws, minlength=4).float() / draws.numel()
    assert torch.allclose(share, logits.softmax(-1)[0], atol=0.01)


def test_entropy_is_averaged_over_real_decisions_only():
    assert mean_over_decisions(torch.tensor([[[1.0, 2.0, 0.0]]]), torch.tensor([[[True, True, False]]])) == 1.5
    env, inst = batch("tsp5", 3)
    policy = small_policy(env)
    with torch.no_grad():
        free = policy.sample(inst, num_traj=2)  # steps with 5, 4, 3, 2 and 1 nodes left
        forced = policy.sample(inst, num_traj=5, multistart=True)  # the start is forced
    assert (free.decisions.sum(-1) == 4).all() and not free.decisions[..., -1].any()
    assert (forced.decisions.sum(-1) == 3).all() and not forced.decisions[..., 0].any()
    # CVRP: a finished trajectory idling at the depot makes no decision
    env, inst = batch("cvrp10", 8)
    policy = small_policy(env)
    with torch.no_grad():
        out = policy.sample(inst, num_traj=2)
    idle = torch.nn.functional.pad(out.actions, (0, 3))  # three extra depot steps
    scored = policy.score(inst, idle, cache=policy.encode(inst))
    assert not scored.decisions[..., -3:].any()
    assert torch.equal(scored.decisions[..., :-3], out.decisions)
    assert mean_over_decisions(scored.entropy, scored.decisions) > scored.entropy.mean()


def test_kool_dataset_leaves_numpys_global_random_state_alone():
    np.random.seed(7)
    expected = np.random.uniform(size=3)
    np.random.seed(7)
    kool_dataset(make_env("tsp10"), "test", 5)
    assert np.array_equal(np.random.uniform(size=3), expected)


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_evaluate_with_augmentation_is_the_best_of_the_8_transforms(name):
    from common import dihedral8

    env, inst = batch(name, 12)
    policy = small_policy(env)
    augmented = evaluate(policy, inst, batch_size=5, augment=True)  # batches of 5 -> 40 transformed instances
    per_transform = evaluate(policy, dihedral8(inst), batch_size=40).view(8, 12)
    assert torch.allclose(augmented, per_transform.min(0).values)
