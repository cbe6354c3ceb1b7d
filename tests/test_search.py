"""Beam search (benchmarks/beam.py) and the beam modes of benchmarks.solve and benchmarks.evaluate."""

import glob
import itertools
import json
import os

import pytest
import torch

from benchmarks import solve as solve_module
from benchmarks.beam import beam_search, top_k_lowest_index_first
from benchmarks.checkpoints import load_policy
from common import check_tours, generate, kool_dataset, make_env
from tests.helpers import ROOT
from tests.test_use import DATA, save_checkpoint

KOOL = os.path.join(ROOT, "checkpoints", "kool")


@pytest.mark.parametrize("name", ["tsp_20", "cvrp_20"])
def test_width_1_is_greedy_and_width_16_gives_valid_beams_best_first(name):
    policy = load_policy(os.path.join(KOOL, name, "epoch-99.pt"))
    instance = kool_dataset(policy.env, "test", 64)
    with torch.inference_mode():
        greedy = policy.greedy(instance).actions  # (B, 1, T)
        one, wide = beam_search(policy, instance, 1), beam_search(policy, instance, 16)
    steps = min(greedy.shape[-1], one.actions.shape[-1])  # CVRP: trailing depot steps may differ in number
    assert torch.equal(one.actions[..., :steps], greedy[..., :steps]) and (greedy[..., steps:] == 0).all()
    check_tours(policy.env, instance, wide.actions)  # every beam is a valid solution
    # No cost order against greedy: the greedy prefix can fall out of the K most likely partial tours,
    # so a wide beam can end above greedy's cost on some instance.
    assert (wide.log_likelihood[:, :-1] >= wide.log_likelihood[:, 1:]).all()  # best first


def test_equal_scores_go_to_the_lower_index_as_greedys_argmax():
    inf = float("inf")
    scores = torch.tensor([[1.0, 3.0, 3.0, 2.0, 3.0, -inf], [-inf, 0.0, 5.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    picks = {k: top_k_lowest_index_first(scores, k)[1].tolist() for k in (1, 2, 3, 4)}
    assert picks == {1: [[1], [2]], 2: [[1, 2], [2, 1]], 3: [[1, 2, 4], [2, 1, 3]], 4: [[1, 2, 4, 3], [2, 1, 3, 4]]}
    many = torch.randint(0, 4, (200, 48), generator=torch.Generator().manual_seed(0)).double()  # ties everywhere
    for k in (1, 5, 16):
        values, index = top_k_lowest_index_first(many, k)
        expected = many.sort(dim=-1, descending=True, stable=True)
        assert torch.equal(values, expected.values[:, :k]) and torch.equal(index, expected.indices[:, :k])


def test_a_beam_as_wide_as_every_tour_returns_the_k_most_likely_tours_in_order(tmp_path):
    policy = load_policy(save_checkpoint(tmp_path / "best.pt", "tsp10"))
    env = make_env("tsp5")
    instance = generate(env, 2, "cpu", torch.Generator().manual_seed(0))
    tours = torch.tensor(list(itertools.permutations(range(5))))  # all 120 tours
    with torch.inference_mode():
        every = policy.score(instance, tours.expand(2, -1, -1)).log_likelihood  # (2, 120)
        out = beam_search(policy, instance, 120)
        rescored = policy.score(instance, out.actions).log_likelihood
    assert torch.allclose(out.log_likelihood, every.sort(dim=1, descending=True).values, atol=1e-5)
    assert torch.allclose(out.log_likelihood, rescored, atol=1e-5)  # the scores are the tours' log-likelihoods


def solve_json(tmp_path, ckpt, files, *options):
    """benchmarks.solve's --out JSON for these files and options, run in-process."""
    out = tmp_path / "solve.json"
    solve_module.main([ckpt, *files, *options, "--out", str(out)])
    return json.loads(out.read_text())


def solutions(run):
    return [(row["cost"], row.get("tour", row.get("routes"))) for row in run["instances"]]


@pytest.mark.parametrize("name, file", [("tsp_20", "tsplib/eil51.tsp"), ("cvrp_20", "cvrplib/A-n32-k5.vrp")])
def test_solve_passes_the_beam_width_on_and_width_1_is_greedy(tmp_path, name, file):
    """--beam-width reaches the search: width 1 is greedy (aug_beam: aug) exactly, and the JSON says 1."""
    ckpt, path = os.path.join(KOOL, name, "epoch-99.pt"), os.path.join(DATA, file)
    for beam, plain in (("beam", "greedy"), ("aug_beam", "aug")):
        one = solve_json(tmp_path, ckpt, [path], "--mode", beam, "--beam-width", "1")
        reference = solve_json(tmp_path, ckpt, [path], "--mode", plain)
        assert (one["mode"], one["beam_width"]) == (beam, 1) and "beam_width" not in reference
        assert solutions(one) == solutions(reference)


def shipped_checkpoints():
    ours = sorted(glob.glob(os.path.join(ROOT, "checkpoints", "*", "best.pt")))
    return ours + sorted(glob.glob(os.path.join(KOOL, "*", "epoch-99.pt")))


@pytest.mark.slow
@pytest.mark.parametrize("ckpt", shipped_checkpoints(), ids=lambda p: os.path.relpath(p, ROOT))
def test_beam_width_1_is_greedy_on_every_stored_file_with_every_shipped_checkpoint(tmp_path, ckpt):
    problem = "cvrp" if "cvrp" in os.path.relpath(ckpt, ROOT) else "tsp"
    files = sorted(glob.glob(os.path.join(DATA, "*", "*.vrp" if problem == "cvrp" else "*.tsp")))
    assert len(files) >= {"tsp": 19, "cvrp": 10}[problem]
    greedy = solve_json(tmp_path, ckpt, files, "--mode", "greedy")
    one = solve_json(tmp_path, ckpt, files, "--mode", "beam", "--beam-width", "1")
    assert [row["name"] for row in one["instances"]] == [row["name"] for row in greedy["instances"]]
    assert solutions(one) == solutions(greedy)


def test_plot_without_matplotlib_is_one_line_before_solving(tmp_path, monkeypatch, capsys):
    import sys

    from tests.test_use import run_tool

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    monkeypatch.setattr(solve_module, "solve_instances", lambda *a, **k: pytest.fail("solved before refusing --plot"))
    ckpt = os.path.join(KOOL, "tsp_20", "epoch-99.pt")
    code, err = run_tool(solve_module, [ckpt, os.path.join(DATA, "tsplib", "eil51.tsp"), "--plot", str(tmp_path / "p.png")],
                         monkeypatch, capsys)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--plot needs matplotlib, which is not installed: pip install matplotlib" in err


def test_plot_draws_ours_and_the_stored_optimum(tmp_path):
    pytest.importorskip("matplotlib")
    for ckpt, path in ((os.path.join(KOOL, "tsp_20", "epoch-99.pt"), os.path.join(DATA, "tsplib", "eil51.tsp")),
                       (os.path.join(KOOL, "cvrp_20", "epoch-99.pt"), os.path.join(DATA, "cvrplib", "A-n32-k5.vrp"))):  # fmt: skip
        png = tmp_path / "p.png"
        solve_module.main([ckpt, path, "--plot", str(png)])
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        (inst,) = __import__("benchmarks.instances", fromlist=["read_instances"]).read_instances(path)
        rows, cost = solve_module.stored_optimum(inst)
        assert cost == {"eil51": 426, "A-n32-k5": 784}[inst.name]
