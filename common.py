"""Shared core of the five training scripts: TSP/CVRP environments and the Attention Model policy.

Reading guide, the sections in order:
  1. Environments, generators, fixed datasets: `make_env`, `generate`, Kool et al.'s sets (`kool_dataset`);
  2. Dynamics, cost, validity: `State`, `init_state`, `step_state` (feasibility mask), `tour_cost`, `check_tours`;
  3. The Attention Model (Kool, van Hoof & Welling, ICLR 2019): the encoder, the textbook decoding step beside
     the fast one (a test compares them), and the policy API of the five scripts: `sample`, `greedy`, `score`;
  4. Greedy evaluation: `evaluate`;
  5. Run machinery shared by the five scripts: arguments, resume, torchrun, progress, logging, checkpoints.
Losses, advantages, baselines and critics live in the scripts; what only the tools use lives in benchmarks/.

Conventions. An instance batch is a dict of tensors: TSP {"locs": (B, n, 2)}; CVRP {"locs": (B, n + 1, 2),
"demand": (B, n + 1)} with node 0 the depot (demand 0) and demands divided by the vehicle capacity. A decoding
batch holds M trajectories per instance (a GRPO group, POMO's starts); every per-trajectory tensor is (B, M, ...),
and all M trajectories of an instance query one copy of its cached keys. `feasible` is True where a node may be
chosen. Cost is the tour length (lower is better); the scripts define reward = -cost where they need one.
"""

import fcntl
import hashlib
import json
import math
import os
import platform
import random
import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import NamedTuple, Optional

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

# == 1. Environments, generators, fixed datasets ===================================================
# Vehicle capacity per number of customers: Kool et al. (10-100); 200 -> 80, 500 -> 100 (BQ-NCO, LEHD) follow
# the later literature. Any other size takes the capacity of the nearest listed size (ties: the larger).
CVRP_CAPACITY = {10: 20.0, 20: 30.0, 50: 40.0, 100: 50.0, 200: 80.0, 500: 100.0}


def cvrp_capacity(num_loc: int) -> float:
    nearest = min(CVRP_CAPACITY, key=lambda size: (abs(size - num_loc), -size))
    return CVRP_CAPACITY[nearest]


@dataclass(frozen=True)
class Env:
    name: str  # "tsp50", "cvrp100"
    problem: str  # "tsp" or "cvrp"
    num_loc: Optional[int]  # TSP: cities; CVRP: customers (the depot on top); None: a loaded TSP policy's unknown size
    capacity: Optional[float] = None  # CVRP only

    @property
    def num_nodes(self) -> int:
        return self.num_loc + (self.problem == "cvrp")


def make_env(name: str) -> Env:
    """`tsp<N>` or `cvrp<N>` with N >= 2 (N customers for CVRP); ValueError on anything else."""
    match = re.fullmatch(r"(tsp|cvrp)(\d+)", str(name).strip().lower())
    if match is None or int(match.group(2)) < 2:
        raise ValueError(
            f"unknown env {name!r}: expected tsp<N> or cvrp<N> with an integer N >= 2 "
            "(for example tsp20, tsp50, tsp100, cvrp50, cvrp100)"
        )
    problem, num_loc = match.group(1), int(match.group(2))
    return Env(f"{problem}{num_loc}", problem, num_loc, cvrp_capacity(num_loc) if problem == "cvrp" else None)


def generate(env: Env, batch_size: int, device, generator: torch.Generator) -> dict:
    """Fresh uniform training instances, drawn on `device` from `generator` (same device)."""

    def rand(*shape):
        return torch.rand(shape, device=device, generator=generator)

    if env.problem == "tsp":
        return {"locs": rand(batch_size, env.num_loc, 2)}
    depot, customers = rand(batch_size, 1, 2), rand(batch_size, env.num_loc, 2)
    demand = torch.randint(1, 10, (batch_size, env.num_loc), device=device, generator=generator)
    return _cvrp_instance(depot, customers, demand.float(), env.capacity)


def _cvrp_instance(depot, customers, demand, capacity) -> dict:
    locs = torch.cat([depot, customers], dim=1)  # (B, n + 1, 2), node 0 = depot
    demand = F.pad(demand / capacity, (1, 0))  # (B, n + 1), the depot's demand is 0
    return {"locs": locs, "demand": demand}


def kool_dataset(env: Env, split: str, size: int = 10_000) -> dict:
    """The first `size` instances of Kool et al.'s fixed 10K sets ("val": seed 4321, "test": 1234), on the CPU in
    float32: their generate_data.py's legacy numpy draws in the same order, so test costs compare with published."""
    seeds = {"val": 4321, "test": 1234}
    if split not in seeds:
        raise ValueError(f"unknown split {split!r}: expected one of {sorted(seeds)}")
    if not 1 <= size <= 10_000:
        raise ValueError(f"dataset size {size} is out of range: expected 1..10000 (the first K of 10K)")
    # A local RandomState draws what np.random.seed(s) + np.random.* would (the legacy Mersenne Twister), without
    # touching numpy's global state.
    rng = np.random.RandomState(seeds[split])
    # The draws must cover the full 10K (numpy fills arrays in order), then we take the first K.
    if env.problem == "tsp":
        locs = rng.uniform(size=(10_000, env.num_loc, 2))
        return {"locs": torch.tensor(locs[:size], dtype=torch.float32)}
    depot = rng.uniform(size=(10_000, 2))
    customers = rng.uniform(size=(10_000, env.num_loc, 2))
    demand = rng.randint(1, 10, size=(10_000, env.num_loc))
    as_tensor = lambda a: torch.tensor(a[:size], dtype=torch.float32)  # noqa: E731
    return _cvrp_instance(as_tensor(depot)[:, None], as_tensor(customers), as_tensor(demand), env.capacity)


def merge_minibatches(parts: list, index: list, batch_size: int) -> torch.Tensor:
    """Per-minibatch actions (b_j, M, T_j) put back at rows index[j] of one (B, M, max T) tensor, shorter ones padded
    with node 0: the CVRP depot, where a finished route idles (log-prob 0, no cost); TSP ones all have n steps."""
    steps = max(part.shape[-1] for part in parts)
    merged = parts[0].new_zeros(batch_size, parts[0].shape[1], steps)  # (B, M, T)
    for part, rows in zip(parts, index):
        merged[rows, :, : part.shape[-1]] = part
    return merged


def index_instances(instance: dict, index) -> dict:
    """Rows `index` (a slice or index tensor) of every tensor of an instance batch."""
    return {key: value[index] for key, value in instance.items()}


def instances_to(instance: dict, device) -> dict:
    return {key: value.to(device) for key, value in instance.items()}


def check_instance(env: Env, instance: dict, values: bool = True) -> None:
    """ValueError unless `instance` is a batch of `env.problem` instances of any size (Conventions): a TSP policy gets
    no demands, a CVRP one float32 or float64 demands; coordinates are 2-D. With `values`, one host sync more: finite
    coordinates, demands in [0, 1] (`sample` and `greedy` check them; `encode`, several times a batch, does not)."""
    locs = instance.get("locs")
    if locs is None or locs.dim() != 3 or locs.shape[-1] != 2:
        shape = None if locs is None else tuple(locs.shape)
        raise ValueError(f"{env.problem} instance: 'locs' must be (batch, nodes, 2) coordinates, got {shape}")
    if env.problem == "tsp" and "demand" in instance:
        raise ValueError("a TSP policy got CVRP instances (they have demands): load a CVRP checkpoint for them")
    if env.problem == "cvrp":
        demand = instance.get("demand")
        if demand is None:
            raise ValueError("a CVRP policy got instances without demands (TSP data?): load a TSP checkpoint for them")
        if tuple(demand.shape) != tuple(locs.shape[:2]):
            raise ValueError(
                f"cvrp instance: 'demand' must be (batch, nodes) = {tuple(locs.shape[:2])} with the depot's 0 "
                f"first, got {tuple(demand.shape)}"
            )
    if locs.shape[1] < 2:
        raise ValueError(f"{env.problem} instance with {locs.shape[1]} node(s): expected at least 2")
    if env.problem == "cvrp" and demand.dtype not in (torch.float32, torch.float64):
        raise ValueError(
            f"cvrp instance: 'demand' must be float32 or float64 (exact capacity checks), got {demand.dtype}"
        )
    if not values:
        return
    # The values, in one host sync: NaN or infinite coordinates, demands not divided by the capacity or above it
    # (a customer no route can serve would be left out of every solution).
    bad_node = ~torch.isfinite(locs).all(-1)  # (B, nodes)
    bad_demand = ~((demand >= 0) & (demand <= 1.0 + capacity_slack(demand))) if env.problem == "cvrp" else bad_node
    if bool(bad_node.any() | bad_demand.any()):
        if bad_node.any():
            b, node = [int(i) for i in bad_node.nonzero()[0]]
            raise ValueError(
                f"{env.problem} instance {b}: node {node} has a non-finite coordinate {locs[b, node].tolist()}"
            )
        b, node = [int(i) for i in bad_demand.nonzero()[0]]
        raise ValueError(
            f"cvrp instance {b}: customer {node} has demand {float(demand[b, node]):g}: expected demands divided "
            "by the vehicle capacity, in [0, 1] (a demand above the capacity cannot be served)"
        )


# == 2. Dynamics, cost, validity ===================================================================
class State(NamedTuple):
    step: int
    first: torch.Tensor  # (B, M) first node chosen (TSP context)
    last: torch.Tensor  # (B, M) current node
    used: torch.Tensor  # (B, M) float64, CVRP: load delivered on the current route, in units of capacity
    visited: torch.Tensor  # (B, M, nodes) bool
    feasible: torch.Tensor  # (B, M, nodes) bool, True = may be chosen next
    done: torch.Tensor  # (B, M) bool


def capacity_slack(demand: torch.Tensor) -> float:
    """How far above 1 a route's load may read and still be feasible: float32 demands d/Q are rounded once (2^-24) and
    summed in float64, so a full route reads <= 1 + 2^-24 (float64: n x 2^-53). More than 2^-23 ~ 1.2e-7 of the
    capacity (float64: 2^-36 ~ 1.5e-11) is an overload, whatever the capacity's size in the file."""
    return 2.0**-36 if demand.dtype == torch.float64 else 2.0**-23


