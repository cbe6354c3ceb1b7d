"""The non-training scripts: inference modes and gaps, the experiment grid, the report."""

import glob
import importlib.util
import json
import math
import os
import subprocess
import sys

import pytest
import torch
from torch.utils.tensorboard import SummaryWriter

import common
from benchmarks import grid as grid_module
from benchmarks import report as report_module
from benchmarks.evaluate import best_costs, gap_percent
from benchmarks.report import main as report_main
from common import AttentionModel, check_tours, dihedral8, evaluate, generate, make_env, tour_cost
from helpers import CEILING_S, ROOT, TINY, hold_lock, run_in_process


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_dihedral8_gives_8_distinct_cost_preserving_instances(name):
    env = make_env(name)
    inst = generate(env, 3, "cpu", torch.Generator().manual_seed(0))
    aug = dihedral8(inst)
    assert aug["locs"].shape == (24, env.num_nodes, 2)
    copies = aug["locs"].view(8, 3, env.num_nodes, 2)
    for i in range(8):
        for j in range(i):
            assert not torch.allclose(copies[i], copies[j])
    assert torch.equal(copies[0], inst["locs"])  # the identity comes first
    assert 0 <= aug["locs"].min() and aug["locs"].max() <= 1
    tours = torch.stack([torch.randperm(env.num_loc) + (env.problem == "cvrp") for _ in range(3)])[:, None]  # (3, 1, n)
    if env.problem == "cvrp":  # a depot return after every customer keeps any order feasible
        tours = torch.stack([tours, torch.zeros_like(tours)], dim=-1).flatten(-2)
    check_tours(env, inst, tours)
    cost = tour_cost(env, inst, tours)
    for i in range(8):
        part = {k: v.view(8, 3, *v.shape[1:])[i] for k, v in aug.items()}
        assert torch.allclose(tour_cost(env, part, tours), cost, atol=1e-5)
    if env.problem == "cvrp":
        assert torch.equal(aug["demand"].view(8, 3, -1)[5], inst["demand"])


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_inference_modes(name):
    env = make_env(name)
    inst = generate(env, 6, "cpu", torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    policy = AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4).eval()
    with torch.no_grad():
        starts = policy.greedy(inst, num_traj=env.num_loc, multistart=True).actions
        single = policy.greedy(inst).actions
    multistart = best_costs(policy, inst, "multistart", env.num_loc, 0)
    assert torch.allclose(multistart, tour_cost(env, inst, starts).min(1).values)
    assert torch.allclose(best_costs(policy, inst, "greedy", 0, 0), tour_cost(env, inst, single)[:, 0])
    aug_multistart = best_costs(policy, inst, "aug_multistart", 4, 0)
    sample = best_costs(policy, inst, "sample", 0, 8)
    assert aug_multistart.shape == sample.shape == (6,)
    assert (best_costs(policy, inst, "aug", 0, 0) > 0).all()


def test_gap_against_published_and_per_instance_references():
    gap, against = gap_percent(7.76 * 1.05, "tsp100", 10_000, None)
    assert gap == pytest.approx(5.0) and against == "Concorde mean 7.76"
    assert "approximate on 100 of 10000" in gap_percent(8.0, "tsp100", 100, None)[1]
    gap, against = gap_percent(2.2, "tsp10", 2, torch.tensor([2.0, 2.0, 9.0], dtype=torch.float64))
    assert gap == pytest.approx(10.0) and against == "per-instance reference"


@pytest.mark.slow
def test_evaluate_script_on_a_checkpoint(tmp_path):
    _, run_path = run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY)
    reference = tmp_path / "ref.json"
    reference.write_text(json.dumps({"costs": [1.0] * 64}))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.evaluate",
            os.path.join(run_path, "best.pt"),
            "--test-size",
            "64",
            "--num-samples",
            "4",
            "--beam-width",
            "3",
            "--reference",
            str(reference),
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=CEILING_S,
    )
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["mode"] for r in rows] == ["greedy", "multistart", "aug", "aug_multistart", "sample", "beam", "aug_beam"]
    assert [r["trajectories"] for r in rows] == [1, 10, 8, 80, 4, 3, 24]
    for row in rows:
        assert row["gap_percent"] == pytest.approx(100 * (row["mean_cost"] - 1.0))
    # The script's greedy equals the training run's test evaluation on the same instances.
    with open(os.path.join(run_path, "result.json")) as f:
        assert json.load(f)["test_cost_single"] == pytest.approx(rows[0]["mean_cost"], abs=1e-5)


