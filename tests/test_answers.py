"""Real answers on users' own data: no overloaded route, no partial tour, no silent scaling trap, costs
printed as they are, standard solution files, and Kool et al.'s pretrained models."""

import json
import os
import pickle
import subprocess
import sys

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
    check_routes,
    file_cost,
    read_instances,
    read_sol,
    read_tour,
    sol_actions,
    write_npz,
    write_sol,
    write_tour,
    write_tsplib,
)
from common import check_instance, check_tours, evaluate, init_state, kool_dataset, make_env, step_state
from tests.helpers import ROOT
from tests.test_use import DATA, OPTIMA, run_tool, save_checkpoint

KOOL = os.path.join(ROOT, "checkpoints", "kool")


def cvrp_file(path, capacity, demands, seed=0, scale=100.0):
    """A CVRPLIB .vrp with the depot as node 1 and the given customer demands (ints or decimals)."""
    coords = np.random.default_rng(seed).uniform(size=(len(demands) + 1, 2)) * scale
    inst = FileInstance("t", "cvrp", coords, np.array([0.0, *demands]), float(capacity),
                        list(range(1, len(demands) + 2)), "EUC_2D", str(path))  # fmt: skip
    write_tsplib(str(path), inst)
    return str(path)


def exact_loads(row, inst):
    demand_of = dict(zip(inst.node_ids, inst.demand.tolist()))
    return [sum(demand_of[c] for c in route) for route in row["routes"]]


# -- 1. CVRP routes never over capacity ------------------------------------------------------------------


@pytest.mark.parametrize(
    "capacity, demands",
    [
        (1_000_000, [500_002 + i for i in range(8)]),  # any two together are 1,000,004 or more
        (24_000, [12_000.1] * 6),  # decimal demands: two are 24,000.2
        (100_000, [50_000, 50_000, 50_001, 49_999, 1, 33_333, 33_333, 33_334]),  # exact fills allowed
    ],
)
def test_solve_never_overloads_a_route_whatever_the_capacity(tmp_path, capacity, demands):
    ckpt = save_checkpoint(tmp_path / "best.pt", "cvrp10")
    path = cvrp_file(tmp_path / "big.vrp", capacity, demands)
    out = tmp_path / "sol.json"
    for mode in ("greedy", "sample", "aug"):
        solve_module.main([ckpt, path, "--mode", mode, "--num-samples", "64", "--out", str(out)])
        (row,) = json.loads(out.read_text())["instances"]
        (inst,) = read_instances(path)
        assert all(load <= capacity for load in exact_loads(row, inst)), (mode, exact_loads(row, inst))
        assert sorted(c for route in row["routes"] for c in route) == inst.node_ids[1:]


def test_the_mask_is_exact_for_large_integer_capacities_in_float32_too():
    # float32 demands d/Q carry their rounding; the load adds up in float64: 2 x 500,004 > 1,000,000.
    env = make_env("cvrp3")
    instance = {"locs": torch.rand(1, 4, 2), "demand": torch.tensor([[0.0, 500_004, 500_004, 499_996]]) / 1e6}
    state = step_state(env, instance, init_state(env, instance, 1), torch.tensor([[1]]))
    assert state.feasible[0, 0].tolist() == [True, False, False, True]  # 500,004 + 499,996 fills it exactly


def test_exact_fills_of_demands_no_decimal_writes_exactly_are_accepted(tmp_path):
    # A dict pickle with demands already divided by the capacity (k / 30): 7/30 + 23/30 reads
    # 1.00000000000000004 in exact decimals of the floats, and is still a full, feasible route.
    with open(tmp_path / "d.pkl", "wb") as f:
        pickle.dump([{"depot": [0.5, 0.5], "loc": [[0.1, 0.1], [0.9, 0.9]], "demand": [7 / 30, 23 / 30]}], f)
    (inst,) = read_instances(str(tmp_path / "d.pkl"))
    check_routes(inst, [1, 2, 0])


def test_check_routes_refuses_an_overload_in_the_files_units(tmp_path):
    (inst,) = read_instances(cvrp_file(tmp_path / "d.vrp", 24_000, [12_000.1, 12_000.1, 11_999.9]))
    check_routes(inst, [1, 3, 0, 2])  # 12,000.1 + 11,999.9 = 24,000 exactly: feasible
    with pytest.raises(InstanceError, match=r"the route \[2, 3\] carries 24000.2, more than the capacity 24000"):
        check_routes(inst, [1, 2, 0, 3])