def init_state(env: Env, instance: dict, num_traj: int) -> State:
    locs = instance["locs"]
    batch, nodes, device = locs.shape[0], locs.shape[1], locs.device
    zeros = torch.zeros(batch, num_traj, dtype=torch.long, device=device)  # (B, M)
    visited = torch.zeros(batch, num_traj, nodes, dtype=torch.bool, device=device)  # (B, M, nodes)
    state = State(0, zeros, zeros, zeros.double(), visited, ~visited, zeros.bool())
    # CVRP starts at the depot: mask the depot itself (the "not twice in a row" rule).
    return state._replace(feasible=_feasible(env, instance, state)) if env.problem == "cvrp" else state


def _feasible(env: Env, instance: dict, state: State) -> torch.Tensor:
    if env.problem == "tsp":
        return ~state.visited
    demand = instance["demand"][:, None, :]  # (B, 1, nodes)
    customer_ok = ~state.visited & (state.used[..., None] + demand <= 1.0 + capacity_slack(demand))  # float64
    customer_ok[..., 0] = False
    # The depot is allowed unless we stand on it while some customer can still be served; once everything is
    # delivered it is the only choice, so finished trajectories idle there (log-prob 0) and a batch ends together.
    depot_ok = (state.last != 0) | ~customer_ok.any(-1)  # (B, M)
    return torch.cat([depot_ok[..., None], customer_ok[..., 1:]], dim=-1)


def step_state(env: Env, instance: dict, state: State, action: torch.Tensor) -> State:
    """Apply `action` (B, M) and return the next state."""
    visited = state.visited.scatter(-1, action[..., None], True)  # (B, M, nodes)
    first = action if state.step == 0 else state.first
    used = state.used
    if env.problem == "cvrp":
        visited[..., 0] = False  # the depot can be visited again
        # Returning to the depot refills the vehicle.
        used = torch.where(action == 0, 0.0, used + instance["demand"].gather(1, action))
    state = State(state.step + 1, first, action, used, visited, state.feasible, state.done)
    done = visited.all(-1) if env.problem == "tsp" else visited[..., 1:].all(-1) & (action == 0)  # (B, M)
    return state._replace(feasible=_feasible(env, instance, state), done=done)


def tour_cost(env: Env, instance: dict, actions: torch.Tensor) -> torch.Tensor:
    """Closed tour length (B, M) of actions (B, M, T); CVRP routes start and end at the depot (padding adds nothing)."""
    locs = instance["locs"]  # (B, nodes, 2)
    if env.problem == "cvrp":
        actions = F.pad(actions, (1, 0))  # (B, M, T + 1), start at the depot
    batch, num_traj, steps = actions.shape
    route = locs.gather(1, actions.reshape(batch, -1, 1).expand(-1, -1, 2))  # (B, M*T, 2)
    route = route.view(batch, num_traj, steps, 2)  # (B, M, T, 2)
    return (route - route.roll(-1, dims=2)).norm(dim=-1).sum(-1)  # (B, M), wraps back to the start


def check_tours(env: Env, instance: dict, actions: torch.Tensor) -> None:
    """Raise ValueError naming the first invalid solution: actions (B, M, T) or (B, T)."""
    actions = actions[:, None] if actions.dim() == 2 else actions  # (B, M, T)
    batch, num_traj, steps = actions.shape
    nodes = instance["locs"].shape[1]
    if actions.min() < 0 or actions.max() >= nodes:
        raise ValueError(
            f"{env.name}: actions must be node indices in 0..{nodes - 1}, "
            f"got values from {int(actions.min())} to {int(actions.max())}"
        )
    counts = torch.zeros(batch, num_traj, nodes, dtype=torch.long, device=actions.device)
    counts.scatter_add_(-1, actions, torch.ones_like(actions))  # (B, M, nodes) visits per node
    customers = counts if env.problem == "tsp" else counts[..., 1:]
    bad = (customers != 1).any(-1)  # (B, M)
    if bad.any():
        b, m = [int(i) for i in bad.nonzero()[0]]
        row = customers[b, m]
        offset = int(env.problem == "cvrp")
        missed = (row == 0).nonzero().flatten()[:5] + offset
        repeated = (row > 1).nonzero().flatten()[:5] + offset
        raise ValueError(
            f"{env.name}: invalid solution (instance {b}, trajectory {m}): every "
            f"{'node' if offset == 0 else 'customer'} must be visited exactly once; "
            f"missed {missed.tolist()}, visited more than once {repeated.tolist()}"
        )
    if env.problem == "cvrp":
        demand = instance["demand"]
        delivered = demand[:, None].double().expand(-1, num_traj, -1).gather(-1, actions).cumsum(-1)  # float64
        t = torch.arange(steps, device=actions.device).expand_as(actions)
        last_depot = torch.where(actions == 0, t, -1).cummax(-1).values  # (B, M, T)
        at_last_depot = torch.where(last_depot >= 0, delivered.gather(-1, last_depot.clamp(min=0)), 0.0)
        load = delivered - at_last_depot  # (B, M, T) load of the current route after each step
        over = load.amax(-1) > 1.0 + capacity_slack(demand)  # (B, M)
        if over.any():
            b, m = [int(i) for i in over.nonzero()[0]]
            # In units of the capacity, as the demands are: env.capacity is the policy's, not a file's.
            raise ValueError(
                f"{env.name}: invalid solution (instance {b}, trajectory {m}): a route "
                f"delivers {float(load[b, m].max()):.6g} times the capacity: more than 1"
            )


# == 3. The Attention Model ========================================================================
class Normalization(nn.Module):
    """Batch norm over all nodes of the batch (Kool's default) or instance norm over each instance."""

    def __init__(self, dim: int, kind: str):
        super().__init__()
        if kind not in ("batch", "instance"):
            raise ValueError(f"unknown normalization {kind!r}: expected 'batch' or 'instance'")
        self.kind = kind
        self.norm = nn.BatchNorm1d(dim) if kind == "batch" else nn.InstanceNorm1d(dim, affine=True)

    def forward(self, x):  # (B, n, D)
        if self.kind == "batch":
            return self.norm(x.reshape(-1, x.shape[-1])).view_as(x)  # (B*n, D) -> (B, n, D)
        return self.norm(x.transpose(1, 2)).transpose(1, 2)  # (B, D, n) -> (B, n, D)


def fused_attention_is_slow(x: torch.Tensor) -> bool:
    """bfloat16 on a CPU: SDPA's backward is several times slower than matmuls and softmax (docs/performance.md)."""
    return x.device.type == "cpu" and x.dtype == torch.bfloat16


def textbook_attention(q, k, v, attn_mask=None, scale=None) -> torch.Tensor:
    """softmax(q k^T x scale + attn_mask) v per head, written out: queries (B, H, m, d), keys and values (B, H, n, d)
    -> (B, H, m, d); scale 1 / sqrt(d) by default. bfloat16 stays bfloat16 (the softmax accumulates in float32)."""
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else scale
    compat = torch.matmul(q * scale if scale != 1.0 else q, k.transpose(-1, -2))  # (B, H, m, n); q is the smaller
    if attn_mask is not None:
        compat = compat + attn_mask.to(compat.dtype)
    return torch.matmul(torch.softmax(compat, dim=-1).to(v.dtype), v)  # (B, H, m, d)


def attention(q, k, v, attn_mask=None, scale=None) -> torch.Tensor:
    """`textbook_attention` (a test compares them) by PyTorch's fused kernel, which stores no weights, unless slow."""
    if fused_attention_is_slow(q):
        return textbook_attention(q, k, v, attn_mask, scale)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, scale=scale)


class EncoderLayer(nn.Module):
    def __init__(self, dim: int, n_heads: int, ff_hidden: int, normalization: str):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.out = nn.Linear(dim, dim, bias=False)
        self.norm1 = Normalization(dim, normalization)
        self.ff = nn.Sequential(nn.Linear(dim, ff_hidden), nn.ReLU(inplace=True), nn.Linear(ff_hidden, dim))
        self.norm2 = Normalization(dim, normalization)

    def forward(self, x):  # (B, n, D)
        batch, n, dim = x.shape
        # Speed: the linear layers run on the (B*n, D) token matrix, so their outputs are plain tensors, not views,
        # and the in-place ReLU and residual adds cost autograd nothing (a linear's backward does not need its
        # output) and allocate no fresh activation.
        tokens = x.reshape(batch * n, dim)  # (B*n, D)
        q, k, v = self.qkv(tokens).view(batch, n, 3, self.n_heads, -1).permute(2, 0, 3, 1, 4)  # 3 x (B, H, n, d)
        heads = attention(q, k, v)  # (B, H, n, d)
        x = self.norm1(self.out(heads.transpose(1, 2).reshape(batch * n, dim)).add_(tokens).view(batch, n, dim))
        tokens = x.reshape(batch * n, dim)  # (B*n, D)
        return self.norm2(self.ff(tokens).add_(tokens).view(batch, n, dim))


class Cache(NamedTuple):
    """Per-instance decoder tensors from the node embeddings, keys pre-scaled (glimpse keys transposed): no copies."""

    nodes: torch.Tensor  # (B, n, D) node embeddings
    graph: Optional[torch.Tensor]  # (B, 1, D) projected graph embedding (fixed context); None without one
    first_context: Optional[torch.Tensor]  # (B, n, D) TSP: each node's share of the step query as first node
    last_context: torch.Tensor  # (B, n, D) each node's share of the step query as the current node
    glimpse_key: torch.Tensor  # (B, H, D/H, n) transposed, times 1/sqrt(D/H)
    glimpse_val: torch.Tensor  # (B, H, n, D/H)
    logit_key: torch.Tensor  # (B, n, D) float32, times 1/sqrt(D) (unscaled under AttentionModel.fp16_logits)
    row_offset: torch.Tensor  # (B, 1) long, b * n: where instance b's rows start in a flattened (B*n, D) table

    def detach(self) -> "Cache":
        return Cache(*(None if t is None else t.detach() for t in self))


class Decoded(NamedTuple):
    actions: torch.Tensor  # (B, M, T) long
    log_likelihood: Optional[torch.Tensor]  # (B, M) float32, sum of log-probs of the chosen actions
    entropy: Optional[torch.Tensor] = None  # (B, M, T) float32, entropy of each step's distribution
    decisions: Optional[torch.Tensor] = None  # (B, M, T) bool, True where the policy chose among >= 2 nodes