# -- the grid ---------------------------------------------------------------------------------


def test_grid_composition_and_filters():
    runs = grid_module.grid("paper")
    assert len(runs) == 44
    assert sum(r.table == "epoch-matched" and r.epochs == 100 for r in runs) == 40
    assert {(r.algo, r.env, r.epochs) for r in runs if r.table == "update-matched"} == {
        ("pomo", "tsp100", 800),
        ("reinforce", "tsp100", 800),
        ("pomo", "cvrp100", 800),
        ("reinforce", "cvrp100", 800),
    }
    assert len(grid_module.select(runs, ["algo=grpo,pomo", "env=tsp100"])) == 5  # 2 + 2 seeds, POMO 800
    assert {r.env for r in grid_module.grid("cpu")} == {"tsp20", "cvrp20"}
    more = grid_module.select(grid_module.grid("cpu", (7, 1)), ["table=epoch-matched", "algo=grpo", "env=tsp20"])
    assert [(r.seed, r.epochs) for r in more] == [(7, 5), (1, 5)]  # other seeds, the same runs
    with pytest.raises(SystemExit, match="--only 'colour=red' is invalid"):
        grid_module.select(runs, ["colour=red"])


@pytest.mark.slow
def test_grid_skips_finished_runs_and_resumes_interrupted_ones(tmp_path):
    root = str(tmp_path)
    done, cut, new = grid_module.grid("cpu")[:3]
    os.makedirs(os.path.join(grid_module.run_dir(root, done), "tsp20__x__1"))
    with open(os.path.join(grid_module.run_dir(root, done), "tsp20__x__1", "result.json"), "w") as f:
        f.write("{}")
    interrupted = os.path.join(grid_module.run_dir(root, cut), "tsp20__y__2")
    os.makedirs(interrupted)
    open(os.path.join(interrupted, "last.pt"), "w").close()
    assert grid_module.status(root, done)[0] == "done" and grid_module.command(root, done, "cpu") is None
    assert grid_module.command(root, cut, "cpu")[2:4] == ["--resume", interrupted]
    fresh = grid_module.command(root, new, "cpu")
    assert fresh[1].endswith(f"{new.algo}.py") and ["--run-dir", grid_module.run_dir(root, new)] == fresh[-10:-8]
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.grid",
            "--scale",
            "cpu",
            "--root",
            root,
            "--dry-run",
            "--only",
            "env=tsp20",
            "algo=reinforce",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    lines = proc.stdout.splitlines()
    assert (
        len(lines) == 3
        and "done, skipped" in lines[0]
        and "--resume" in lines[1]
        and "--seed 42 --epochs 40" in lines[2]
    )


# -- the report -------------------------------------------------------------------------------


def fake_run(
    root, algo, env, seed, epochs, test_cost, best_epoch, updates_per_epoch, val, seconds_per_epoch=3600.0, **result
):
    path = os.path.join(root, f"{env}__{algo}__s{seed}__e{epochs}", f"{env}__{algo}__{seed}__1")
    os.makedirs(path)
    args = {"epochs": epochs, "rl4co": result.pop("rl4co", False)}
    with open(os.path.join(path, "result.json"), "w") as f:
        json.dump(
            {
                "env": env,
                "algorithm": algo,
                "seed": seed,
                "best_epoch": best_epoch,
                "best_val_cost": min(val),
                "test_cost": test_cost,
                "gradient_updates": updates_per_epoch * epochs,
                "instances": 1,
                "wall_time_s": 1.0,
                "args": args,
                **result,
            },
            f,
        )
    writer = SummaryWriter(path)
    for epoch, cost in enumerate(val):
        writer.add_scalar("val/cost", cost, epoch)
        writer.add_scalar("val/cost_vs_updates", cost, updates_per_epoch * (epoch + 1))
        writer.add_scalar("charts/wall_time_s", seconds_per_epoch * (epoch + 1), epoch)
    writer.close()


