"""Using a trained policy: load_policy at any size, the instance formats, solve and evaluate on files,
the published optima of the stored TSPLIB/CVRPLIB instances, live progress, and bad input."""

import glob
import json
import os
import re
import pickle
import runpy
import shutil
import sys
import types

import numpy as np
import pytest
import torch

import common
from benchmarks import evaluate as evaluate_module
from benchmarks import solve as solve_module
from benchmarks.checkpoints import load_policy
from benchmarks.instances import (
    FileInstance,
    InstanceError,
    file_cost,
    read_instances,
    solution_in_file_ids,
    to_batch,
    unit_square,
    write_npz,
    write_pickle,
    write_tsplib,
)
from common import AttentionModel, Progress, check_tours, make_env, tour_cost
from tests.helpers import ROOT, TINY, exit_in_process, run_in_process

DATA = os.path.join(ROOT, "data")
with open(os.path.join(DATA, "optima.json")) as f:
    OPTIMA = json.load(f)


def save_checkpoint(path, env_name, seed=0, **changes):
    """A best.pt as the scripts write it, of a small untrained AM."""
    torch.manual_seed(seed)
    policy = AttentionModel(make_env(env_name), embed_dim=32, n_layers=2, n_heads=4)
    args = {"env": env_name, "embed_dim": 32, "n_layers": 2, "n_heads": 4, "normalization": "batch", **changes}
    torch.save({"model": policy.state_dict(), "args": args, "script": "pomo.py", "epoch": 0}, path)
    return str(path)


def random_instances(problem, count, nodes, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        coords = rng.uniform(size=(nodes, 2)) * scale
        if problem == "tsp":
            out.append(FileInstance(f"r{i}", "tsp", coords, None, None, list(range(nodes)), "float", "mem"))
        else:
            demand = np.concatenate([[0.0], rng.integers(1, 10, nodes - 1).astype(float)])
            out.append(FileInstance(f"r{i}", "cvrp", coords, demand, 30.0, list(range(nodes)), "float", "mem"))
    return out


# -- load_policy -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, size", [("tsp10", 30), ("cvrp10", 25)])
def test_a_checkpoint_solves_instances_of_another_size_with_whole_tours(tmp_path, name, size):
    policy = load_policy(save_checkpoint(tmp_path / "best.pt", name), "cpu")
    assert not policy.training
    env = make_env(f"{name[:-2]}{size}")
    instance = common.generate(env, 5, "cpu", torch.Generator().manual_seed(0))
    with torch.inference_mode():
        for out in (
            policy.greedy(instance),
            policy.sample(instance, num_traj=3, need_log_likelihood=False),
            policy.greedy(instance, num_traj=size, multistart=True),
        ):
            check_tours(env, instance, out.actions)  # every node (customer) exactly once: no partial tour
            if env.problem == "tsp":
                assert out.actions.shape[-1] == size
        with pytest.raises(ValueError, match=f"{size + 1} start nodes requested but the instances have only {size}"):
            policy.greedy(instance, num_traj=size + 1, multistart=True)


def test_load_policy_refuses_wrong_data_and_wrong_files(tmp_path):
    tsp, cvrp = load_policy(save_checkpoint(tmp_path / "t.pt", "tsp10"), "cpu"), None
    cvrp = load_policy(save_checkpoint(tmp_path / "c.pt", "cvrp10"), "cpu")
    tsp_data = {"locs": torch.rand(2, 10, 2)}
    cvrp_data = common.generate(make_env("cvrp10"), 2, "cpu", torch.Generator().manual_seed(0))
    with torch.inference_mode():
        with pytest.raises(ValueError, match="CVRP policy got instances without demands"):
            cvrp.greedy(tsp_data)
        with pytest.raises(ValueError, match="TSP policy got CVRP instances"):
            tsp.greedy(cvrp_data)
        with pytest.raises(ValueError, match=r"must be \(batch, nodes, 2\) coordinates, got \(2, 10, 3\)"):
            tsp.greedy({"locs": torch.rand(2, 10, 3)})
        with pytest.raises(ValueError, match="'demand' must be"):
            cvrp.greedy({"locs": cvrp_data["locs"], "demand": cvrp_data["demand"][:, 1:]})
        with pytest.raises(ValueError, match="expected at least 2"):
            tsp.greedy({"locs": torch.rand(2, 1, 2)})
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="notes.txt is not a checkpoint of the five scripts"):
        load_policy(str(text))
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="expected 'model' and 'args'"):
        load_policy(str(tmp_path / "other.pt"))
    with pytest.raises(ValueError, match="weights do not fit"):
        load_policy(save_checkpoint(tmp_path / "bad.pt", "tsp10", n_layers=3))
    with pytest.raises(ValueError, match="is not a file"):
        load_policy(str(tmp_path / "missing.pt"))


KOOL = os.path.join(ROOT, "checkpoints", "kool")