def test_an_overloaded_route_is_refused_not_printed(tmp_path, monkeypatch, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "cvrp10")
    path = cvrp_file(tmp_path / "x.vrp", 1_000_000, [500_002] * 4)
    original = solve_module.best_solutions

    def overloading(policy, instance, *args):  # a mask that let two customers share a vehicle
        actions, cost = original(policy, instance, *args)
        return torch.tensor([[1, 2, 0, 3, 0, 4, 0, 0]]), cost

    monkeypatch.setattr(solve_module, "best_solutions", overloading)
    code, err = run_tool(solve_module, [ckpt, path], monkeypatch, capsys)
    assert code == 2 and "instance t: the route [2, 3] carries 1000004, more than the capacity 1000000" in err
    assert "| t |" not in capsys.readouterr().out


# -- 2. No partial solution from the Python API -------------------------------------------------------------


def test_the_policy_refuses_instances_it_cannot_solve_whole(tmp_path):
    policy = load_policy(save_checkpoint(tmp_path / "best.pt", "cvrp10"))
    env, locs = policy.env, torch.rand(2, 6, 2)
    raw = torch.tensor([[0.0, 3, 9, 1, 4, 2]] * 2)  # demands not divided by the capacity
    cases = [
        ({"locs": locs, "demand": raw}, "customer 1 has demand 3: expected demands divided by the vehicle capacity"),
        ({"locs": locs, "demand": raw / 8}, "customer 2 has demand 1.125"),  # one customer above the capacity
        ({"locs": torch.full((2, 6, 2), float("nan")), "demand": raw / 30}, "node 0 has a non-finite coordinate"),
        ({"locs": locs, "demand": (raw / 30).half()}, "'demand' must be float32 or float64"),
    ]
    for instance, message in cases:
        with pytest.raises(ValueError, match=message):
            check_instance(env, instance)
        with pytest.raises(ValueError, match=message):
            policy.greedy(instance)


def test_the_policy_takes_float64_input(tmp_path):
    for name in ("tsp10", "cvrp10"):
        policy = load_policy(save_checkpoint(tmp_path / f"{name}.pt", name))
        instance = {"locs": torch.rand(3, 11, 2, dtype=torch.float64)}  # torch.from_numpy gives float64
        if name == "cvrp10":
            instance["demand"] = torch.cat([torch.zeros(3, 1), torch.randint(1, 10, (3, 10)) / 30.0], 1).double()
        else:
            instance["locs"] = instance["locs"][:, :10]
        with torch.inference_mode():
            as_float32 = policy.greedy({key: value.float() for key, value in instance.items()}).actions
            actions = policy.greedy(instance).actions
        check_tours(policy.env, instance, actions)
        assert torch.equal(actions, as_float32)


# -- 3. Every instance into the unit square by its bounding box ----------------------------------------------


def test_a_shrunken_file_gets_the_same_tours_as_the_original(tmp_path):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10", seed=1)
    rng = np.random.default_rng(0)
    original = [FileInstance(f"i{k}", "tsp", rng.uniform(size=(20, 2)), None, None, list(range(20)), "float", "m")
                for k in range(8)]  # fmt: skip
    shrunken = [inst._replace(coords=inst.coords * 0.01) for inst in original]
    write_npz(str(tmp_path / "a.npz"), original)
    write_npz(str(tmp_path / "b.npz"), shrunken)
    runs = {}
    for name, flags in (("a", []), ("b", []), ("b_as_is", ["--no-rescale"])):
        out = tmp_path / f"{name}.json"
        solve_module.main([ckpt, str(tmp_path / f"{name[0]}.npz"), "--out", str(out), *flags])
        runs[name] = json.loads(out.read_text())["instances"]
    assert [r["tour"] for r in runs["a"]] == [r["tour"] for r in runs["b"]]
    assert [r["cost"] for r in runs["b"]] == pytest.approx([0.01 * r["cost"] for r in runs["a"]])
    assert runs["b"][0]["scale"]["factor"] == pytest.approx(100 * runs["a"][0]["scale"]["factor"])
    assert runs["b_as_is"][0]["scale"] == {"offset": [0.0, 0.0], "factor": 1.0}
    assert [r["tour"] for r in runs["b_as_is"]] != [r["tour"] for r in runs["b"]]