def test_report_tables_hold_the_numbers_put_in(tmp_path, monkeypatch, capsys):
    root = str(tmp_path / "grid")
    fake_run(root, "grpo", "tsp20", 42, 4, 4.0, 3, 80, [5.0, 4.6, 4.3, 4.1])
    fake_run(root, "grpo", "tsp20", 123, 4, 4.2, 2, 80, [5.2, 4.7, 4.4, 4.5])
    fake_run(root, "pomo", "tsp20", 42, 4, 4.5, 3, 10, [6.0, 5.0, 4.8, 4.6], 1800.0, test_cost_single=4.9)
    fake_run(root, "pomo", "tsp20", 123, 4, 4.7, 3, 10, [6.2, 5.1, 4.9, 4.8], 1800.0, test_cost_single=5.1)
    fake_run(root, "reinforce", "tsp20", 42, 4, 5.5, 0, 10, [5.6, 6.0, 7.0, 8.0])
    fake_run(root, "pomo", "tsp20", 42, 32, 4.05, 30, 10, [5.0] * 32)
    monkeypatch.setattr(sys, "argv", ["report", root])
    report_main()
    report = open(os.path.join(root, "report.md")).read()
    assert "Table 1: test cost at 4 epochs" in report
    assert "| grpo | **4.100 ± 0.141** |" in report  # mean and sample std of 4.0 and 4.2, the column's best
    assert "Configuration: the textbook defaults (all 6 runs without --rl4co)." in report
    assert "| pomo (best of G starts)¹ | 4.600 ± 0.141 |" in report and "| reinforce | 5.500 (1 seed) |" in report
    assert "| pomo (single start)¹ | 5.000 ± 0.141 |" in report and "¹ POMO's `test_cost` is the best of" in report
    assert "| *Concorde / LKH-3 (Kool et al. 2019)* | 3.84 |" in report
    assert "| ~8x | pomo | 32 | 4.050 (1 seed) |" in report
    # POMO made 40 updates in 4 epochs; GRPO's log is closest at 80 updates (epoch 0): 5.0 and 5.2.
    assert "| ~1x | grpo | matched | 5.100 ± 0.141 (val, epoch 0, 80 updates) |" in report
    assert (
        "| tsp20 | grpo | 2-3/4 | 4.100 ± 0.141 |" in report
        and "| tsp20 | reinforce | 0/4 | 5.500 (1 seed) |" in report
    )
    # Table 4: POMO's 4 epochs took 2 h, the shortest; GRPO (1 h per epoch) had finished 0, 1 and 2 epochs by
    # 0.5, 1 and 2 h: no value yet, then the best of epoch 0 (mean of 5.0 and 5.2), then of epochs 0-1.
    assert "| tsp20 | pomo | 4 | 120.0 | 6.100 | 5.050 | 4.700 |" in report
    assert "| tsp20 | grpo | 4 | 240.0 | – | 5.100 | 4.650 |" in report
    assert "on more than one machine or thread count (or not recorded)" in report  # fake runs record none
    # --stdout prints the same text and writes nothing (the docs test regenerates results/cpu/report.md so)
    os.remove(os.path.join(root, "report.md"))
    monkeypatch.setattr(sys, "argv", ["report", root, "--stdout"])
    capsys.readouterr()
    report_main()
    assert capsys.readouterr().out == report and not os.path.exists(os.path.join(root, "report.md"))


def test_report_names_the_machine_of_its_times_or_warns():
    machine = {"cpu": "Xeon", "gpu": None, "threads": 1}
    runs = [{"machine": machine}, {"machine": dict(machine)}]
    assert report_module.machines(runs) == "on Xeon, 1 thread(s) per run"
    assert report_module.machines(runs + [{"machine": {**machine, "threads": 2}}]).startswith("on more than one")
    assert report_module.machines([{"machine": {**machine, "gpu": "H100"}}]) == "on H100, 1 thread(s) per run"


