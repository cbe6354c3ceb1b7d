"""Beam search with the Attention Model, for TSP and CVRP, batched: `--mode beam` (and `aug_beam`, on
the 8 dihedral transforms) of benchmarks.solve and benchmarks.evaluate.

    from benchmarks.beam import beam_search
    out = beam_search(policy, instance, width=16)  # actions (B, K, T), log_likelihood (B, K), best first

Each step expands every beam by every feasible node, scores each candidate by its partial
log-likelihood (the sum of the log-probs of its actions) and keeps the `width` best per instance.
Beams that reach the same partial solution by different orders are not merged or pruned: two of the K
beams may be the same tour (the same set of visited nodes and last node) and then hold one slot too
many. The number of beams grows to `width` as the feasible candidates allow (the first step has only
the nodes), one host sync per step to count them. Finished CVRP beams idle at the depot with
log-prob 0 until all are done. Scores are summed in float64 and equal scores go to the lower index, so
width 1 is greedy exactly (greedy's argmax takes the first of equal logits).
"""

import torch

from common import AttentionModel, Decoded, State, check_instance, init_state, step_state


def pick_beams(state: State, parent: torch.Tensor) -> State:
    """The state of beams parent (B, K) (indices into the current M beams of each instance)."""

    def rows(t):
        index = parent.view(*parent.shape, *([1] * (t.dim() - 2))).expand(*parent.shape, *t.shape[2:])
        return t.gather(1, index)

    return State(state.step, *(rows(t) for t in state[1:]))


def top_k_lowest_index_first(scores: torch.Tensor, k: int) -> tuple:
    """(values, indices) (B, k) of the k largest scores per row, best first, equal scores in index order,
    as greedy's argmax takes the first of equal logits (saturated tanh logits tie exactly). topk alone
    orders ties as it likes; a full stable sort gives this order but costs ~40x topk at 16 x 1000
    candidates, so it runs only where a tie straddles the k-th place (which of the tied gets in)."""
    values, index = scores.topk(k, dim=-1)  # (B, k), ties in any order
    if bool(((scores >= values[:, -1:]).sum(-1) > k).any()):  # one host sync
        return tuple(part[:, :k] for part in scores.sort(dim=-1, descending=True, stable=True))
    index, order = index.sort(dim=-1)  # by index; the stable sort by value below keeps that among ties
    values, by_value = values.gather(-1, order).sort(dim=-1, descending=True, stable=True)
    return values, index.gather(-1, by_value)


@torch.inference_mode()
def beam_search(policy: AttentionModel, instance: dict, width: int) -> Decoded:
    """The `width` beams of highest log-likelihood per instance, best first: actions (B, K, T) and
    log_likelihood (B, K), K = width (fewer only where an instance has fewer distinct solutions)."""
    check_instance(policy.env, instance)
    env, cache = policy.env, policy.encode(instance)
    batch, nodes = instance["locs"].shape[:2]
    num_loc = nodes - (env.problem == "cvrp")
    state = init_state(env, instance, 1)  # one beam until the first step has spread it
    # float64: after ~100 steps a float32 sum (~ -300, ulp 3e-5) ties candidates whose log-probs differ
    # by 1e-5, and topk would then pick either; float64 keeps every float32 difference.
    score = torch.zeros(batch, 1, dtype=torch.float64, device=instance["locs"].device)  # (B, M)
    actions = torch.zeros(batch, 1, 0, dtype=torch.long, device=score.device)  # (B, M, t)
    max_steps = num_loc if env.problem == "tsp" else 2 * num_loc
    for t in range(max_steps):
        at_start = torch.full_like(state.done, t == 0)  # (B, M)
        logits = policy.logits(cache, state.first, state.last, state.used, at_start, state.feasible)  # (B, M, n)
        logp = logits.double().log_softmax(-1)  # (B, M, n) float64, as `policy.log_probs` but not rounded to float32
        candidates = (score[..., None] + logp).view(batch, -1)  # (B, M*n), infeasible: -inf
        # As many beams as every instance has feasible candidates for (infeasible ones are -inf).
        k = min(width, int(torch.isfinite(candidates).sum(-1).min()))
        score, index = top_k_lowest_index_first(candidates, k)  # (B, K) each, best first
        parent, action = index // nodes, index % nodes  # (B, K) each
        state = step_state(env, instance, pick_beams(state, parent), action)
        actions = torch.cat([actions.gather(1, parent[..., None].expand(-1, -1, t)), action[..., None]], dim=-1)
        if env.problem == "cvrp" and t >= num_loc and bool(state.done.all()):
            break
    return Decoded(actions, score.float())