def kool_copy(tmp_path, name, args=None):
    """Kool et al.'s pretrained `name` copied to a folder of its own, with `args` as its args.json
    (None: no args.json, as a user who copied only the .pt has it)."""
    folder = tmp_path / name
    folder.mkdir()
    shutil.copy(os.path.join(KOOL, name, "epoch-99.pt"), folder / "epoch-99.pt")
    if args is not None:
        (folder / "args.json").write_text(json.dumps(args))
    return str(folder / "epoch-99.pt")


def test_a_kool_tsp_model_alone_loads_without_a_size_and_is_labelled_with_none(tmp_path, monkeypatch, capsys):
    alone = kool_copy(tmp_path, "tsp_20")
    policy = load_policy(alone)
    assert (policy.env.problem, policy.env.num_loc, policy.env.name) == ("tsp", None, "tsp")
    assert capsys.readouterr().out == ""  # the library prints nothing
    data = common.kool_dataset(make_env("tsp20"), "test", 32)
    with_args = load_policy(os.path.join(KOOL, "tsp_20", "epoch-99.pt"))
    with torch.inference_mode():  # decoding needs no training size: the same tours as with its args.json
        assert torch.equal(policy.greedy(data).actions, with_args.greedy(data).actions)
    out = tmp_path / "s.json"
    solve_module.main([alone, os.path.join(DATA, "tsplib", "eil51.tsp"), "--out", str(out)])
    printed = capsys.readouterr().out
    assert "(tsp policy)" in printed and not re.search(r"tsp ?\d", printed.split("\n")[0])
    assert json.loads(out.read_text())["instances"][0]["cost"] > OPTIMA["tsplib"]["eil51"]
    # evaluate: which of Kool's test sets is the user's to say, not ours to guess
    code, err = run_tool(evaluate_module, [alone, "--test-size", "8"], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--env" in err and "args.json" in err, err
    monkeypatch.setattr(sys, "argv", ["evaluate", alone, "--env", "tsp20", "--test-size", "8", "--json",
                                      "--modes", "greedy"])  # fmt: skip
    evaluate_module.main()
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert (row["trained_on"], row["env"]) == ("tsp", "tsp20")
    first8 = common.index_instances(data, slice(0, 8))
    assert row["mean_cost"] == pytest.approx(common.evaluate(with_args, first8).double().mean().item(), abs=1e-6)
    from benchmarks import precision_gap

    code, err = run_tool(precision_gap, [alone, "--instances", "4", "--samples", "2"], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--env" in err, err


@pytest.mark.parametrize(
    "name, args, message",
    [
        ("cvrp_20", None, r"cvrp_20.epoch-99.pt: a CVRP-shaped model of Kool et al.'s without its args.json"),
        ("cvrp_20", {"problem": "op", "graph_size": 20}, r"problem 'op' .*expected tsp or cvrp"),
        ("cvrp_20", {"problem": "sdvrp", "graph_size": 20}, r"problem 'sdvrp' .*expected tsp or cvrp"),
        ("tsp_20", {"problem": "pctsp_det", "graph_size": 20}, r"problem 'pctsp_det' .*expected tsp or cvrp"),
        ("tsp_20", "{ not json", r"args.json: cannot read it"),
    ],
)
def test_kool_models_of_another_or_an_unknown_problem_are_refused_in_one_line(
    tmp_path, monkeypatch, capsys, name, args, message
):
    path = kool_copy(tmp_path, name, args if not isinstance(args, str) else None)
    if isinstance(args, str):
        (tmp_path / name / "args.json").write_text(args)
    with pytest.raises(ValueError, match=message):
        load_policy(path)
    eil51 = os.path.join(DATA, "tsplib", "eil51.tsp")
    code, err = run_tool(solve_module, [path, eil51], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and re.search(message, err), err


# -- file formats ----------------------------------------------------------------------------------


@pytest.mark.parametrize("problem", ["tsp", "cvrp"])
@pytest.mark.parametrize("ext", [".tsp", ".pkl", ".npz"])
def test_file_formats_round_trip(tmp_path, problem, ext):
    instances = random_instances(problem, 3, 12, scale=1.0 if ext != ".tsp" else 1000.0)
    if ext == ".tsp":
        ext = ".tsp" if problem == "tsp" else ".vrp"
        paths = [str(tmp_path / f"{inst.name}{ext}") for inst in instances]
        for path, inst in zip(paths, instances):
            write_tsplib(path, inst._replace(distance="EUC_2D"))
        back = [inst for path in paths for inst in read_instances(path)]
    else:
        path = str(tmp_path / f"set{ext}")
        (write_pickle if ext == ".pkl" else write_npz)(path, instances)
        back = read_instances(path)
    assert len(back) == 3
    for a, b in zip(instances, back):
        assert b.problem == problem and np.array_equal(a.coords, b.coords) and b.node_ids == a.node_ids
        if problem == "cvrp":
            assert np.array_equal(a.demand, b.demand) and a.capacity == b.capacity
    batch = to_batch(back)
    assert batch["locs"].min() >= 0 and batch["locs"].max() <= 1


def test_tsplib_writer_keeps_numbers_and_refuses_to_round_float_costs(tmp_path):
    (inst,) = random_instances("cvrp", 1, 5, scale=1000.0)
    inst = inst._replace(capacity=1234567.0, demand=np.array([0.0, 2.5, 1.0, 3.0, 4.0]), distance="EUC_2D")
    write_tsplib(str(tmp_path / "x.vrp"), inst)
    (back,) = read_instances(str(tmp_path / "x.vrp"))
    assert back.capacity == 1234567.0 and np.array_equal(back.demand, inst.demand)
    with pytest.raises(ValueError, match="has no TSPLIB form"):
        write_tsplib(str(tmp_path / "y.tsp"), random_instances("tsp", 1, 5)[0])  # unit-square floats
    (tmp_path / "bom.tsp").write_bytes(b"\xef\xbb\xbf" + (tmp_path / "x.vrp").read_bytes())
    assert read_instances(str(tmp_path / "bom.tsp"))[0].capacity == 1234567.0  # a byte-order mark is fine


def test_kool_pickles_are_read_as_kool_writes_them(tmp_path):
    """Kool's generate_data.py: TSP a list of lists of [x, y]; CVRP list(zip(depot, loc, demand, capacity))."""
    rng = np.random.default_rng(0)
    tsp = rng.uniform(size=(4, 7, 2)).tolist()
    cvrp = list(zip(rng.uniform(size=(4, 2)).tolist(), rng.uniform(size=(4, 7, 2)).tolist(),
                    rng.integers(1, 10, (4, 7)).tolist(), np.full(4, 20.0).tolist()))  # fmt: skip
    for name, data in (("tsp.pkl", tsp), ("cvrp.pkl", cvrp)):
        with open(tmp_path / name, "wb") as f:
            pickle.dump(data, f)
    t, c = read_instances(str(tmp_path / "tsp.pkl")), read_instances(str(tmp_path / "cvrp.pkl"))
    assert [i.problem for i in t + c] == ["tsp"] * 4 + ["cvrp"] * 4
    assert np.array_equal(t[2].coords, np.array(tsp[2]))
    assert np.array_equal(c[1].coords[0], cvrp[1][0]) and np.array_equal(c[1].demand[1:], cvrp[1][2])
    # rescale=False: the policy sees them as they are, as in Kool's eval.py; by default each instance
    # goes into the unit square by its own bounding box.
    assert torch.equal(to_batch(t, rescale=False)["locs"], torch.tensor(tsp, dtype=torch.float32))
    scaled = to_batch(t)["locs"]  # (4, 7, 2)
    assert (scaled.amin(1) == 0).all() and (scaled.amax((1, 2)) == 1).all()
    assert torch.equal(to_batch(c)["demand"][:, 1:], torch.tensor(np.array([x[2] for x in cvrp]) / 20.0))  # float64


def test_unit_square_uses_one_factor_for_both_axes():
    coords = np.array([[10.0, 100.0], [30.0, 140.0], [20.0, 110.0]])
    scaled = unit_square(coords)
    assert scaled.min(0).tolist() == [0.0, 0.0] and scaled.max() == 1.0
    # Distances shrink by one factor (the larger span, 40), so tours and their order of lengths stay.
    assert np.allclose(np.linalg.norm(scaled[0] - scaled[1]) * 40, np.linalg.norm(coords[0] - coords[1]))


def read_opt_tour(path):
    ids, on = [], False
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line == "TOUR_SECTION":
                on = True
            elif on:
                for token in line.split():
                    if int(token) == -1:
                        return ids
                    ids.append(int(token))
    return ids


def opt_tours():
    return sorted(
        (group, f[: -len(".opt.tour")])
        for group in ("tsplib", "tsplib_large")
        for f in os.listdir(os.path.join(DATA, group))
        if f.endswith(".opt.tour")
    )


@pytest.mark.parametrize("group, name", opt_tours())
def test_real_tsplib_optimal_tours_cost_the_published_optimum(group, name):
    """The parser and TSPLIB's nint EUC_2D convention give the published optimum for its tour."""
    (inst,) = read_instances(os.path.join(DATA, group, f"{name}.tsp"))
    assert inst.distance == "EUC_2D" and len(inst.coords) == int("".join(c for c in name if c.isdigit()))
    tour = read_opt_tour(os.path.join(DATA, group, f"{name}.opt.tour"))
    rows = [inst.node_ids.index(node) for node in tour]
    assert sorted(rows) == list(range(len(inst.coords)))
    assert file_cost(inst, rows) == OPTIMA[group][name]


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(DATA, "tsplib_large", "*.tsp"))))
def test_large_tsplib_instances_parse_with_their_stated_size_and_have_an_optimum(path):
    (inst,) = read_instances(path)
    name = os.path.basename(path)[: -len(".tsp")]
    assert inst.distance == "EUC_2D" and len(inst.coords) == int("".join(c for c in name if c.isdigit()))
    assert OPTIMA["tsplib_large"][name] > 0