def test_matched_epoch_rule_takes_the_first_epoch_with_at_least_the_target_updates():
    # The paper's tsp100 case: 100 POMO epochs x 391 batches = 39,100 updates; GRPO makes 3,128 per epoch, so
    # epochs 11 (37,536) and 12 (40,664) are equally far. The rule picks 12, as the paper reads it.
    updates = [(3128 * (e + 1), 20.0 - e) for e in range(20)]
    assert report_module.matched_epoch(updates, list(range(20)), 100 * 391) == (8.0, 12, 40664)
    assert report_module.matched_epoch(updates, list(range(20)), 3128) == (20.0, 0, 3128)  # exact hit
    assert report_module.matched_epoch(updates[:3], [0, 1, 2], 10**6)[1] == 2  # never reached: the last


def test_report_names_the_configuration_of_its_runs(tmp_path):
    runs = [{"args": {"rl4co": True}}, {"args": {"rl4co": True}}]
    assert "the paper's RL4CO setup (all 2 runs with --rl4co" in report_module.configuration(runs)
    assert "MIXED, 2 of 3 runs with --rl4co" in report_module.configuration(runs + [{"args": {}}])


@pytest.mark.slow
def test_grid_rl4co_passes_the_flag_and_keeps_a_root_of_its_own(tmp_path):
    run = grid_module.grid("cpu")[0]
    assert "--rl4co" in grid_module.command(str(tmp_path), run, "cpu", rl4co=True)
    assert "--rl4co" not in grid_module.command(str(tmp_path), run, "cpu")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.grid",
            "--scale",
            "cpu",
            "--rl4co",
            "--dry-run",
            "--only",
            "env=tsp20",
            "algo=grpo",
            "seed=42",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert "--run-dir runs/grid_cpu_rl4co/" in proc.stdout and "--rl4co" in proc.stdout


@pytest.mark.parametrize("env, package", [("tsp10", "elkai"), ("cvrp10", "hygese")])
def test_reference_solver_writes_a_cache_the_evaluator_reads(tmp_path, env, package):
    pytest.importorskip(package)  # optional packages, not requirements
    out = str(tmp_path / "ref.json")
    for size in (3, 5):  # the second call extends the cache
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "benchmarks.reference_solver",
                "--env",
                env,
                "--size",
                str(size),
                "--out",
                out,
                "--time-limit",
                "0.2",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=CEILING_S,
        )
        assert proc.returncode == 0, proc.stderr
    with open(out) as f:
        costs = json.load(f)["costs"]
    assert len(costs) == 5
    # Near-optimal: no worse than the greedy of an untrained policy, and a sane tour length.
    from common import kool_dataset

    data = kool_dataset(make_env(env), "test", 5)
    torch.manual_seed(0)
    policy = AttentionModel(make_env(env), embed_dim=32, n_layers=1, n_heads=4).eval()
    untrained = best_costs(policy, data, "greedy", 0, 0)
    assert (torch.tensor(costs) <= untrained + 1e-4).all()


def test_report_puts_the_papers_values_beside_ours(tmp_path, monkeypatch):
    root = str(tmp_path / "grid")
    fake_run(root, "grpo", "tsp50", 42, 100, 5.90, 99, 3128, [6.0, 5.9])
    fake_run(root, "grpo", "tsp50", 123, 100, 5.92, 98, 3128, [6.1, 5.95])
    fake_run(root, "pomo", "tsp100", 42, 100, 8.50, 97, 391, [9.0, 8.6])
    monkeypatch.setattr(sys, "argv", ["report", root])
    report_main()
    report = open(os.path.join(root, "report.md")).read()
    assert "| method | tsp50 paper | tsp50 ours - paper | tsp100 paper | tsp100 ours - paper |" in report
    assert "| grpo | 5.81 ± 0.00 | +0.100 | 8.20 ± 0.07 | – |" in report  # mean(5.90, 5.92) - 5.81
    assert "| pomo | 5.90 ± 0.00 | – | 8.48 ± 0.01 | +0.020 |" in report
    assert "The paper's Table 3 (TSP-100)" in report