def mean_over_decisions(per_step: torch.Tensor, decisions: torch.Tensor) -> torch.Tensor:
    """Mean of a per-step quantity (B, M, T) over real decisions only: forced steps (POMO's start,
    the last TSP node) and idle steps (a finished CVRP trajectory at the depot) do not count."""
    return (per_step * decisions).sum() / decisions.sum().clamp(min=1)  # no host sync


def gumbel_max_sample(logits: torch.Tensor, feasible: torch.Tensor, exp_noise=None) -> torch.Tensor:
    """One draw per row from softmax(logits): argmax(logits - log E), E ~ Exp(1); no normalisation, no host sync.
    The mask goes on after the noise: where E is 0 on an infeasible node, -inf + inf would be a NaN argmax picks."""
    if exp_noise is None:
        exp_noise = torch.empty_like(logits).exponential_()
    return (logits - exp_noise.log()).masked_fill(~feasible, float("-inf")).argmax(-1)


def masked_entropy(logp: torch.Tensor, feasible: torch.Tensor) -> torch.Tensor:
    """Entropy of each distribution over the last axis; infeasible nodes (logp -inf) count 0."""
    return -(logp.exp() * logp.masked_fill(~feasible, 0.0)).sum(-1)


def pick_rows(table: torch.Tensor, idx: torch.Tensor, row_offset: torch.Tensor) -> torch.Tensor:
    """Rows idx (B, M) of a per-instance table (B, n, D) -> (B, M, D); row_offset (B, 1) = b * n.
    Speed: one flat index_select is much faster on a CPU than gather with an expanded index."""
    batch, n, dim = table.shape
    flat_idx = (idx + row_offset).view(-1)  # (B*M,)
    return table.reshape(batch * n, dim).index_select(0, flat_idx).view(*idx.shape, dim)


def glimpse_attention(query, cache: "Cache", attn_mask, fused: bool) -> torch.Tensor:
    """Attention of the step queries (B, H, M, D/H) over the feasible nodes (attn_mask (B, 1, M, n): 0 or -inf). Speed:
    few queries (the step loop): two matmuls on pre-transposed keys; M*T (scoring): fused SDPA (docs/performance.md)."""
    if fused:
        key = cache.glimpse_key.transpose(2, 3)  # (B, H, n, D/H)
        if not fused_attention_is_slow(query):
            key = key.contiguous()  # the layout the fused kernel needs
        return attention(query, key, cache.glimpse_val, attn_mask=attn_mask, scale=1.0)
    compat = torch.matmul(query, cache.glimpse_key) + attn_mask  # (B, H, M, n)
    return torch.matmul(torch.softmax(compat, dim=-1).to(query.dtype), cache.glimpse_val)  # (B, H, M, D/H)


class Encoder(nn.Module):
    """Problem-specific initial embeddings, then n_layers of MHA + FF: instance -> (B, nodes, D)."""

    def __init__(self, env: Env, embed_dim=128, n_layers=6, n_heads=8, ff_hidden=512, normalization="batch"):
        super().__init__()
        if embed_dim % n_heads != 0:
            raise ValueError(f"embed_dim {embed_dim} must be divisible by n_heads {n_heads}")
        self.problem = env.problem
        if env.problem == "tsp":
            self.init_embed = nn.Linear(2, embed_dim)
        else:
            self.depot_embed = nn.Linear(2, embed_dim)
            self.init_embed = nn.Linear(3, embed_dim)  # x, y, demand / capacity
        self.layers = nn.ModuleList(EncoderLayer(embed_dim, n_heads, ff_hidden, normalization) for _ in range(n_layers))

    def forward(self, instance: dict) -> torch.Tensor:
        locs = instance["locs"].float()  # float64 input (numpy's default) is read in float32
        if self.problem == "tsp":
            x = self.init_embed(locs)  # (B, n, D)
        else:
            customers = torch.cat([locs[:, 1:], instance["demand"][:, 1:, None].float()], dim=-1)  # (B, n, 3)
            x = torch.cat([self.depot_embed(locs[:, :1]), self.init_embed(customers)], dim=1)  # (B, n+1, D)
        for layer in self.layers:
            x = layer(x)
        return x


def fp16_round(x: torch.Tensor) -> torch.Tensor:
    """x rounded to float16 and back (an fp16 tensor of autocast, at float32 speed on any device); its gradient is the
    identity in float32, not an fp16 cast's, which would round it without RL4CO's loss scale and flush it below 6e-8."""
    return x + (x.half().float() - x).detach()  # forward: exactly the rounded value (Sterbenz: x - r is exact)


def rl4co_fp16_logits(product: torch.Tensor, dim: int, clip: float) -> torch.Tensor:
    """The tanh-clipped pointer logits as RL4CO 0.7.0 computes them under CUDA fp16 autocast, from the float32 product
    glimpse @ logit_key^T (unscaled): its bmm outputs fp16, then / sqrt(D), tanh and x clip round to fp16 as CUDA's
    kernels do; log-softmax is float32. fp16 resolves tanh near 1 only to 2^-11: a pre-clip value above ~4.51 gives
    exactly +clip. Backward: each op's derivative at the rounded values (tanh's 1 - t^2: 0 where t rounded to 1), in
    float32 (RL4CO's gradients are fp16, loss-scaled: not emulated)."""
    pre_clip = fp16_round(fp16_round(product) / math.sqrt(dim))
    tanh = pre_clip.detach().tanh().half().float()  # the fp16 tanh's value
    tanh = tanh + (1 - tanh * tanh) * (pre_clip - pre_clip.detach())  # forward: tanh; derivative: 1 - tanh^2
    return fp16_round(clip * tanh)


class LogitStats:
    """Counts over the feasible logits of the training pass (grad enabled) at steps with >= 2 feasible nodes, logged per
    batch as diagnostics/: saturated_positive (the share at +tanh_clipping in fp16: +10 under --rl4co-fp16-logits,
    >= 9.9961 in float32), saturated_ties (the share of steps with two or more there: the policy then picks among
    them almost uniformly), nonfinite_logits (non-finite pre-tanh values: under the flag, fp16 overflows)."""

    def __init__(self):
        self.counts = None

    def record(self, pre_tanh, logits, feasible, clip: float) -> None:
        choice = feasible & (feasible.sum(-1, keepdim=True) >= 2)  # (B, M, n)
        top = (logits.detach().half() == clip) & choice  # (B, M, n)
        nonfinite = ~pre_tanh.detach().isfinite() & feasible  # (B, M, n)
        # top and all feasible logits at a choice, steps with a tie at the top, steps with a choice, non-finite
        counts = torch.stack([top.sum(), choice.sum(), (top.sum(-1) >= 2).sum(), choice.any(-1).sum(), nonfinite.sum()])
        self.counts = counts if self.counts is None else self.counts + counts  # no GPU sync until log()

    def log(self, writer, step: int) -> None:
        if self.counts is None:
            return
        top, feasible, tied, steps, nonfinite = self.counts.tolist()
        writer.add_scalar("diagnostics/saturated_positive", top / max(feasible, 1), step)
        writer.add_scalar("diagnostics/saturated_ties", tied / max(steps, 1), step)
        writer.add_scalar("diagnostics/nonfinite_logits", nonfinite, step)
        self.counts = None