# -- 4. Printed costs are the costs ------------------------------------------------------------------------


def test_printed_costs_are_exact_integers_or_have_enough_digits(tmp_path, monkeypatch, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10")
    coords = np.random.default_rng(0).uniform(size=(12, 2)) * 1e7
    write_tsplib(
        str(tmp_path / "big.tsp"), FileInstance("big", "tsp", coords, None, None, list(range(1, 13)), "EUC_2D", "")
    )
    solve_module.main([ckpt, str(tmp_path / "big.tsp"), "--out", str(tmp_path / "s.json")])
    (row,) = json.loads((tmp_path / "s.json").read_text())["instances"]
    assert isinstance(row["cost"], int) and f"| big | 12 | {row['cost']} |" in capsys.readouterr().out
    with open(tmp_path / "kool.pkl", "wb") as f:
        pickle.dump(np.random.default_rng(1).uniform(size=(2, 10, 2)).tolist(), f)
    monkeypatch.setattr(sys, "argv", ["evaluate", ckpt, "--files", str(tmp_path / "kool.pkl"), "--modes", "greedy"])
    evaluate_module.main()
    out = capsys.readouterr().out
    line = next(line for line in out.splitlines() if line.startswith("| kool[0]"))
    cost = float(line.split("|")[4].split()[0])
    assert 0 < cost < 10 and len(line.split("|")[4].split()[0]) > 4  # 3.76521..., not "4"
    assert "(-)" in line and "nan" not in out  # no optimum known: a dash


# -- 5. Traps: each works or is one line -----------------------------------------------------------------


def test_kool_style_dict_pickles_are_read(tmp_path):
    rng = np.random.default_rng(0)
    dicts = [{"depot": rng.uniform(size=2).tolist(), "loc": rng.uniform(size=(5, 2)).tolist(),
              "demand": (rng.integers(1, 10, 5) / 20).tolist()} for _ in range(3)]  # fmt: skip
    arrays = {"locs": rng.uniform(size=(2, 6, 2)).tolist()}
    for name, data in (("d.pkl", dicts), ("a.pkl", arrays), ("t.pkl", [{"locs": x} for x in arrays["locs"]])):
        with open(tmp_path / name, "wb") as f:
            pickle.dump(data, f)
    cvrp = read_instances(str(tmp_path / "d.pkl"))
    assert len(cvrp) == 3 and cvrp[0].capacity == 1.0 and np.allclose(cvrp[0].demand[1:], dicts[0]["demand"])
    assert [len(i.coords) for i in read_instances(str(tmp_path / "a.pkl"))] == [6, 6]
    assert np.array_equal(read_instances(str(tmp_path / "t.pkl"))[1].coords, np.array(arrays["locs"][1]))


def test_traps_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", "tsp10")
    eil51 = os.path.join(DATA, "tsplib", "eil51.tsp")
    huge = np.array([[1e200, 0.0], [0.0, 1e200], [-1e200, 5.0]])
    write_tsplib(str(tmp_path / "huge.tsp"), FileInstance("huge", "tsp", huge, None, None, [1, 2, 3], "EUC_2D", ""))
    np.savez(tmp_path / "empty.npz", locs=np.zeros((0, 5, 2)))
    monkeypatch.setattr(solve_module, "solve_instances", lambda *a, **k: pytest.fail("solved before checking --out"))
    cases = [
        ([ckpt, eil51, "--device", "cuda"], "--device cuda was asked for but CUDA is not available here"),
        ([ckpt, eil51, "--out", str(tmp_path / "no" / "dir" / "s.json")], "--out .*s.json: cannot write it"),
        ([ckpt, eil51, "--write-solutions", str(tmp_path / "best.pt")], "--write-solutions .*: cannot write there"),
        ([ckpt, str(tmp_path / "huge.tsp")], r"node 1 has a coordinate \[1e\+200, 0.0\] beyond \+-1e\+100"),
        ([ckpt, str(tmp_path / "empty.npz")], "empty.npz: 'locs' holds no instances"),
    ]
    for argv, message in cases:
        code, err = run_tool(solve_module, argv, monkeypatch, capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert __import__("re").search(message, err), (message, err)


@pytest.mark.parametrize("tool", ["solve", "evaluate"])
def test_running_a_tool_as_a_file_says_how_to_run_it(tool):
    proc = subprocess.run([sys.executable, f"benchmarks/{tool}.py", "x"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    assert (
        proc.stderr.strip()
        == f"error: run this tool from the repository root as a module: python -m benchmarks.{tool} ..."
    )


# -- solution files -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["berlin52", "eil51", "kroA100", "ch130"])
def test_stored_optimal_tours_round_trip(tmp_path, name):
    tour = read_tour(os.path.join(DATA, "tsplib", f"{name}.opt.tour"))
    write_tour(str(tmp_path / "t.tour"), f"{name}.tour", tour, "a comment")
    assert read_tour(str(tmp_path / "t.tour")) == tour
    (inst,) = read_instances(os.path.join(DATA, "tsplib", f"{name}.tsp"))
    assert file_cost(inst, [inst.node_ids.index(node) for node in tour]) == OPTIMA["tsplib"][name]


def test_stored_optimal_sol_round_trips(tmp_path):
    routes, cost = read_sol(os.path.join(DATA, "cvrplib", "A-n32-k5.sol"))
    write_sol(str(tmp_path / "s.sol"), routes, cost)
    assert read_sol(str(tmp_path / "s.sol")) == (routes, cost) and cost == 784
    (inst,) = read_instances(os.path.join(DATA, "cvrplib", "A-n32-k5.vrp"))
    check_routes(inst, sol_actions(routes))
    assert file_cost(inst, sol_actions(routes)) == cost
    assert (tmp_path / "s.sol").read_text().splitlines()[-1] == "Cost 784"


@pytest.mark.parametrize("env_name, files", [("tsp10", ["tsplib/eil51.tsp", "tsplib/berlin52.tsp"]),
                                             ("cvrp10", ["cvrplib/A-n32-k5.vrp", "cvrplib/A-n33-k5.vrp"])])  # fmt: skip
def test_solve_writes_solution_files_that_our_readers_read_back(tmp_path, env_name, files):
    ckpt = save_checkpoint(tmp_path / "best.pt", env_name)
    paths = [os.path.join(DATA, f) for f in files]
    solve_module.main([ckpt, *paths, "--write-solutions", str(tmp_path / "sols"), "--out", str(tmp_path / "s.json")])
    written = json.loads((tmp_path / "s.json").read_text())
    rows = written["instances"]
    assert written["machine"] == common.machine_info("cpu")  # its per-instance seconds name their machine
    for path, row in zip(paths, rows):
        (inst,) = read_instances(path)
        if env_name == "tsp10":
            tour = read_tour(str(tmp_path / "sols" / f"{inst.name}.tour"))
            assert tour == row["tour"] and file_cost(inst, [inst.node_ids.index(n) for n in tour]) == row["cost"]
        else:
            routes, cost = read_sol(str(tmp_path / "sols" / f"{inst.name}.sol"))
            assert cost == row["cost"] == file_cost(inst, sol_actions(routes))
            assert [[c + 1 for c in route] for route in routes] == row["routes"]  # CVRPLIB: node id - 1
            check_routes(inst, sol_actions(routes))


# -- Kool et al.'s pretrained models ------------------------------------------------------------------------


@pytest.mark.parametrize("name, published", [("tsp_20", 3.85), ("cvrp_20", 6.40)])
def test_kools_pretrained_models_give_kools_published_greedy_costs(name, published):
    policy = load_policy(os.path.join(KOOL, name, "epoch-99.pt"))
    assert policy.env.name == name.replace("_", "") and len(policy.encoder.layers) == 3
    cost = evaluate(policy, kool_dataset(policy.env, "test", 1000), 500).mean().item()
    assert abs(cost / published - 1) < 0.005, cost


def test_kools_models_solve_files_through_the_tools(tmp_path):
    out = tmp_path / "s.json"
    solve_module.main([os.path.join(KOOL, "cvrp_50", "epoch-99.pt"), os.path.join(DATA, "cvrplib", "A-n32-k5.vrp"),
                       "--out", str(out)])  # fmt: skip
    (row,) = json.loads(out.read_text())["instances"]
    assert OPTIMA["cvrplib"]["A-n32-k5"] <= row["cost"] < 1.2 * OPTIMA["cvrplib"]["A-n32-k5"]