def read_sol(path):
    routes, cost = [], None
    with open(path) as f:
        for line in f:
            if line.startswith("Route"):
                routes.append([int(t) for t in line.split(":", 1)[1].split()])
            elif line.lower().startswith("cost"):
                cost = float(line.split()[1])
    return routes, cost


def sol_files():
    folder = os.path.join(DATA, "cvrplib")
    return sorted(f[: -len(".sol")] for f in os.listdir(folder) if f.endswith(".sol"))


@pytest.mark.parametrize("name", sol_files())
def test_real_cvrplib_optimal_solutions_cost_the_published_optimum(name):
    (inst,) = read_instances(os.path.join(DATA, "cvrplib", f"{name}.vrp"))
    assert inst.node_ids[0] == 1 and inst.distance == "EUC_2D"  # the depot first
    routes, cost = read_sol(os.path.join(DATA, "cvrplib", f"{name}.sol"))
    # CVRPLIB's .sol numbers customers 1..n with the depot as 0, i.e. node id - 1.
    actions = [r for route in routes for r in [inst.node_ids.index(c + 1) for c in route] + [0]]
    check_tours(make_env("cvrp10"), to_batch([inst]), torch.tensor(actions)[None, None])  # capacity respected
    assert file_cost(inst, actions) == cost == OPTIMA["cvrplib"][name]
    assert solution_in_file_ids(inst, actions) == [[c + 1 for c in route] for route in routes]