class AttentionModel(nn.Module):
    """Kool et al.'s AM: the encoder, then a glimpse decoder with tanh clipping."""

    def __init__(
        self,
        env: Env,
        embed_dim=128,
        n_layers=6,
        n_heads=8,
        ff_hidden=512,
        normalization="batch",
        tanh_clipping=10.0,
        graph_context=True,
        fp16_logits=False,
    ):
        super().__init__()
        # graph_context=False leaves the graph embedding out of the step query (RL4CO's POMO).
        self.env, self.n_heads, self.tanh_clipping, self.graph_context = env, n_heads, tanh_clipping, graph_context
        # fp16_logits (--rl4co-fp16-logits): round the pointer logits as RL4CO's fp16 run computes them (`logits`).
        # logit_stats: a LogitStats that counts the training passes' saturated logits, or None.
        self.fp16_logits, self.logit_stats = fp16_logits, None
        self.encoder = Encoder(env, embed_dim, n_layers, n_heads, ff_hidden, normalization)
        if env.problem == "tsp":
            # Stands in for (first, last) node embeddings at the first step.
            self.placeholder = nn.Parameter(torch.empty(2 * embed_dim).uniform_(-1, 1))
            context_dim = 2 * embed_dim  # first and last node
        else:
            context_dim = embed_dim + 1  # last node and remaining capacity
        self.project_nodes = nn.Linear(embed_dim, 3 * embed_dim, bias=False)
        self.project_graph = nn.Linear(embed_dim, embed_dim, bias=False) if graph_context else None
        self.project_step = nn.Linear(context_dim, embed_dim, bias=False)
        self.project_out = nn.Linear(embed_dim, embed_dim, bias=False)

    def encode(self, instance: dict) -> Cache:
        """Run the encoder and precompute the decoder's keys, values and fixed context. Instances of any size: the
        weights do not depend on n (`check_instance` says what else must match)."""
        check_instance(self.env, instance, values=False)  # shapes; sample and greedy check the values
        x = self.encoder(instance)  # (B, n, D)
        batch, n, dim = x.shape
        glimpse_key, glimpse_val, logit_key = self.project_nodes(x).chunk(3, dim=-1)  # 3 x (B, n, D)
        split_heads = lambda t: t.view(batch, n, self.n_heads, -1).transpose(1, 2)  # noqa: E731 (B, H, n, D/H)
        graph = self.project_graph(x.mean(1, keepdim=True)) if self.graph_context else None  # (B, 1, D)
        # The step query is linear in the context's node embeddings: project every node once here, and a decoding
        # step gathers rows instead of multiplying a (B, M, 2D) context each step.
        weight = self.project_step.weight  # (D, context_dim)
        if self.env.problem == "tsp":  # context [first, last]
            first_context, last_context = F.linear(x, weight[:, :dim]), F.linear(x, weight[:, dim:])  # 2 x (B, n, D)
        else:  # context [last, remaining capacity]; the capacity column is applied per step
            first_context, last_context = None, F.linear(x, weight[:, :dim])  # (B, n, D)
        head_dim = dim // self.n_heads
        # Contiguous, so that each step's matmul needs no copy of the keys.
        glimpse_key = (split_heads(glimpse_key).transpose(2, 3) / math.sqrt(head_dim)).contiguous()  # (B, H, D/H, n)
        glimpse_val = split_heads(glimpse_val).contiguous()  # (B, H, n, D/H)
        # float32, see logits(); unscaled under fp16_logits, which divides after the product as RL4CO does
        logit_key = logit_key.float() if self.fp16_logits else logit_key.float() / math.sqrt(dim)  # (B, n, D)
        row_offset = torch.arange(0, batch * n, n, device=x.device)[:, None]  # (B, 1)
        return Cache(x, graph, first_context, last_context, glimpse_key, glimpse_val, logit_key, row_offset)

    # -- one decoding step for any number M of queries per instance ----------------------------
    def logits(self, cache: Cache, first, last, used, at_start, feasible, fused: bool = False):
        """Masked, tanh-clipped logits (B, M, n) in float32, -inf where infeasible, per query: first/last/used (B, M),
        at_start (B, M) or None (none at the first step), feasible (B, M, n); M: G trajectories or G*T steps (fused)."""
        batch, n, dim = cache.nodes.shape
        pick = lambda table, idx: pick_rows(table, idx, cache.row_offset)  # noqa: E731 (B, M, D)
        if self.env.problem == "tsp":
            step = pick(cache.first_context, first) + pick(cache.last_context, last)  # (B, M, D)
            if at_start is not None:  # (first, last) do not exist yet: the learned placeholder
                step = torch.where(at_start[..., None], self.project_step(self.placeholder).to(step.dtype), step)
        else:  # last node and remaining capacity
            capacity_weight = self.project_step.weight[:, -1].to(cache.nodes.dtype)  # (D,)
            step = pick(cache.last_context, last) + (1.0 - used)[..., None].to(cache.nodes.dtype) * capacity_weight
        query = step if cache.graph is None else cache.graph + step  # (B, M, D)
        num_q = query.shape[1]
        query = query.view(batch, num_q, self.n_heads, -1).transpose(1, 2)  # (B, H, M, D/H)
        # The one place the feasibility mask becomes -inf, shared by the glimpse and the logits.
        mask = torch.where(feasible, 0.0, float("-inf"))  # (B, M, n) float32
        glimpse = glimpse_attention(query, cache, mask[:, None].to(query.dtype), fused)  # (B, H, M, D/H)
        glimpse = self.project_out(glimpse.transpose(1, 2).reshape(batch, num_q, dim))  # (B, M, D)
        # Single-head logits in float32 even under autocast (which would run a matmul in fp16): tanh clipping and
        # log-softmax are where fp16 loses the small probability differences the policy gradient lives on.
        with torch.autocast(glimpse.device.type, enabled=False):
            raw = torch.matmul(glimpse.float(), cache.logit_key.transpose(1, 2))  # (B, M, n)
        if self.fp16_logits:  # RL4CO's fp16 rounding, on purpose (STYLE.md point 8's one exception)
            logits = rl4co_fp16_logits(raw, dim, self.tanh_clipping)
        else:
            logits = self.tanh_clipping * torch.tanh(raw)
        if self.logit_stats is not None and torch.is_grad_enabled():  # the training pass only
            pre_tanh = raw.half() if self.fp16_logits else raw  # RL4CO's fp16 product can overflow
            self.logit_stats.record(pre_tanh, logits, feasible, self.tanh_clipping)
        return logits + mask

    def log_probs(self, cache: Cache, first, last, used, at_start, feasible, temperature=1.0, fused=False):
        """Log-probs over nodes at `temperature`, float32 (B, M, n); arguments as in `logits`."""
        logits = self.logits(cache, first, last, used, at_start, feasible, fused)
        return torch.log_softmax(logits / temperature if temperature != 1.0 else logits, dim=-1)

    def textbook_log_probs(self, nodes, first, last, used, at_start, feasible):
        """`log_probs` written out from Kool et al.'s definition without the cache's speed-ups: context -> projection
        -> multi-head glimpse -> tanh-clipped logits -> log-softmax. Slow; the tests compare the two. nodes (B, n, D)
        from the encoder; the other arguments as in `logits`."""
        batch, n, dim = nodes.shape
        rows = lambda idx: nodes.gather(1, idx[..., None].expand(-1, -1, dim))  # noqa: E731 (B, M, D)
        if self.env.problem == "tsp":
            context = torch.cat([rows(first), rows(last)], -1)  # (B, M, 2D)
            context = torch.where(at_start[..., None], self.placeholder, context)
        else:
            context = torch.cat([rows(last), (1 - used)[..., None].to(nodes.dtype)], -1)  # (B, M, D + 1)
        query = self.project_step(context)  # (B, M, D)
        if self.graph_context:
            query = query + self.project_graph(nodes.mean(1, keepdim=True))
        key, value, logit_key = self.project_nodes(nodes).chunk(3, -1)  # 3 x (B, n, D)
        split = lambda t: t.view(batch, -1, self.n_heads, dim // self.n_heads).transpose(1, 2)  # noqa: E731 (B, H, *, D/H)
        compat = split(query) @ split(key).transpose(-1, -2) / math.sqrt(dim // self.n_heads)  # (B, H, M, n)
        attention = compat.masked_fill(~feasible[:, None], float("-inf")).softmax(-1)  # (B, H, M, n)
        glimpse = self.project_out((attention @ split(value)).transpose(1, 2).reshape(batch, -1, dim))  # (B, M, D)
        logits = self.tanh_clipping * torch.tanh(glimpse @ logit_key.transpose(1, 2) / math.sqrt(dim))  # (B, M, n)
        return logits.masked_fill(~feasible, float("-inf")).log_softmax(-1)

    # -- the policy API: sample, greedy, score -----------------------------------------------------
    def checked_encode(self, instance: dict) -> Cache:
        """`encode` after `check_instance` of the values (coordinates, demands): for what a caller passes in."""
        check_instance(self.env, instance)
        return self.encode(instance)

    def sample(self, instance, num_traj=1, multistart=False, temperature=1.0, cache=None, need_log_likelihood=True):
        """M = num_traj solutions per instance drawn from the policy at `temperature` (`decode`). cache: from
        `encode`, to share one encoder pass with `score`; None encodes here (after `check_instance` of the values)."""
        cache = self.checked_encode(instance) if cache is None else cache
        return self.decode(instance, cache, "sample", num_traj, multistart, temperature, need_log_likelihood)

    def greedy(self, instance, num_traj=1, multistart=False, cache=None, need_log_likelihood=False) -> Decoded:
        """M = num_traj argmax solutions per instance (`decode`); multistart: one per forced start."""
        cache = self.checked_encode(instance) if cache is None else cache
        return self.decode(instance, cache, "greedy", num_traj, multistart, 1.0, need_log_likelihood)

    # -- step-by-step decoding -------------------------------------------------------------------
    def decode(
        self, instance, cache, decode_type, num_traj=1, multistart=False, temperature=1.0, need_log_likelihood=True
    ) -> Decoded:
        """M = num_traj solutions per instance from the step loop, "sample" (at `temperature`) or "greedy" (argmax).
        multistart: trajectory m starts at node m (CVRP: customer m + 1; i.i.d. nodes: random distinct starts), log-prob
        0. need_log_likelihood=False: only the actions (evaluation; sampling under no_grad before `score`)."""
        if decode_type not in ("sample", "greedy"):
            raise ValueError(f"unknown decode_type {decode_type!r}: expected 'sample' or 'greedy'")
        env = self.env
        batch, nodes, device = *instance["locs"].shape[:2], instance["locs"].device
        # The size comes from the instances, not from the env the policy was built with.
        num_loc = nodes - (env.problem == "cvrp")  # cities or customers
        if multistart and num_traj > num_loc:
            raise ValueError(f"{num_traj} start nodes requested but the instances have only {num_loc}")
        state = init_state(env, instance, num_traj)
        # TSP ends after exactly n steps; CVRP after at most 2n (a depot visit after each customer).
        max_steps = num_loc if env.problem == "tsp" else 2 * num_loc
        actions, log_likelihood, entropy, decisions = [], 0.0, [], []
        done_check_every = 1 if device.type == "cpu" else 8
        for t in range(max_steps):
            if multistart and t == 0:
                start = torch.arange(num_traj, device=device) + (env.problem == "cvrp")
                action = start.expand(batch, num_traj)  # (B, M)
                log_p_action = step_entropy = torch.zeros(batch, num_traj, device=device)
                step_decision = torch.zeros(batch, num_traj, dtype=torch.bool, device=device)
            else:
                # At t == 0 every query is at the start: at_start None would mean none is.
                at_start = torch.ones_like(state.done) if t == 0 else None  # (B, M)
                logits = self.logits(cache, state.first, state.last, state.used, at_start, state.feasible)
                if temperature != 1.0:
                    logits = logits / temperature
                if decode_type == "greedy":
                    action = logits.argmax(-1)  # (B, M), the same argmax as the log-probs'
                else:
                    action = gumbel_max_sample(logits, state.feasible)  # (B, M)
                if need_log_likelihood:
                    logp = torch.log_softmax(logits, dim=-1)  # (B, M, n)
                    log_p_action = logp.gather(-1, action[..., None]).squeeze(-1)  # (B, M)
                    step_entropy = masked_entropy(logp, state.feasible)  # (B, M)
                    step_decision = state.feasible.sum(-1) > 1  # (B, M)
            state = step_state(env, instance, state, action)
            actions.append(action)
            if need_log_likelihood:
                log_likelihood = log_likelihood + log_p_action
                entropy.append(step_entropy)
                decisions.append(step_decision)
            # The CVRP done check syncs with the device: test it only once a finish is possible and, on a GPU, every
            # 8th step (idle depot steps after the finish cost nothing but time).
            if env.problem == "cvrp" and t >= num_loc and (t - num_loc) % done_check_every == 0:
                if bool(state.done.all()):
                    break
        if not need_log_likelihood:
            return Decoded(torch.stack(actions, -1), None)
        return Decoded(torch.stack(actions, -1), log_likelihood, torch.stack(entropy, -1), torch.stack(decisions, -1))

    # -- parallel scoring of given actions ------------------------------------------------------
    def score(self, instance: dict, actions: torch.Tensor, multistart=False, temperature=1.0, cache=None) -> Decoded:
        """Log-likelihood (B, M), per-step entropy and decisions (B, M, T) of given actions (B, M, T), all M*T steps
        in one batched pass (the dynamics replayed without the model): the values `decode` gave, to float32 rounding."""
        env, cache = self.env, self.encode(instance) if cache is None else cache
        batch, num_traj, steps = actions.shape
        state = init_state(env, instance, num_traj)
        records = []
        for t in range(steps):
            records.append((state.first, state.last, state.used, state.feasible))
            state = step_state(env, instance, state, actions[..., t])
        first, last, used, feasible = (torch.stack(r, dim=2) for r in zip(*records))  # (B, M, T[, n])
        at_start = torch.zeros_like(first, dtype=torch.bool)
        at_start[:, :, 0] = True
        flat = lambda x: x.reshape(batch, num_traj * steps, *x.shape[3:])  # noqa: E731 (B, M*T[, n])
        logp = self.log_probs(
            cache, flat(first), flat(last), flat(used), flat(at_start), flat(feasible), temperature, fused=True
        ).view(batch, num_traj, steps, -1)  # (B, M, T, n)
        log_p_actions = logp.gather(-1, actions[..., None]).squeeze(-1)  # (B, M, T)
        entropy = masked_entropy(logp, feasible)  # (B, M, T)
        decisions = feasible.sum(-1) > 1  # (B, M, T)
        if multistart:  # the forced first step is not the policy's choice
            log_p_actions, entropy = log_p_actions[..., 1:], F.pad(entropy[..., 1:], (1, 0))
            decisions = F.pad(decisions[..., 1:], (1, 0))
        return Decoded(actions, log_p_actions.sum(-1), entropy, decisions)


# == 4. Greedy evaluation ==========================================================================
def dihedral8(instance: dict) -> dict:
    """The 8 symmetries of the unit square applied to every instance: (8 * B, ...), transform-major. They are
    isometries, so a tour has the same length on all 8; the policy sees 8 different inputs."""
    x, y = instance["locs"][..., :1], instance["locs"][..., 1:]
    variants = [(x, y), (y, x), (1 - x, y), (y, 1 - x), (x, 1 - y), (1 - y, x), (1 - x, 1 - y), (1 - y, 1 - x)]
    out = {"locs": torch.cat([torch.cat(v, dim=-1) for v in variants], dim=0)}  # (8B, n, 2)
    if "demand" in instance:
        out["demand"] = instance["demand"].repeat(8, 1)  # (8B, n)
    return out


def evaluate(policy, instances: dict, batch_size=1024, device=None, num_starts=0, amp_dtype=None, augment=False):
    """Greedy cost per instance (CPU float32), every solution checked (`check_tours`), in eval mode. num_starts > 0:
    the best of that many forced starts (POMO); augment: the best over the 8 transforms of `dihedral8`."""
    device = torch.device(device) if device is not None else next(policy.parameters()).device
    was_training = policy.training
    policy.eval()
    env, costs, total = policy.env, [], instances["locs"].shape[0]
    if distributed():  # torchrun: one model on every rank, each solving its share of the instances
        average_buffers(policy)
        rank, world = dist.get_rank(), dist.get_world_size()
        share = math.ceil(total / world)
        instances = index_instances(instances, slice(rank * share, (rank + 1) * share))
    try:
        # inference_mode: like no_grad, minus autograd's version and view bookkeeping (faster)
        with torch.inference_mode():
            for begin in range(0, instances["locs"].shape[0], batch_size):
                batch = instances_to(index_instances(instances, slice(begin, begin + batch_size)), device)
                size = batch["locs"].shape[0]
                if augment:
                    batch = dihedral8(batch)  # (8B, ...)
                with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                    out = policy.greedy(batch, max(num_starts, 1), multistart=num_starts > 0)
                check_tours(env, batch, out.actions)
                cost = tour_cost(env, batch, out.actions).min(dim=1).values  # (B or 8B,) best start
                costs.append(cost.view(-1, size).min(dim=0).values.cpu())  # (B,) best transform
    finally:
        policy.train(was_training)
    # Concatenated outside inference mode: a normal tensor that callers may modify in place.
    costs = torch.cat(costs) if costs else torch.zeros(0)
    if distributed():  # every rank gets all costs, in the instances' order
        gathered = [None] * dist.get_world_size()
        dist.all_gather_object(gathered, costs)
        costs = torch.cat(gathered)[:total]
    return costs


# == 5. Run machinery shared by the five scripts ===================================================
def fail(message: str):
    """Bad input: one line on stderr, exit status 2, before any work."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def check_args(args, names, ok, expected: str) -> None:
    """fail() naming the first field in `names` whose value is not ok(value)."""
    for name in names:
        if not ok(getattr(args, name)):
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is invalid: expected {expected}")


def resolve_device(device: str, dtype: str):
    """('auto' | 'cpu' | 'cuda[:i]', 'auto' | 'fp32' | 'fp16' | 'bf16') -> (torch.device, autocast dtype
    or None for plain float32). 'auto' means CUDA with fp16 autocast where CUDA exists, else CPU fp32."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(device)
    except RuntimeError:
        raise ValueError(f"unknown device {device!r}: expected auto, cpu, cuda or cuda:<index>") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {str(device)!r}: expected auto, cpu, cuda or cuda:<index>")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device} was asked for but CUDA is not available here: use --device cpu")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        count = torch.cuda.device_count()
        raise ValueError(
            f"--device {device}: {count} CUDA device(s) are visible here: expected cuda:0..cuda:{count - 1}"
        )
    if dtype == "auto":
        dtype = "fp16" if device.type == "cuda" else "fp32"
    amp = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}
    if dtype not in amp:
        raise ValueError(f"unknown dtype {dtype!r}: expected auto, fp32, fp16 or bf16")
    # The tests run the CUDA default (fp16 autocast with a GradScaler) on the CPU through this switch;
    # bf16 autocast is a CPU option of its own (fast where the CPU has bf16 matrix units).
    if device.type == "cpu" and dtype == "fp16" and os.environ.get("CPU_AUTOCAST_FOR_TESTS") != "1":
        raise ValueError(f"--dtype {dtype} needs CUDA; on the CPU use --dtype fp32 or bf16")
    return device, amp[dtype]