@pytest.mark.parametrize("name", ["tsp10", "cvrp10"])
def test_rl4co_with_our_weights_decodes_our_greedy_tours(name):
    # Runs where rl4co is installed (see benchmarks/vs_rl4co.py); skipped elsewhere, as in CI.
    pytest.importorskip("rl4co")
    from benchmarks.vs_rl4co import as_our_instances, rl4co_env_for, rl4co_policy_like

    rl4co_env = rl4co_env_for(name)
    torch.manual_seed(0)
    policy = AttentionModel(make_env(name), n_layers=2).eval()
    theirs = rl4co_policy_like(policy, rl4co_env)
    td = rl4co_env.reset(rl4co_env.generator(batch_size=[32]))
    data = as_our_instances([td])
    with torch.inference_mode():
        their_cost = -theirs(td.clone(), rl4co_env, phase="test", decode_type="greedy")["reward"]
    assert torch.allclose(evaluate(policy, data, 32), their_cost, atol=1e-4)


def test_compare_runs_tabulates_each_epochs_validation_and_training_cost(tmp_path):
    from benchmarks.compare_runs import epoch_curves

    _, run_path = run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY)
    with open(os.path.join(run_path, "result.json")) as f:
        result = json.load(f)
    rows = epoch_curves(run_path)
    assert [r[0] for r in rows] == [0, 1] and [r[3] for r in rows] == [4, 8]  # epochs, updates by their end
    assert min(r[1] for r in rows) == pytest.approx(result["best_val_cost"])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.compare_runs",
            run_path,
            run_path,
            "--labels",
            "a",
            "b",
            "--out",
            str(tmp_path / "out"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    table = open(tmp_path / "out" / "curves.md").read()
    assert proc.returncode == 0 and f"| 1 | {rows[1][1]:.3f} ({rows[1][2]:.2f}) | {rows[1][1]:.3f}" in table


def test_grid_and_report_treat_a_locked_run_folder_as_running(tmp_path, capsys):
    root = str(tmp_path)
    run = grid_module.grid("cpu")[0]
    folder = os.path.join(grid_module.run_dir(root, run), "tsp20__x__1")
    os.makedirs(folder)
    open(os.path.join(folder, "last.pt"), "w").close()
    fake_run(root, "grpo", "tsp20", 7, 4, 3.9, 3, 10, [4.0, 3.9])  # a finished run, extended with --resume
    extended = glob.glob(os.path.join(root, "tsp20__grpo__s7__e4", "*"))[0]
    holders = [hold_lock(folder), hold_lock(extended)]
    try:
        assert grid_module.status(root, run) == ("running", folder) and grid_module.command(root, run, "cpu") is None
        assert [r["path"] for r in report_module.load_runs(root)] == []
        assert f"skipped {extended}: running (process {holders[1].pid})" in capsys.readouterr().err
    finally:
        for holder in holders:
            holder.kill()
            holder.wait()
    assert grid_module.status(root, run) == ("resume", folder)  # killed: the lock is gone, the run resumes
    assert [r["path"] for r in report_module.load_runs(root)] == [extended]


def test_roofline_and_precision_gap_tools_run(monkeypatch, capsys):
    from benchmarks import precision_gap, roofline

    monkeypatch.setattr(sys, "argv", ["roofline", "--env", "tsp10", "--batch-size", "8", "--repeats", "1"])
    roofline.main()
    out = capsys.readouterr().out
    assert "GFLOP counted" in out and "fp32: batch" in out and "bf16: batch" in out
    machine = f"on {common.machine_info()['cpu']}, torch {torch.__version__}"  # what the numbers were measured on
    assert f"tsp10, batch 8, {machine}, {torch.get_num_threads()} threads" in out
    ckpt = os.path.join(ROOT, "checkpoints", "kool", "tsp_20", "epoch-99.pt")
    # on a CPU without bf16 units its default is fp16, not an emulated bf16
    monkeypatch.setattr(common, "bf16_matrix_units", lambda: False)
    monkeypatch.setattr(common, "matmul_seconds", lambda dtype, size: 0.01 if dtype == torch.float32 else 0.5)
    monkeypatch.setattr(sys, "argv", ["precision_gap", ckpt, "--instances", "16", "--samples", "2"])
    precision_gap.main()
    (line,) = capsys.readouterr().out.splitlines()
    assert "fp16 sampler vs fp32 scorer, 32 trajectories: |delta log pi| mean" in line and line.endswith(machine)
    # bf16 named there: the run says it is emulated (a fake timing) and goes on
    monkeypatch.setattr(sys, "argv", ["precision_gap", ckpt, "--instances", "16", "--samples", "2", "--dtype", "bf16"])
    precision_gap.main()
    first, line = capsys.readouterr().out.splitlines()
    assert first.startswith("--dtype bf16: this CPU has no bf16 matrix units") and "takes 50x as long" in first
    assert "bf16 sampler vs fp32 scorer, 32 trajectories: |delta log pi| mean" in line and line.endswith(machine)
    # with bf16 units, the default is bf16
    monkeypatch.setattr(common, "bf16_matrix_units", lambda: True)
    monkeypatch.setattr(sys, "argv", ["precision_gap", ckpt, "--instances", "16", "--samples", "2"])
    precision_gap.main()
    (line,) = capsys.readouterr().out.splitlines()
    assert "bf16 sampler vs fp32 scorer" in line


def test_machine_info_names_the_cpu_from_proc_cpuinfo_or_platform(tmp_path, monkeypatch):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7763 64-Core Processor\n")
    info = common.machine_info(cpuinfo=str(cpuinfo))
    assert info == {
        "cpu": "AMD EPYC 7763 64-Core Processor",
        "gpu": None,  # a CPU measurement
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
    }
    monkeypatch.setattr(common.platform, "processor", lambda: "arm")
    cpuinfo.write_text("processor\t: 0\nCPU part\t: 0xd0c\n")  # an ARM cpuinfo has no model name
    assert common.machine_info(cpuinfo=str(cpuinfo))["cpu"] == "arm"
    assert common.machine_info(cpuinfo=str(tmp_path / "missing"))["cpu"] == "arm"  # macOS, Windows
    monkeypatch.setattr(common.platform, "processor", lambda: "")
    monkeypatch.setattr(common.platform, "machine", lambda: "")
    assert common.machine_info(cpuinfo=str(tmp_path / "missing"))["cpu"] == "unknown"


def test_throughput_rows_name_their_machine(monkeypatch, capsys):
    from benchmarks import throughput

    argv = "--eval-only --envs tsp10 --n-layers 1 --batch-size 8 --eval-size 16 --warmup 1 --device cpu"
    monkeypatch.setattr(sys, "argv", ["throughput", *argv.split()])
    throughput.main()
    (row,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert row["env"] == "tsp10" and row["greedy_eval_instances_per_s"] > 0 and row["device"] == "cpu"
    assert {key: row[key] for key in common.machine_info()} == common.machine_info()


def test_grpo_vs_p3o_pairs_seeds_with_a_t_interval():
    path = os.path.join(ROOT, "results", "grpo_vs_p3o", "table.py")
    spec = importlib.util.spec_from_file_location("grpo_vs_p3o_table", path)
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    mean, half = table.paired_interval([-1.0, -2.0, -3.0])  # sd 1, n 3: t(2) = 4.303
    assert mean == -2.0 and half == pytest.approx(4.303 / math.sqrt(3))
    assert table.verdict(mean, half, 3) == "not distinguishable with 3 seeds"  # -2 +- 2.48 holds 0
    mean, half = table.paired_interval([-1.0, -1.1, -0.9, -1.0, -1.0])
    assert table.verdict(mean, half, 5) == "GRPO lower" and table.verdict(-mean, half, 5) == "P3O lower"
    assert table.verdict(*table.paired_interval([0.5]), 1) == "not distinguishable with 1 seeds"