def test_stored_instances_parse_and_match_the_optima_table():
    names = {"tsplib": set(), "cvrplib": set()}
    for group, ext in (("tsplib", ".tsp"), ("cvrplib", ".vrp")):
        for file in sorted(os.listdir(os.path.join(DATA, group))):
            if file.endswith(ext):
                (inst,) = read_instances(os.path.join(DATA, group, file))
                names[group].add(inst.name)
    assert names["tsplib"] == set(OPTIMA["tsplib"]) and len(names["tsplib"]) >= 6
    assert names["cvrplib"] == set(OPTIMA["cvrplib"]) and len(names["cvrplib"]) >= 5


BAD_FILES = [
    ("bad.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : EUC_2D\nNODE_COORD_SECTION\n1 0 0\n2 a 1\nEOF\n",
     r"bad.tsp:7: expected numbers in NODE_COORD_SECTION"),
    ("short.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nNODE_COORD_SECTION\n1 0 0\n2 1 1\nEOF\n",
     "DIMENSION is 3 but NODE_COORD_SECTION has 2 nodes"),
    ("one.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 1\nEDGE_WEIGHT_TYPE : EUC_2D\nNODE_COORD_SECTION\n1 0 0\nEOF\n",
     "1 node.*expected at least 2"),
    ("nan.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : EUC_2D\nNODE_COORD_SECTION\n1 0 0\n2 nan 1\nEOF\n",
     "node 2 has a non-finite coordinate"),
    ("geo.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : GEO\nNODE_COORD_SECTION\n1 0 0\n2 1 1\nEOF\n",
     "EDGE_WEIGHT_TYPE 'GEO' is not supported"),
    ("heavy.vrp", "NAME : x\nTYPE : CVRP\nDIMENSION : 3\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\nNODE_COORD_SECTION\n"
     "1 0 0\n2 1 1\n3 2 2\nDEMAND_SECTION\n1 0\n2 4\n3 12\nDEPOT_SECTION\n1\n-1\nEOF\n",
     "customer 3 has demand 12: expected 0..capacity 10"),
    ("nodepot.vrp", "NAME : x\nTYPE : CVRP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\nNODE_COORD_SECTION\n"
     "1 0 0\n2 1 1\nDEMAND_SECTION\n1 0\n2 4\nEOF\n", r"DEPOT_SECTION lists \[\]"),
    ("junk.tsp", "hello world\n", r"junk.tsp:1: expected a KEY : VALUE line"),
    ("nanid.tsp", "NAME : x\nTYPE : TSP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : EUC_2D\nNODE_COORD_SECTION\nnan 0 0\n2 1 1\nEOF\n",
     r"nanid.tsp:6: expected an integer node id first"),
    ("bigid.vrp", "NAME : x\nTYPE : CVRP\nDIMENSION : 2\nEDGE_WEIGHT_TYPE : EUC_2D\nCAPACITY : 10\nNODE_COORD_SECTION\n"
     "1 0 0\n2 1 1\nDEMAND_SECTION\n1 0\n2 4\nDEPOT_SECTION\ninf\n-1\nEOF\n", r"bigid.vrp:13: expected an integer node id"),
]  # fmt: skip


