"""What the tools read back from runs, and the training scripts never need: a checkpoint as a policy
(ours, or Kool et al.'s pretrained files) and whether a run folder is in use.

    from benchmarks.checkpoints import load_policy
    policy = load_policy("checkpoints/tsp50/best.pt")  # eval mode; solves instances of any size

Used by solve, evaluate and precision_gap (the policy) and by the grid and the report (the lock).
"""

import json
import os
from typing import Optional

import torch

from common import LOCK_FILE, AttentionModel, Env, make_env, try_lock


def load_policy(path: str, device="cpu") -> AttentionModel:
    """The policy of a best.pt or last.pt of any of the five scripts, or of Kool et al.'s pretrained
    `epoch-99.pt` files (`from_kool`), in eval mode on `device`.

    It solves instances of any size of its problem: the AM's weights do not depend on n, so a tsp50
    checkpoint takes tsp100 instances (the size comes from each batch). For example
        policy = load_policy("checkpoints/tsp50/best.pt")
        with torch.inference_mode():
            tours = policy.greedy({"locs": torch.rand(8, 100, 2)}).actions  # (8, 1, 100)
    A file that is not such a checkpoint is a ValueError naming it. The file is read with torch's
    restricted unpickler (weights_only): tensors and plain containers, no code.
    """
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint {path!r} is not a file: expected the best.pt or last.pt of a run")
    try:
        checkpoint = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:  # not a torch file, truncated, or holding more than tensors
        first_sentence = (str(error).strip().splitlines() or [""])[0].split(". ")[0]
        raise ValueError(
            f"{path} is not a checkpoint of the five scripts ({type(error).__name__}: {first_sentence})"
        ) from None
    if isinstance(checkpoint, dict) and "embedder.layers.0.0.module.W_query" in checkpoint.get("model", {}):
        checkpoint = from_kool(checkpoint["model"], path)  # its ValueErrors name the file and what is wrong
    if not isinstance(checkpoint, dict) or not {"model", "args"} <= checkpoint.keys():
        found = sorted(checkpoint)[:8] if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ValueError(f"{path} is not a checkpoint of the five scripts: expected 'model' and 'args', found {found}")
    args = checkpoint["args"]
    try:
        policy = AttentionModel(
            # "tsp": Kool et al.'s TSP model without its args.json, its training size unknown (None)
            Env("tsp", "tsp", None) if args["env"] == "tsp" else make_env(args["env"]),
            args["embed_dim"],
            args["n_layers"],
            args["n_heads"],
            normalization=args["normalization"],
            graph_context=args.get("graph_context", True),
        )
        policy.load_state_dict(checkpoint["model"])
    except (KeyError, RuntimeError, ValueError) as error:
        first_line = str(error).strip().splitlines()[0]
        raise ValueError(f"{path}: the weights do not fit the model its args describe ({first_line})") from None
    return policy.to(device).eval()