def bf16_matrix_units() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX tiles or AVX512-BF16), as torch tells."""
    return any(
        getattr(torch.cpu, name, lambda: False)() for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    )


def matmul_seconds(dtype: torch.dtype, size: int) -> float:
    """The fastest of two size x size CPU matmuls in `dtype`, after one warm-up (kernel choice, caches)."""
    a, b = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    a @ b
    times = []
    for _ in range(2):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return min(times)  # the least disturbed by other processes


def bf16_emulation_note(size: int = 256) -> Optional[str]:
    """A bf16 run's start line where this CPU emulates bf16: how much slower, measured now (6 small matmuls). None where
    it has bf16 units, or bf16 takes at most 2x fp32's time (a torch before ~2.4 does not see the units)."""
    if bf16_matrix_units():
        return None
    ratio = matmul_seconds(torch.bfloat16, size) / matmul_seconds(torch.float32, size)
    if ratio <= 2:
        return None
    return (
        f"--dtype bf16: this CPU has no bf16 matrix units, so bf16 is emulated here: a {size}x{size} matmul takes "
        f"{ratio:.3g}x as long as in fp32 (measured now); the run goes on"
    )


def check_writable_dir(path: str) -> None:
    """Create `path` if needed and prove it takes a file; ValueError naming it otherwise."""
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".write_test_{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as error:
        raise ValueError(f"run folder {path!r} is not writable ({error.strerror}): choose another --run-dir") from None


class Run(NamedTuple):
    script: str  # "grpo.py"
    path: str  # runs/<env>__<exp_name>__<seed>__<unix time>, or the --resume folder
    env: Env
    device: torch.device
    amp_dtype: Optional[torch.dtype]  # autocast dtype; None = plain float32
    resumed: Optional[dict]  # last.pt of the run being resumed; None for a new run
    rank: int = 0  # torchrun: this process's rank; rank 0 alone logs and writes checkpoints
    world: int = 1  # torchrun: the number of processes that share each batch

    @property
    def precision(self) -> str:
        """What the start line prints: "float32", "float16 autocast" or "bfloat16 autocast"."""
        return "float32" if self.amp_dtype is None else f"{str(self.amp_dtype).removeprefix('torch.')} autocast"


# What a resumed run keeps (with a script's own `keep`): its data, batch position and model shape.
RESUME_KEEPS = ("env", "train_size", "batch_size", "n_layers", "n_heads", "embed_dim", "normalization")
POSITIVE_INT_ARGS = "epochs train_size batch_size val_size test_size eval_batch_size n_layers n_heads embed_dim".split()
POSITIVE_INT_ARGS += ["max_consecutive_skips"]