@pytest.mark.parametrize("name, text, message", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_instance_files_name_the_file_and_the_problem(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(InstanceError, match=message) as info:
        read_instances(str(tmp_path / name))
    assert name in str(info.value) or "node" in str(info.value)


def a_n32_k5_with(tmp_path, line):
    """A-n32-k5.vrp with one more header line after CAPACITY."""
    text = open(os.path.join(DATA, "cvrplib", "A-n32-k5.vrp")).read()
    text = text.replace("CAPACITY : 100\n", f"CAPACITY : 100\n{line}\n")
    assert line in text
    (tmp_path / "A-n32-k5.vrp").write_text(text)
    return str(tmp_path / "A-n32-k5.vrp")


@pytest.mark.parametrize("line", ["DISTANCE : 50", "SERVICE_TIME : 10", "VEHICLES : 5",
                                  "NODE_COORD_TYPE : THREED_COORDS", "MAX_ROUTE_LENGTH : 50"])  # fmt: skip
def test_header_keys_that_change_the_problem_are_refused_before_solving(tmp_path, monkeypatch, capsys, line):
    """A route-length limit, a fleet that can bind, 3-D nodes, a key the reader does not know: refused."""
    path = a_n32_k5_with(tmp_path, line)
    key = line.split(" :")[0]
    with pytest.raises(InstanceError, match=rf"A-n32-k5.vrp:7: ({key} .*not supported|header key {key} )"):
        read_instances(path)
    monkeypatch.setattr(solve_module, "solve_instances", lambda *a, **k: pytest.fail("solved a file it refuses"))
    ckpt = os.path.join(ROOT, "checkpoints", "kool", "cvrp_20", "epoch-99.pt")
    code, err = run_tool(solve_module, [ckpt, path], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and key in err, err


@pytest.mark.parametrize("line", ["DISPLAY_DATA_TYPE : COORD_DISPLAY", "VEHICLES : 31", "NODE_COORD_TYPE : TWOD_COORDS",
                                  "EDGE_WEIGHT_FORMAT : FUNCTION", "OPTIMAL : 784"])  # fmt: skip
def test_header_keys_that_change_nothing_are_read(tmp_path, line):
    """A note, a fleet of one vehicle per customer (it cannot bind), the default coordinate type."""
    (inst,) = read_instances(a_n32_k5_with(tmp_path, line))
    (shipped,) = read_instances(os.path.join(DATA, "cvrplib", "A-n32-k5.vrp"))
    assert np.array_equal(inst.coords, shipped.coords) and np.array_equal(inst.demand, shipped.demand)


@pytest.mark.parametrize("path", sorted(p for ext in (".tsp", ".vrp", ".pkl", ".npz")
                                        for p in glob.glob(os.path.join(DATA, "**", f"*{ext}"), recursive=True)),
                         ids=lambda p: os.path.relpath(p, DATA))  # fmt: skip
def test_every_shipped_data_file_reads(path):
    assert read_instances(path)


def test_bad_pickles_and_arrays(tmp_path):
    with open(tmp_path / "obj.pkl", "wb") as f:
        pickle.dump([np.zeros((5, 2))], f)  # numpy objects: refused, no class is ever built
    with pytest.raises(InstanceError, match="obj.pkl holds a Python object"):
        read_instances(str(tmp_path / "obj.pkl"))
    cvrp = [([0.5, 0.5], [[0.1, 0.1], [0.2, 0.2]], [5, 40], 30.0)]
    with open(tmp_path / "heavy.pkl", "wb") as f:
        pickle.dump(cvrp, f)
    with pytest.raises(InstanceError, match="heavy.pkl, instance 0: customer 2 has demand 40"):
        read_instances(str(tmp_path / "heavy.pkl"))
    np.savez(tmp_path / "nan.npz", locs=np.array([[[0.1, np.nan], [0.2, 0.3]]]))
    with pytest.raises(InstanceError, match="nan.npz, instance 0: node 0 has a non-finite coordinate"):
        read_instances(str(tmp_path / "nan.npz"))
    with open(tmp_path / "huge.pkl", "wb") as f:
        pickle.dump([[[10**400, 0], [0, 1]]], f)
    with pytest.raises(InstanceError, match="huge.pkl, instance 0: expected a list of"):
        read_instances(str(tmp_path / "huge.pkl"))
    bad_npz = {"locs": np.zeros(5)}, {"locs": np.zeros((3, 4, 2)), "demand": np.ones((3, 4)), "capacity": 9.0,
                                     "depot": np.zeros((2, 3))}  # fmt: skip
    for i, arrays in enumerate(bad_npz):
        np.savez(tmp_path / f"bad{i}.npz", **arrays)
        with pytest.raises(InstanceError, match=["'locs' must be", r"'depot' must have shape \(3, 2\)"][i]):
            read_instances(str(tmp_path / f"bad{i}.npz"))
    with pytest.raises(InstanceError, match="unknown extension '.csv'"):
        (tmp_path / "x.csv").write_text("1,2")
        read_instances(str(tmp_path / "x.csv"))


# -- solve and evaluate on files ----------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["greedy", "aug_multistart", "sample"])
def test_solve_writes_whole_tours_in_file_numbering_and_file_units(tmp_path, mode, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10")
    files = [os.path.join(DATA, "tsplib", "eil51.tsp"), os.path.join(DATA, "tsplib", "berlin52.tsp")]
    out = tmp_path / "sol.json"
    solve_module.main([ckpt, *files, "--mode", mode, "--num-samples", "4", "--num-starts", "5", "--out", str(out)])
    rows = json.loads(out.read_text())["instances"]
    assert [r["name"] for r in rows] == ["eil51", "berlin52"]
    for row, path in zip(rows, files):
        (inst,) = read_instances(path)
        assert sorted(row["tour"]) == sorted(inst.node_ids)  # a whole tour of the file's ids
        rows_of_tour = [inst.node_ids.index(node) for node in row["tour"]]
        assert row["cost"] == file_cost(inst, rows_of_tour) >= OPTIMA["tsplib"][inst.name]
        assert row["time_s"] > 0
    assert "mean cost" in capsys.readouterr().out


def test_solve_cvrp_routes_respect_the_file_capacity(tmp_path):
    ckpt = save_checkpoint(tmp_path / "best.pt", "cvrp10")
    path = os.path.join(DATA, "cvrplib", "A-n32-k5.vrp")
    out = tmp_path / "sol.json"
    solve_module.main([ckpt, path, "--mode", "aug", "--out", str(out)])
    (row,) = json.loads(out.read_text())["instances"]
    (inst,) = read_instances(path)
    served = [c for route in row["routes"] for c in route]
    assert sorted(served) == sorted(inst.node_ids[1:])
    demand_of = dict(zip(inst.node_ids, inst.demand))
    assert all(sum(demand_of[c] for c in route) <= inst.capacity for route in row["routes"])
    assert row["cost"] >= OPTIMA["cvrplib"]["A-n32-k5"]


def test_best_solutions_are_the_best_of_their_mode(tmp_path):
    policy = load_policy(save_checkpoint(tmp_path / "best.pt", "tsp10"))
    env = make_env("tsp12")
    instance = common.generate(env, 4, "cpu", torch.Generator().manual_seed(3))
    actions, cost = solve_module.best_solutions(policy, instance, "aug_multistart", 12, 0)
    assert torch.allclose(tour_cost(env, instance, actions[:, None])[:, 0], cost)
    assert torch.allclose(cost, evaluate_module.best_costs(policy, instance, "aug_multistart", 12, 0))
    greedy = solve_module.best_solutions(policy, instance, "greedy", 0, 0)[1]
    assert (cost <= greedy + 1e-6).all()


def test_passes_shrink_with_n_above_100_nodes():
    per_pass = solve_module.instances_per_pass
    sizes = (20, 100, 101, 200, 500, 1000)
    assert [per_pass(256, "greedy", n, 0, 1) for n in sizes] == [1024, 1024, 512, 512, 204, 102]
    assert per_pass(256, "aug", 50, 0, 1) == 128 and per_pass(256, "aug", 500, 0, 1) == 25
    assert per_pass(256, "sample", 5000, 0, 1280) == 1  # never none


def test_solve_keeps_the_candidate_cheapest_by_the_cost_it_reports():
    """TSPLIB rounds each edge: [0, 2, 1, 3] is shorter in the plane (11.21 < 11.62) but costs 12 > 11."""
    inst = FileInstance("t", "tsp", np.array([[5.0, 5.0], [3.0, 0.0], [3.0, 2.0], [5.0, 3.0]]), None, None,
                        [1, 2, 3, 4], "EUC_2D", "mem")  # fmt: skip
    candidates = torch.tensor([[[0, 2, 1, 3], [0, 1, 2, 3]]])  # (B, M, T): what a 2-start multistart returned

    class TwoTours:  # a policy whose multistart gives exactly these two tours
        env = make_env("tsp4")

        def greedy(self, instance, num_traj=1, multistart=False):
            return common.Decoded(candidates, None)

    assert [file_cost(inst, tour) for tour in candidates[0].tolist()] == [12, 11]
    (row,) = solve_module.solve_instances(TwoTours(), [inst], "multistart", num_starts=2)
    assert (row["cost"], row["tour"]) == (11, [1, 2, 3, 4])


def test_cvrp_multistart_passes_count_customers_not_the_depot(tmp_path, monkeypatch):
    """21 nodes = 20 customers = 20 starts: 4 x 10 trajectories hold 2 instances (21 starts would give 1)."""
    policy = load_policy(save_checkpoint(tmp_path / "best.pt", "cvrp10"))
    passes, best = [], solve_module.best_solutions
    spy = lambda p, batch, *a: passes.append(len(batch["locs"])) or best(p, batch, *a)  # noqa: E731
    monkeypatch.setattr(solve_module, "best_solutions", spy)
    solve_module.solve_instances(policy, random_instances("cvrp", 3, 21), "multistart", batch_size=10)
    assert passes == [2, 1]


def run_tool(module, argv, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [module.__name__, *argv])
    with pytest.raises(SystemExit) as stop:
        module.main()
    return stop.value.code, capsys.readouterr().err


def test_evaluate_on_another_size_and_on_tsplib_files(tmp_path, monkeypatch, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10")
    monkeypatch.setattr(sys, "argv", ["evaluate", ckpt, "--env", "tsp20", "--test-size", "16", "--json",
                                      "--modes", "greedy", "multistart"])  # fmt: skip
    evaluate_module.main()
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [(r["trained_on"], r["env"], r["trajectories"]) for r in rows] == [
        ("tsp10", "tsp20", 1),
        ("tsp10", "tsp20", 20),
    ]
    policy = load_policy(ckpt)
    data = common.kool_dataset(make_env("tsp20"), "test", 16)
    assert rows[0]["mean_cost"] == pytest.approx(common.evaluate(policy, data).double().mean().item(), abs=1e-5)
    # what a large-n study reads: the pass size and the process's peak memory (at least the model's bytes)
    assert [r["instances_per_pass"] for r in rows] == [1024, 1024 // 20]
    model_mib = sum(p.numel() * 4 for p in policy.parameters()) / 2**20
    assert all(model_mib < r["peak_memory_mib"] < 2**20 for r in rows)
    machine = common.machine_info()  # every row names the machine it was measured on
    assert all({key: r[key] for key in machine} == machine for r in rows)
    mine = str(tmp_path / "mine.tsp")  # a user's instance: no published optimum
    write_tsplib(mine, random_instances("tsp", 1, 30, scale=1000.0)[0]._replace(name="mine", distance="EUC_2D"))
    files = [os.path.join(DATA, "tsplib", f) for f in ("eil51.tsp", "st70.tsp")] + [mine]
    monkeypatch.setattr(sys, "argv", ["evaluate", ckpt, "--files", *files, "--modes", "greedy", "--json"])
    evaluate_module.main()
    *per_instance, summary = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert all({key: r[key] for key in machine} == machine for r in [*per_instance, summary])
    assert per_instance[-1]["optimum"] is None and (summary["instances"], summary["with_optimum"]) == (3, 2)
    per_instance = per_instance[:2]
    for row in per_instance:
        assert row["optimum"] == OPTIMA["tsplib"][row["name"]]
        assert row["gaps_percent"]["greedy"] == pytest.approx(100 * (row["costs"]["greedy"] / row["optimum"] - 1))
        assert 0 < row["seconds"]["greedy"] < 60
    assert summary["mean_gap_percent"]["greedy"] == pytest.approx(
        np.mean([r["gaps_percent"]["greedy"] for r in per_instance])
    )


def test_tools_refuse_bad_input_in_one_line(tmp_path, monkeypatch, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10")
    not_json = tmp_path / "ref.json"
    not_json.write_text("{ not json")
    ref_tsp10 = tmp_path / "ref10.json"
    ref_tsp10.write_text(json.dumps({"env": "tsp10", "costs": [3.0] * 20}))
    cases = [
        (evaluate_module, [ckpt, "--test-size", "20000"], "--test-size 20000 is invalid: expected 1..10000"),
        (evaluate_module, [str(not_json), "--test-size", "5"], "ref.json is not a checkpoint of the five scripts"),
        (evaluate_module, [ckpt, "--test-size", "5", "--reference", str(not_json)], "--reference .*ref.json: cannot read it"),
        (evaluate_module, [ckpt, "--env", "cvrp20"], "--env cvrp20 is not a TSP env"),
        (evaluate_module, [ckpt, "--env", "tsp12", "--reference", str(ref_tsp10)], "holds references for tsp10, not"),
        (evaluate_module, [ckpt, "--test-size", "abc"], "invalid int value: 'abc'"),
        (solve_module, [ckpt, os.path.join(DATA, "cvrplib", "A-n32-k5.vrp")], "TSP policy .* the files hold CVRP"),
        (solve_module, [ckpt, str(tmp_path / "missing.tsp")], "missing.tsp: no such file"),
        (solve_module, [ckpt, os.path.join(DATA, "tsplib", "eil51.tsp"), "--num-starts", "60"], "--num-starts 60 is invalid"),
    ]  # fmt: skip
    for module, argv, message in cases:
        code, err = run_tool(module, argv, monkeypatch, capsys)
        assert code == 2, (argv, err)
        assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
        assert re.search(message, err), (message, err)


# -- training: progress, seeds, --track --------------------------------------------------------------


def test_progress_prints_every_30_s_and_at_tenths_but_not_for_short_passes(monkeypatch, capsys):
    clock = [1000.0]
    monkeypatch.setattr(common.time, "time", lambda: clock[0])
    progress = Progress("epoch 3", 100, done=0, after=200)
    for i in range(1, 100):
        clock[0] += 1.0  # one second per batch: 10 batches (a tenth) = 10 s
        progress.update(i, 5.0 + 1 / i)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 9  # at 10, 20, ..., 90; never at the end (the epoch line follows)
    assert lines[0] == (
        "  epoch 3: batch 10/100, 1000 ms/batch, cost 5.1000, ETA 1m30s, 4m50s for the remaining epochs' batches"
    )
    fast = Progress("greedy", 100)
    for i in range(1, 100):
        clock[0] += 0.01
        fast.update(i, 1.0, unit="instance")
    slow = Progress("epoch 0", 1000)
    for i in range(1, 10):
        clock[0] += 20.0  # under a tenth in 30 s: the 30 s rule
        slow.update(i, 1.0)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[0].startswith("  epoch 0: batch 2/1000, 20000 ms/batch")  # 40 s apart


def test_training_prints_its_precision_and_refuses_out_of_range_seeds(tmp_path, monkeypatch):
    out, run_path = run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY, "--epochs", "1")
    start = next(line for line in out.splitlines() if line.startswith("run "))
    assert ": cpu, float32, " in start and "autocast None" not in out
    # the start says why auto is fp32 where bf16 would be faster
    assert ("--dtype auto is float32 on the CPU; this one has bf16 matrix units" in out) == common.bf16_matrix_units()
    instance = {"locs": torch.rand(3, 15, 2)}
    for name in ("best.pt", "last.pt"):  # a real run's checkpoints, used at another size
        with torch.inference_mode():
            check_tours(make_env("tsp15"), instance, load_policy(os.path.join(run_path, name)).greedy(instance).actions)
    for seed in ("-1", "1099511627776"):
        code, err = exit_in_process("pomo.py", "--run-dir", str(tmp_path), "--env", "tsp10", "--seed", seed)
        assert code == 2 and err == f"error: --seed {seed} is invalid: expected an integer in 0..4294967295\n"
    # bf16 is a CPU option of its own (no test switch), and its run's checkpoints load in float32
    monkeypatch.delenv("CPU_AUTOCAST_FOR_TESTS", raising=False)
    out, run_path = run_in_process(
        "grpo.py", tmp_path / "bf16", "--env", "tsp10", *TINY, "--epochs", "1", "--dtype", "bf16"
    )
    assert ": cpu, bfloat16 autocast, " in out.splitlines()[0]
    assert all(p.dtype == torch.float32 for p in load_policy(os.path.join(run_path, "best.pt")).parameters())


def test_bf16_without_bf16_matrix_units_says_it_is_emulated_with_a_measured_ratio(tmp_path, monkeypatch, capsys):
    import pomo

    monkeypatch.delenv("CPU_AUTOCAST_FOR_TESTS", raising=False)
    timed = []  # the dtypes the start timed, in order

    def fake_seconds(dtype, size):
        timed.append((dtype, size))
        return {torch.float32: 0.002, torch.bfloat16: 0.25}[dtype]

    monkeypatch.setattr(common, "matmul_seconds", fake_seconds)

    def start(units: bool, *flags):
        """parse_args of pomo.py on a CPU with or without bf16 units -> (autocast dtype, what it printed)."""
        monkeypatch.setattr(common, "bf16_matrix_units", lambda: units)
        monkeypatch.setattr(sys, "argv", ["pomo.py", "--run-dir", str(tmp_path), "--device", "cpu", *flags])
        _, run = common.parse_args(pomo.Args, "pomo.py")
        return run.amp_dtype, capsys.readouterr().out

    amp_dtype, out = start(False, "--dtype", "bf16")
    assert amp_dtype == torch.bfloat16  # the run goes on in bf16: its numerics may be what the user wants
    assert out == (
        "--dtype bf16: this CPU has no bf16 matrix units, so bf16 is emulated here: a 256x256 matmul takes "
        "125x as long as in fp32 (measured now); the run goes on\n"
    )
    assert sorted(timed, key=str) == [(torch.bfloat16, 256), (torch.float32, 256)]
    timed.clear()
    assert start(True, "--dtype", "bf16") == (torch.bfloat16, "") and timed == []  # units: no line, no timing
    # no units named (an older torch cannot name them) but bf16 measured fast: no line
    monkeypatch.setattr(
        common, "matmul_seconds", lambda dtype, size: {torch.float32: 0.002, torch.bfloat16: 0.001}[dtype]
    )
    assert start(False, "--dtype", "bf16") == (torch.bfloat16, "")
    monkeypatch.setattr(common, "matmul_seconds", fake_seconds)
    for units in (False, True):  # auto never picks bf16 on the CPU, units or not
        amp_dtype, out = start(units)
        assert amp_dtype is None and "emulated" not in out and timed == []
        assert common.resolve_device("cpu", "auto") == (torch.device("cpu"), None)
    assert start(False, "--dtype", "fp32") == (None, "")
    # the real timing: one small matmul's seconds, a fraction of a second
    assert all(0 < common.matmul_seconds(dtype, 256) < 1 for dtype in (torch.float32, torch.bfloat16))


def test_track_mirrors_tensorboard_to_wandb_when_asked(tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("wandb")
    fake.init = lambda **kwargs: calls.append(kwargs)
    monkeypatch.setitem(sys.modules, "wandb", fake)
    _, run_path = run_in_process("reinforce.py", tmp_path, "--env", "tsp10", *TINY, "--epochs", "1",
                                 "--bl-eval-size", "64", "--track", "--wandb-project-name", "p")  # fmt: skip
    (kwargs,) = calls
    assert kwargs["sync_tensorboard"] and kwargs["project"] == "p" and kwargs["name"] == os.path.basename(run_path)
    assert kwargs["config"]["track"] is True and kwargs["resume"] == "allow"
    monkeypatch.setitem(sys.modules, "wandb", None)  # not installed: import fails
    code, err = exit_in_process("grpo.py", "--run-dir", str(tmp_path), "--env", "tsp10", "--track")
    assert code == 2 and "--track needs Weights & Biases" in err and len(err.splitlines()) == 1


def test_the_five_scripts_and_tools_import_without_wandb(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed: any import of it fails
    for script in ("grpo.py", "p3o.py", "ppo.py", "reinforce.py", "pomo.py", "benchmarks/solve.py"):
        namespace = runpy.run_path(os.path.join(ROOT, script), run_name="imported")
        assert "Args" in namespace or "main" in namespace