def from_kool(model: dict, path: str) -> dict:
    """A checkpoint of Kool et al.'s code (`epoch-99.pt` of wouterkool/attention-learn-to-route, known by
    its keys) as one of ours: {"model": our state dict, "args": ...}. The architecture is the same;
    their attention keeps per-head weights, W_query/W_key/W_val (H, D, D/H) and W_out (H, D/H, D),
    where ours has one (3D, D) qkv linear and one (D, D) output linear. The problem and the training
    size come from the args.json beside the file (their run's options), never from a guess. Without it a
    TSP-shaped model (the only one of theirs with a placeholder) loads with its size unknown: env "tsp",
    num_loc None (the AM works at any size; a tool that needs a size asks for it). A CVRP-shaped one is
    refused: their OP and SDVRP models have the same keys and shapes (prizes would be read as demands).
    A ValueError names the file."""
    options = os.path.join(os.path.dirname(path), "args.json")
    if os.path.exists(options):
        try:
            with open(options) as f:
                kool_args = json.load(f)
            problem = kool_args["problem"]
            size = kool_args["graph_size"] if problem == "cvrp" else kool_args.get("graph_size")  # CVRP: the capacity
            size = None if size is None else int(size)
        except (OSError, ValueError, KeyError, TypeError) as error:  # JSONDecodeError is a ValueError
            raise ValueError(
                f"{options}: cannot read it ({type(error).__name__}: {error}); expected Kool et al.'s run options "
                "with 'problem' and 'graph_size'"
            ) from None
        if problem not in ("tsp", "cvrp"):
            raise ValueError(
                f"{path}: a model of Kool et al.'s for problem {problem!r} (its args.json): expected tsp or cvrp"
            )
    elif "init_embed_depot.weight" in model:
        raise ValueError(
            f"{path}: a CVRP-shaped model of Kool et al.'s without its args.json, which names its problem (their OP "
            "and SDVRP models have the same weights): put the args.json of its run beside it"
        )
    else:
        problem, size = "tsp", None
    try:
        ours, (heads, dim, layers) = kool_weights(model, problem)
    except (KeyError, RuntimeError, ValueError) as error:  # a key missing or a shape that does not fit
        raise ValueError(
            f"{path}: looks like Kool et al.'s checkpoint but does not map onto the AM ({error})"
        ) from None
    env = problem if size is None else f"{problem}{size}"  # "tsp": a TSP policy of unknown training size
    args = {"env": env, "embed_dim": dim, "n_layers": layers, "n_heads": heads}
    return {"model": ours, "args": {**args, "normalization": "batch", "source": f"Kool et al.'s {path}"}}


def kool_weights(model: dict, problem: str) -> tuple:
    """Kool et al.'s state dict as ours (`from_kool`) -> (our state dict, (heads, dim, layers))."""
    heads, dim, _ = model["embedder.layers.0.0.module.W_query"].shape
    layers = 1 + max(int(key.split(".")[2]) for key in model if key.startswith("embedder.layers."))
    ours = {"placeholder": model["W_placeholder"]} if problem == "tsp" else {}
    renames = {"init_embed": "encoder.init_embed", "init_embed_depot": "encoder.depot_embed"}
    renames.update({"project_node_embeddings": "project_nodes", "project_fixed_context": "project_graph"})
    renames.update({"project_step_context": "project_step", "project_out": "project_out"})
    for key, value in model.items():
        module, _, leaf = key.rpartition(".")
        if module in renames:
            ours[f"{renames[module]}.{leaf}"] = value
    for i in range(layers):
        theirs, mine = f"embedder.layers.{i}", f"encoder.layers.{i}"
        per_head = [model[f"{theirs}.0.module.W_{name}"] for name in ("query", "key", "val")]  # 3 x (H, D, D/H)
        ours[f"{mine}.qkv.weight"] = torch.cat([w.permute(0, 2, 1).reshape(dim, dim) for w in per_head])  # (3D, D)
        ours[f"{mine}.out.weight"] = model[f"{theirs}.0.module.W_out"].reshape(dim, dim).t()  # (D, H*D/H)
        for theirs_norm, mine_norm in (("1", "norm1"), ("3", "norm2")):
            for leaf in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"):
                ours[f"{mine}.{mine_norm}.norm.{leaf}"] = model.get(
                    f"{theirs}.{theirs_norm}.normalizer.{leaf}", torch.tensor(0)
                )
        for j in ("0", "2"):
            for leaf in ("weight", "bias"):
                ours[f"{mine}.ff.{j}.{leaf}"] = model[f"{theirs}.2.module.{j}.{leaf}"]
    return ours, (heads, dim, layers)


def run_folder_holder(path: str) -> Optional[str]:
    """The process id that holds the run folder's lock (a live run), or None (nobody: done, stopped
    or killed). For the grid and the report."""
    if not os.path.exists(os.path.join(path, LOCK_FILE)):
        return None
    with open(os.path.join(path, LOCK_FILE), "a+") as lock:
        return try_lock(lock)  # closing the file drops a lock taken here