def parse_args(Args, script_file: str, keep: tuple = ()):
    """tyro.cli(Args), the --resume merge and the checks all five scripts share -> (args, Run). --resume: the saved
    flags are the defaults, flags given now win (e.g. --epochs), RESUME_KEEPS + keep stay. Bad input exits 2."""
    script = os.path.basename(script_file)
    args, resumed = tyro.cli(Args), None
    if args.resume:
        last = os.path.join(args.resume, "last.pt")
        try:
            resumed = torch.load(last, map_location="cpu", weights_only=True)
            saved = {k: v for k, v in resumed["args"].items() if k in Args.__dataclass_fields__}
        except Exception as error:  # missing, truncated or foreign file: say which
            fail(f"--resume {args.resume}: cannot read {last} ({type(error).__name__}: {error})")
        if resumed.get("script") != script:
            fail(
                f"--resume {args.resume} is a run of {resumed.get('script')}, not {script}: resume it with that script"
            )
        args = tyro.cli(Args, default=Args(**{**saved, "resume": args.resume}))
        for name in RESUME_KEEPS + tuple(keep):
            if getattr(args, name) != saved[name]:
                fail(
                    f"--{name.replace('_', '-')} {getattr(args, name)} does not match the run in --resume "
                    f"{args.resume}, which has {saved[name]}: a resumed run keeps its env, epoch and model size"
                )
    try:
        env = make_env(args.env)
    except ValueError as error:
        fail(str(error))
    try:
        device, amp_dtype = resolve_device(args.device, args.dtype)
    except ValueError as error:
        where = f" (--resume keeps the run's --device {args.device} --dtype {args.dtype}: pass others to resume here)"
        fail(str(error) + (where if resumed else ""))
    try:
        check_writable_dir(args.resume or args.run_dir)
    except ValueError as error:
        fail(str(error))
    rank, world, device = init_distributed(device)
    if device.type == "cpu" and args.dtype == "auto" and rank == 0 and bf16_matrix_units():
        # Not a silent switch: bf16 is another function than fp32 (docs/performance.md), so auto stays fp32.
        print("--dtype auto is float32 on the CPU; this one has bf16 matrix units: --dtype bf16 may be faster here")
    if device.type == "cpu" and amp_dtype == torch.bfloat16 and rank == 0 and (note := bf16_emulation_note()):
        print(note)  # the run goes on: a user may want bf16's numerics, at any speed
    args.eval_batch_size = args.eval_batch_size or (1024 if device.type == "cuda" else 128)
    check_args(args, ["seed"], lambda v: 0 <= v < 2**32, f"an integer in 0..{2**32 - 1}")  # numpy's seed range
    if args.track:
        try:
            import wandb  # noqa: F401 (optional: only --track needs it)
        except ImportError:
            fail("--track needs Weights & Biases, which is not installed: pip install wandb (or leave out --track)")
    if getattr(args, "rl4co_fp16_logits", False) and args.dtype == "bf16":
        fail("--rl4co-fp16-logits is invalid with --dtype bf16: it emulates RL4CO's fp16 run (use fp32, fp16 or auto)")
    check_args(args, POSITIVE_INT_ARGS, lambda v: v >= 1, "an integer >= 1")
    for name in ("val_size", "test_size"):
        if getattr(args, name) > 10_000:
            fail(f"--{name.replace('_', '-')} {getattr(args, name)} is too large: the fixed sets have 10000 instances")
    if args.embed_dim % args.n_heads:
        fail(f"--embed-dim {args.embed_dim} is invalid with --n-heads {args.n_heads}: expected a multiple of it")
    milestones = list(args.lr_milestones)
    if milestones != sorted(set(milestones)) or any(m < 1 for m in milestones) or not args.lr_gamma > 0:
        fail(
            f"--lr-milestones {' '.join(map(str, milestones))} / --lr-gamma {args.lr_gamma} are invalid: expected "
            "increasing epochs >= 1 and a gamma > 0"
        )
    check_args(args, ["weight_decay"], lambda v: v >= 0, "a number >= 0")
    if not args.lr >= 0 or not args.max_grad_norm > 0:
        fail(
            f"--lr {args.lr} / --max-grad-norm {args.max_grad_norm} are invalid: expected lr >= 0 and max-grad-norm > 0"
        )
    last_batch = args.train_size % args.batch_size
    if world > 1 and (args.batch_size % world or last_batch % world):
        fail(
            f"--batch-size {args.batch_size} (last batch {last_batch or args.batch_size}) is invalid with "
            f"{world} processes: expected every batch to be a multiple of {world}, so that all ranks get equal shards"
        )
    path = args.resume or os.path.join(args.run_dir, f"{env.name}__{args.exp_name}__{args.seed}__{int(time.time())}")
    if world > 1:  # every rank uses rank 0's folder (their clocks may name it differently)
        shared = [path]
        dist.broadcast_object_list(shared, src=0)
        path = shared[0]
    return args, Run(script, path, env, device, amp_dtype, resumed, rank, world)


def flag_text(name: str, value) -> str:
    """The command-line spelling of one Args field: --name value, --name / --no-name for a bool."""
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--{flag}" if value else f"--no-{flag}"
    return f"--{flag} {value}"


def apply_rl4co(args, run: "Run", **implied) -> None:
    """--rl4co: set and print the flags it implies, except those named on the command line (`--rl4co
    --no-rl4co-clip-scaled-gradients` is RL4CO's set-up without that part). A resumed run keeps its saved values."""
    if not args.rl4co:
        return
    if run.resumed is not None and not run.resumed["args"].get("rl4co"):
        fail(f"--rl4co cannot be added on --resume {run.path}: the run started without it (its model and data differ)")
    if run.resumed is None:
        # tyro takes --max-grad-norm, --max_grad_norm and --max-grad-norm=2 alike
        given = {arg.split("=")[0].replace("_", "-") for arg in sys.argv[1:] if arg.startswith("--")}
        for name, value in implied.items():
            flag = name.replace("_", "-")
            if f"--{flag}" not in given and f"--no-{flag}" not in given:
                setattr(args, name, value)
    if run.rank == 0:
        print("--rl4co: " + " ".join(flag_text(name, getattr(args, name)) for name in implied))


def set_lr_and_weight_decay(optimizer, args, epoch: int) -> None:
    """lr x gamma^(milestones passed): MultiStepLR stepped per epoch, as a function of the epoch, so a resumed run stays
    on the schedule with nothing saved; and --weight-decay, which a resumed optimizer state would reset."""
    lr = args.lr * args.lr_gamma ** sum(epoch >= milestone for milestone in args.lr_milestones)
    for group in optimizer.param_groups:
        group["lr"], group["weight_decay"] = lr, args.weight_decay


def minibatch_count(args, world: int = 1) -> int:
    """k = 1 / args.minibatch_fraction; exits 2 unless k is an integer that divides the batch size
    and the epoch's last batch (if smaller) has at least k instances (per rank under torchrun)."""
    fraction, last_batch = args.minibatch_fraction, args.train_size % args.batch_size
    k = round(1 / fraction) if 0 < fraction <= 1 else 0
    per_rank, last_per_rank = args.batch_size // world, last_batch // world
    if not 0 < fraction <= 1 or abs(k * fraction - 1) > 1e-9 or per_rank % k or 0 < last_per_rank < k:
        fail(
            f"--minibatch-fraction {fraction} is invalid with --batch-size {args.batch_size}: "
            "expected 1/k for an integer k that divides the batch size (e.g. 1, 0.5, 0.25)"
            + (f", and a last batch (here {last_batch}) of at least k instances" if last_batch else "")
        )
    return k


# -- data parallel (torchrun --nproc-per-node K <script>.py ...): every rank draws the same global batch from the
# same generator and trains on its own shard (a GRPO group or P3O pair stays on one rank); the gradients are averaged
# before the clip, so every rank takes the same step, counted once. Rank 0 alone logs and writes checkpoints;
# validation and test split their instances over the ranks; batch norm normalizes over each rank's shard.


def init_distributed(device: torch.device):
    """(rank, world size, device) from torchrun's environment; (0, 1, device) in a plain process.
    NCCL on CUDA (one GPU per rank, cuda:LOCAL_RANK), gloo on the CPU. Other ranks print nothing."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank()
    if device.type == "cuda":
        local_rank, visible = int(os.environ.get("LOCAL_RANK", "0")), torch.cuda.device_count()
        if local_rank >= visible > 1:
            fail(
                f"rank {rank}: LOCAL_RANK {local_rank} but only {visible} CUDA devices are visible: "
                "start at most one process per visible GPU"
            )
        if local_rank >= visible:  # a launcher that shows each task only its own GPU
            print(
                f"rank {rank}: LOCAL_RANK {local_rank} but {visible} CUDA device(s) visible: using cuda:0", flush=True
            )
            local_rank = 0
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    if rank > 0:
        sys.stdout = open(os.devnull, "w")  # one copy of every line: rank 0's
    return rank, world, device


def distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def shard(instance: dict, run: "Run"):
    """(this rank's rows of the global batch, their number): all of it in a plain process."""
    if run.world == 1:
        return instance, instance["locs"].shape[0]
    size = instance["locs"].shape[0] // run.world  # parse_args checked that every batch divides
    return index_instances(instance, slice(run.rank * size, (run.rank + 1) * size)), size


def average_gradients(parameters) -> None:
    """The mean gradient over the ranks, in place (one flat all-reduce)."""
    grads = [p.grad for p in parameters if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    for g, part in zip(grads, flat.split([g.numel() for g in grads])):
        g.copy_(part.view_as(g))


def global_mean(value: torch.Tensor) -> torch.Tensor:
    """The mean of a per-rank mean over the ranks (equal shards): the batch mean of one process."""
    if not distributed():
        return value
    value = value.detach().clone()
    dist.all_reduce(value)
    return value / dist.get_world_size()


def average_buffers(module: nn.Module) -> None:
    """Batch norm's running statistics averaged over the ranks, so that all evaluate one model."""
    for buffer in module.buffers():
        if buffer.is_floating_point():
            dist.all_reduce(buffer)
            buffer /= dist.get_world_size()


def stop_requested(received: list) -> bool:
    """Whether a stop signal arrived (`install_stop_handlers`), on any rank: all stop at one batch."""
    if not distributed():
        return bool(received)
    flag = torch.tensor([float(bool(received))], device="cuda" if dist.get_backend() == "nccl" else "cpu")
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    if flag.item() and not received:
        received.append(signal.SIGTERM)  # another rank got it: exit as it does
    return bool(flag.item())


def build_policy(env: Env, args, **kwargs) -> AttentionModel:
    """The AM of the run's size (args.embed_dim, n_layers, n_heads, normalization, rl4co_fp16_logits, which
    a run's args may lack); kwargs go to it. The policy counts its training logits (`LogitStats`)."""
    fp16 = getattr(args, "rl4co_fp16_logits", False)
    size = (args.embed_dim, args.n_layers, args.n_heads)
    policy = AttentionModel(env, *size, normalization=args.normalization, fp16_logits=fp16, **kwargs)
    policy.logit_stats = LogitStats()
    return policy


@dataclass
class LoopState:
    """Where a run stands. Saved in last.pt as it is (`state_dict`), restored from it on resume."""

    epoch: int = 0  # the next epoch to run
    batch: int = 0  # the next batch of that epoch
    gradient_updates: int = 0  # optimizer steps taken
    instances: int = 0  # training instances seen
    skipped_updates: int = 0  # updates with a non-finite loss or gradient, not applied
    scaler_skips: int = 0  # fp16 overflows: steps the GradScaler skipped
    best_val_cost: float = math.inf
    best_epoch: int = -1
    wall_time_s: float = 0.0  # training time of the run over all its sessions
    epoch_costs: list = field(default_factory=list)  # mean sampled cost of each batch of the epoch so far

    def __post_init__(self):  # not fields, so not saved
        self.clock_start, self.skips_in_a_row = time.time() - self.wall_time_s, 0

    def wall_time(self) -> float:
        return time.time() - self.clock_start

    def state_dict(self) -> dict:
        return {**asdict(self), "wall_time_s": self.wall_time()}


def duration(seconds: float) -> str:
    """12s, 4m05s, 2h07m."""
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    if seconds < 3600:
        return f"{seconds // 60}m{seconds % 60:02d}s"
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"


class Progress:
    """Live progress: a line every `every_s` seconds and at each tenth of the pass `min_gap_s` after the last: step
    i/N, ms/step, cost, ETA, and that of `after` more steps; `done`: steps before this session; `file`: not stdout."""

    def __init__(self, label: str, total: int, done: int = 0, after: int = 0, every_s=30.0, min_gap_s=5.0, file=None):
        self.label, self.total, self.first_done, self.after, self.file = label, total, done, after, file
        self.every_s, self.min_gap_s = every_s, min_gap_s
        self.start = self.last_line = time.time()
        self.next_tenth = 10 * done // max(total, 1) + 1

    def update(self, done: int, cost: float, unit: str = "batch") -> None:
        now = time.time()
        since_line, tenth = now - self.last_line, 10 * done // max(self.total, 1)
        due = since_line >= self.every_s or (tenth >= self.next_tenth and since_line >= self.min_gap_s)
        if done >= self.total or not due:
            return  # the end of the pass has its own summary line
        self.last_line, self.next_tenth = now, tenth + 1
        per_step = (now - self.start) / max(done - self.first_done, 1)
        left = self.total - done
        later = f", {duration((left + self.after) * per_step)} for the remaining epochs' batches" if self.after else ""
        print(
            f"  {self.label}: {unit} {done}/{self.total}, {1000 * per_step:.0f} ms/{unit}, cost {cost:.4f}, "
            f"ETA {duration(left * per_step)}{later}",
            file=self.file or sys.stdout,
            flush=True,
        )


def rng_state(generator: torch.Generator) -> dict:
    """Every random state a run draws from, as tensors and plain values (loadable with weights_only)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss),
        "torch": torch.get_rng_state(),
        "generator": generator.get_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_generator_state(generator: torch.Generator, state: torch.Tensor, reseed: int) -> bool:
    """Restore a generator's saved state, or, where the state cannot move (a CUDA generator's 16 bytes
    on a CPU generator, which holds ~5 KB, or the reverse), seed it with `reseed`: False then."""
    if state.numel() == generator.get_state().numel():
        generator.set_state(state)
        return True
    generator.manual_seed(reseed)
    return False


def set_rng_state(state: dict, generator: torch.Generator, reseed: int) -> list:
    """Every random state of `rng_state` back, those that cannot move seeded from `reseed`; returns the re-seeded."""
    random.setstate(state["python"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])
    reseeded = [] if set_generator_state(generator, state["generator"], reseed) else ["the instance generator"]
    if torch.cuda.is_available():
        # Each GPU here with a saved state gets it back (saved with 8 visible, resumed with 1: cuda:0's), the
        # rest are seeded; said only where the run had CUDA states (one saved without CUDA never drew from it).
        saved, here = state["cuda"], torch.cuda.device_count()
        if len(saved) < here:
            torch.cuda.manual_seed_all(reseed + 1)
        for index, cuda_state in enumerate(saved[:here]):
            torch.cuda.set_rng_state(cuda_state, index)
        if 0 < len(saved) < here:
            reseeded.append(
                f"the CUDA generators of cuda:{len(saved)}..cuda:{here - 1} (saved {len(saved)}, here {here})"
            )
    return reseeded


def resume_seed(run: "Run") -> int:
    """The seed of a resumed run's random states that cannot move here, from its seed, epoch and batch (the same resume
    draws the same numbers): a hash, not a linear mix (two positions, one seed) nor hash() (differs by process)."""
    loop = run.resumed["loop"]
    position = f"{run.resumed['args']['seed']} {loop['epoch']} {loop['batch']}".encode()
    return int.from_bytes(hashlib.blake2b(position, digest_size=8).digest(), "little") % 2**63


def hardware(run: "Run") -> dict:
    """Where a run trains, saved in last.pt: a resume elsewhere says what changed."""
    return {"device": run.device.type, "precision": run.precision, "world": run.world}


def machine_info(device=None, cpuinfo: str = "/proc/cpuinfo") -> dict:
    """What a measurement ran on, in result.json and each row the tools write: the CPU model (/proc/cpuinfo's "model
    name", else platform's), the GPU's name where `device` is CUDA, the torch version, its threads, logical CPUs."""
    try:
        with open(cpuinfo) as f:
            models = [line.partition(":")[2].strip() for line in f if line.startswith("model name")]
    except OSError:  # not Linux
        models = []
    device = None if device is None else torch.device(device)
    return {
        "cpu": next(iter(models), "") or platform.processor() or platform.machine() or "unknown",
        "gpu": torch.cuda.get_device_name(device) if device is not None and device.type == "cuda" else None,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }


LOCK_FILE = "run.lock"
_held_locks = {}  # run folder -> its open lock file, held by this process


def try_lock(lock) -> Optional[str]:
    """Take the exclusive flock on an open lock file without waiting: None, or the holder's pid."""
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return None
    except BlockingIOError:
        lock.seek(0)
        return lock.read().strip() or "?"


def lock_run_folder(run: Run) -> None:
    """One process per run folder: an exclusive fcntl.flock on <run>/run.lock, held until the run ends. A second
    process (new or --resume) exits 2 naming the holder. The kernel drops the lock with its process (SIGKILL too)."""
    key = os.path.realpath(run.path)
    if key in _held_locks or run.rank > 0:  # held already (a test runs scripts in process); torchrun: rank 0's
        return
    os.makedirs(run.path, exist_ok=True)
    lock = open(os.path.join(run.path, LOCK_FILE), "a+")
    holder = try_lock(lock)
    if holder:
        lock.close()
        fail(f"run folder {run.path} is in use by process {holder}: one process per run; wait for it or stop it")
    lock.seek(0)
    lock.truncate()
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    _held_locks[key] = lock


def unlock_run_folder(run: Run) -> None:
    lock = _held_locks.pop(os.path.realpath(run.path), None)
    if lock is not None:
        lock.close()  # closing the file drops the flock


def restore(run: Run, generator: torch.Generator, optimizer, scaler, **modules) -> LoopState:
    """A new run: a fresh LoopState. A resumed one: each module (model=policy, critic=...), the optimizer, the scaler,
    every random state and the loop state from last.pt (ranks > 0 reseed their sampling noise). On other hardware the
    GradScaler state is kept only fp16 to fp16, states that cannot move are re-seeded, and one line says so."""
    loop = LoopState()
    if run.resumed is not None:
        for key, module in modules.items():
            module.load_state_dict(run.resumed[key])
        optimizer.load_state_dict(run.resumed["optimizer"])
        saved_scaler, changes = run.resumed["scaler"], []
        if scaler.is_enabled() and saved_scaler:
            scaler.load_state_dict(saved_scaler)
        elif scaler.is_enabled():
            changes.append(f"the GradScaler starts at scale {scaler.get_scale():g} (saved without fp16)")
        elif saved_scaler:
            changes.append("the saved fp16 GradScaler state is not used")
        reseeded = set_rng_state(run.resumed["rng"], generator, resume_seed(run))
        if reseeded:
            changes.append(f"{' and '.join(reseeded)} re-seeded from the seed, epoch and batch (states cannot move)")
        loop = LoopState(**run.resumed["loop"])
        saved, here = run.resumed.get("hardware"), hardware(run)
        if changes or (saved is not None and saved != here):
            before = f"saved on {saved['device']}, {saved['precision']}, {saved['world']} rank(s); " if saved else ""
            print(
                f"resume on {here['device']}, {here['precision']}, {here['world']} rank(s) ({before}"
                f"{'; '.join(changes) or 'nothing else changes'})",
                flush=True,
            )
    if run.rank > 0:  # its own Gumbel noise and minibatch order: torch's seed, the rank, where the run stands
        torch.manual_seed(torch.initial_seed() + 1_000_003 * run.rank + loop.gradient_updates)
    return loop


class RunWriter(SummaryWriter):
    """SummaryWriter whose failed write (a full disk, a gone folder) stops the run with one line, as a checkpoint's."""

    def __init__(self, run: Run, **kwargs):
        super().__init__(run.path, **kwargs)
        self.run, self.what = run, f"the TensorBoard log in {run.path}"
        # The writer's own thread hits the fault first; the main thread re-raises it at the next
        # write and reports it here, so the thread's traceback is left unprinted.
        if not getattr(threading.excepthook, "quiet_tensorboard", False):
            previous = threading.excepthook

            def excepthook(args):
                if not (type(args.thread).__name__ == "_AsyncWriterThread" and isinstance(args.exc_value, OSError)):
                    previous(args)

            excepthook.quiet_tensorboard = True
            threading.excepthook = excepthook

    def add_scalar(self, *args, **kwargs):
        write_or_stop(self.run, None, self.what, lambda: super(RunWriter, self).add_scalar(*args, **kwargs))

    def close(self):
        write_or_stop(self.run, None, self.what, super().close)


class NullWriter:
    """The writer of ranks > 0 under torchrun: rank 0 alone logs."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


def open_writer(run: Run, args, loop: LoopState) -> SummaryWriter:
    """TensorBoard writer of the run, with the hyperparameters as a markdown table. With --track,
    Weights & Biases mirrors it (CleanRL's way: `sync_tensorboard`, so the scripts log once)."""
    if run.rank > 0:
        return NullWriter()
    if args.track:  # before the writer exists: wandb patches TensorBoard's writer to follow it
        import wandb

        name = os.path.basename(os.path.normpath(run.path))
        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=asdict(args),
            name=name,
            id=re.sub(r"[^A-Za-z0-9_-]", "-", name)[:64],  # a resumed run continues the same wandb run
            resume="allow",
            save_code=True,
        )
    # purge_step hides the batch scalars a killed run logged after its last checkpoint.
    writer = RunWriter(run, purge_step=loop.instances + 1 if run.resumed else None)
    table = "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items())
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
    return writer


def install_stop_handlers() -> list:
    """SIGINT/SIGTERM (Ctrl-C, a preempted node) append to the returned list; the loop then stops
    at the end of the batch with last.pt saved (`stop_run`). A second signal stops at once."""
    received, first = [], []

    def request_stop(signum, frame):
        # Under torchrun a Ctrl-C reaches a worker twice (the terminal's SIGINT, then the agent's
        # SIGTERM): a second signal within 2 s is that echo, not a request to stop at once.
        if received and (int(os.environ.get("WORLD_SIZE", "1")) == 1 or time.time() - first[0] > 2.0):
            raise KeyboardInterrupt
        if received:
            return
        first.append(time.time())
        received.append(signum)
        name = signal.Signals(signum).name
        print(f"{name} received: stopping after this batch (send again to stop at once)", flush=True)

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    return received


def stop_run(run: Run, writer: SummaryWriter, received: list):
    """After a stop signal, with last.pt saved: say how to continue, exit 128 + the signal."""
    writer.close()
    last = os.path.join(run.path, "last.pt")
    launcher = f"torchrun --nproc-per-node {run.world}" if run.world > 1 else "python"
    print(f"stopped: saved {last}; continue with: {launcher} {run.script} --resume {run.path}")
    unlock_run_folder(run)
    sys.exit(128 + received[0])


def backward_and_clip(loss, parameters, optimizer, scaler, max_grad_norm: float, clip_scaled: bool = False):
    """zero_grad, backward of the loss (loss-scaled under fp16), clip: the gradient norm before the
    clip. The clip acts on the true gradients, or with clip_scaled on the fp16-scaled ones (RL4CO)."""
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if distributed():  # torchrun: every rank steps with the mean gradient of the global batch
        average_gradients([p for group in optimizer.param_groups for p in group["params"]])
    if not clip_scaled:
        scaler.unscale_(optimizer)
    grad_norm = torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
    if clip_scaled:
        scaler.unscale_(optimizer)  # RL4CO: unscaled after the clip (Lightning's optimizer_step)
    return grad_norm


def weights_snapshot(parameters) -> list:
    """A copy of the weights before a batch's updates, for `log_step_size`."""
    return [p.detach().clone() for p in parameters]


def log_scalars(writer, scalars: dict, step: int) -> None:
    """One TensorBoard scalar per key of `scalars` ({"charts/cost": 5.71, ...}), all at `step`."""
    for key, value in scalars.items():
        writer.add_scalar(key, value, step)


def log_step_size(writer, scaler, parameters, before: list, step: int) -> None:
    """charts/update_norm: the L2 norm of the weights' change over the batch's updates (since
    `weights_snapshot`), the step size in any precision; charts/loss_scale under fp16."""
    change = torch.stack([torch.linalg.vector_norm(p.detach() - b) for p, b in zip(parameters, before)])
    writer.add_scalar("charts/update_norm", torch.linalg.vector_norm(change).item(), step)
    if scaler.is_enabled():
        writer.add_scalar("charts/loss_scale", scaler.get_scale(), step)


# fp16: the GradScaler halves its scale (from 2**16) at each overflow; below 1 it has given up.
MIN_LOSS_SCALE = 1.0


def check_loss_scale(scaler, scaler_skips: int, where: str) -> None:
    """After an fp16 overflow skip: stop the run (exit 1, one message) once the loss scale has fallen
    below MIN_LOSS_SCALE, where the gradients are not finite at any scale."""
    if scaler.get_scale() < MIN_LOSS_SCALE:
        sys.exit(
            f"error: the fp16 loss scale fell below {MIN_LOSS_SCALE:g} after {scaler_skips} overflow skips "
            f"({where}): the gradients are not finite at any scale; stopping. last.pt and best.pt hold the "
            "last good epoch. Try --dtype bf16 or fp32, or a lower --lr."
        )


def update_is_finite(loss, grad_norm, scaler, loop: LoopState, max_in_a_row: int, epoch: int, batch: int) -> bool:
    """True when the loss and the gradient are finite: the caller steps; else the update is skipped (not poisoning the
    weights) and counted. fp16: a finite loss with non-finite gradients is an overflow (the GradScaler halves its
    scale), fatal once the scale collapsed; else a skipped update, fatal after max_in_a_row in a row. One host sync."""
    loss_ok = torch.isfinite(loss)
    if distributed():  # torchrun: decide together (the gradient is shared, each rank's loss is its own)
        loss_ok = loss_ok.float()
        dist.all_reduce(loss_ok, op=dist.ReduceOp.MIN)
        loss_ok = loss_ok.bool()
    if loss_ok and torch.isfinite(grad_norm):
        loop.skips_in_a_row = 0
        return True
    if scaler.is_enabled() and loss_ok:
        loop.scaler_skips += 1
        check_loss_scale(scaler, loop.scaler_skips, f"epoch {epoch}, batch {batch}")
        return False
    loop.skipped_updates, loop.skips_in_a_row = loop.skipped_updates + 1, loop.skips_in_a_row + 1
    if loop.skips_in_a_row >= max_in_a_row:
        sys.exit(
            f"error: {loop.skips_in_a_row} updates in a row had a non-finite loss or gradient (epoch {epoch}, "
            f"batch {batch}); stopping. They did not change the weights; last.pt and best.pt hold the last "
            "good epoch. Try a lower --lr or --dtype fp32."
        )
    return False


def write_atomic(path: str, write, mode: str = "wb") -> None:
    """write(f) into a temporary file, flush it to disk, then rename over `path`: a crash, a kill or
    a failed write leaves the previous file intact and no temporary (rename is atomic on POSIX)."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save_atomic(obj, path: str) -> None:
    """torch.save(obj) to `path` with `write_atomic`."""
    write_atomic(path, lambda f: torch.save(obj, f))


def last_good_checkpoint(run: Run) -> str:
    """Which last.pt is on disk (where it resumes) and how to continue from it, for an error message."""
    last = os.path.join(run.path, "last.pt")
    try:
        loop = torch.load(last, map_location="cpu", weights_only=True)["loop"]
    except Exception:
        return f"no readable {last} is left: start the run again"
    return (
        f"the last good checkpoint is {last} (it resumes at epoch {loop['epoch']}, batch {loop['batch']}); "
        f"free space or fix the folder, then: python {run.script} --resume {run.path}"
    )


def write_or_stop(run: Run, writer: SummaryWriter, path: str, write) -> None:
    """write(); if it fails (no space, no folder, no permission, an I/O error), flush TensorBoard and
    stop the run (exit 1) with one line: what could not be written and why, and the good checkpoint."""
    try:
        write()
    except (OSError, RuntimeError) as error:  # torch.save reports a full disk as a RuntimeError
        if isinstance(error, OSError) and error.strerror:
            why = error.strerror
        else:  # torch.save's own words ("[enforce fail at inline_container.cc] unexpected pos") say little
            why = f"the write stopped part way ({str(error).splitlines()[0][:80]})"
        if os.path.isdir(run.path):
            why += f"; {shutil.disk_usage(run.path).free / 2**20:.1f} MiB free there"
        else:
            why += "; the run folder is gone"
        try:
            if writer is not None:
                writer.flush()
        except Exception:
            pass  # the same fault; the message matters more
        sys.exit(f"error: cannot write {path} ({why}); {last_good_checkpoint(run)}")


def save_last(run: Run, args, loop: LoopState, generator, optimizer, scaler, writer, **state_dicts) -> None:
    """last.pt: what a resumed run needs (state_dicts: model=..., a script's own), written atomically or stops."""
    path = os.path.join(run.path, "last.pt")
    checkpoint = {
        **state_dicts,
        "args": asdict(args),
        "script": run.script,
        "epoch": loop.epoch - (loop.batch == 0),
        "gradient_updates": loop.gradient_updates,
        "optimizer": optimizer.state_dict(),
        "scaler": scaler.state_dict(),
        "loop": loop.state_dict(),
        "rng": rng_state(generator),
        "hardware": hardware(run),
    }
    if run.rank == 0:
        write_or_stop(run, writer, path, lambda: save_atomic(checkpoint, path))
    if run.world > 1:
        dist.barrier()  # the other ranks go on once the checkpoint is on disk


def save_best(run: Run, args, loop: LoopState, writer, **state_dicts) -> None:
    """best.pt: the weights (state_dicts) at the best validation cost so far, written atomically (or the run stops)."""
    path = os.path.join(run.path, "best.pt")
    checkpoint = {
        **state_dicts,
        "args": asdict(args),
        "script": run.script,
        "epoch": loop.best_epoch,
        "gradient_updates": loop.gradient_updates,
        "val_cost": loop.best_val_cost,
    }
    if run.rank == 0:
        write_or_stop(run, writer, path, lambda: save_atomic(checkpoint, path))
    if run.world > 1:
        dist.barrier()  # load_best on every rank reads this file


def load_best(run: Run, args, **kwargs):
    """(the policy of best.pt, read back from disk, on the run's device; the checkpoint dict)."""
    best = torch.load(os.path.join(run.path, "best.pt"), map_location=run.device, weights_only=True)
    policy = build_policy(run.env, args, **kwargs)
    policy.load_state_dict(best["model"])
    return policy.to(run.device), best


def finish_run(run: Run, args, loop: LoopState, writer: SummaryWriter, best: dict, test_cost: float, **more) -> None:
    """Log test/cost, write result.json (more: a script's extra test results), print the summary."""
    writer.add_scalar("test/cost", test_cost, best["epoch"])
    wall_time = loop.wall_time()
    result = {
        "env": run.env.name,
        "algorithm": args.exp_name,
        "seed": args.seed,
        "best_epoch": best["epoch"],
        "best_val_cost": best["val_cost"],
        "test_cost": test_cost,
        **more,
        "gradient_updates": loop.gradient_updates,
        "skipped_updates": loop.skipped_updates,
        "scaler_skips": loop.scaler_skips,
        "instances": loop.instances,
        "wall_time_s": wall_time,
        "machine": machine_info(run.device),
        "args": asdict(args),
    }
    path = os.path.join(run.path, "result.json")
    if run.rank == 0:
        write_or_stop(run, writer, path, lambda: write_atomic(path, lambda f: json.dump(result, f, indent=2), "w"))
    extra = "".join(f"{key} {value:.4f}, " for key, value in more.items())
    print(
        f"{run.env.name} {args.exp_name} seed {args.seed}: test cost {test_cost:.4f} ({extra}best epoch "
        f"{best['epoch']}, val {best['val_cost']:.4f}), {loop.gradient_updates} gradient updates, "
        f"{wall_time:.0f}s -> {run.path}"
    )
    writer.close()
    unlock_run_folder(run)
    if run.world > 1:
        dist.barrier()
        dist.destroy_process_group()
