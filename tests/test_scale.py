"""Scaling out: the grid's parallel runner and its Slurm job array (the requeue path by hand)."""

import glob
import json
import os
import runpy
import signal
import stat
import subprocess
import sys
import time

import torch

import pytest

import common
from benchmarks import grid as grid_module
from tests.helpers import CEILING_S, ROOT, wait_for_line, wait_until


def grid_cmd(*flags):
    return [sys.executable, "-m", "benchmarks.grid", "--scale", "smoke", *flags]


def results(root):
    out = {}
    for path in glob.glob(os.path.join(root, "*", "*", "result.json")):
        with open(path) as f:
            out[path.split(os.sep)[-3]] = json.load(f)
    return out


def test_slurm_array_has_one_task_per_run_the_signal_and_the_requeue(tmp_path):
    script = tmp_path / "grid.sbatch"
    proc = subprocess.run(
        grid_cmd("--root", str(tmp_path / "g"), "--only", "algo=pomo,grpo", "--slurm", str(script),
                 "--slurm-time", "02:00:00", "--slurm-parallel", "3", "--flags=--dtype fp32"),
        cwd=ROOT, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    runs = grid_module.select(grid_module.grid("smoke"), ["algo=pomo,grpo"])
    text = script.read_text()
    assert f"#SBATCH --array=0-{len(runs) - 1}%3\n" in text and len(runs) == 9
    for line in ("#SBATCH --time=02:00:00", "#SBATCH --requeue", "#SBATCH --signal=B:USR1@120", "#SBATCH --gres=gpu:1"):
        assert line + "\n" in text
    assert "--only algo=pomo,grpo '--flags=--dtype fp32' --index \"$SLURM_ARRAY_TASK_ID\" &" in text
    assert 'scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"' in text and "trap requeue USR1" in text
    assert f"a job array of {len(runs)} tasks" in proc.stdout


def test_grid_index_refuses_a_task_outside_the_plan(tmp_path):
    proc = subprocess.run(grid_cmd("--root", str(tmp_path), "--index", "99"), cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.strip().endswith(
        "--index 99 is invalid: expected 0..21 (the plan has 22 runs)"
    )
    assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_grid_runs_two_at_a_time_from_a_queue_and_skips_them_after(tmp_path):
    root = str(tmp_path / "g")
    only = ["--only", "env=tsp10", "seed=42", "table=epoch-matched", "algo=pomo,reinforce,grpo"]
    proc = subprocess.run(grid_cmd("--root", root, "--jobs", "2", "--poll-s", "0.1", *only), cwd=ROOT,
                          capture_output=True, text=True, timeout=CEILING_S)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    started = [i for i, line in enumerate(lines) if ": started (process" in line]
    finished = [i for i, line in enumerate(lines) if line.endswith(": finished")]
    assert len(started) == len(finished) == 3
    assert started[1] < finished[0]  # the second run started before the first ended: two at a time
    done = results(root)
    assert sorted(done) == ["tsp10__grpo__s42__e2", "tsp10__pomo__s42__e2", "tsp10__reinforce__s42__e2"]
    assert all(r["gradient_updates"] == r["args"]["total_gradient_updates"] for r in done.values())
    for folder in done:  # each run's output is in a log in its folder
        (log,) = glob.glob(os.path.join(root, folder, "grid_*.log"))
        assert "test cost" in open(log).read()
    again = subprocess.run(grid_cmd("--root", root, "--jobs", "2", *only), cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0 and again.stdout.count("done, skipped") == 3


@pytest.mark.slow
def test_a_slurm_task_saves_requeues_and_resumes_to_completion(tmp_path):
    """The array task's shell as Slurm runs it. SIGUSR1 (what --signal=B:USR1@120 sends before the time
    limit) mid-run reaches the training script as SIGTERM: it saves last.pt, and the task calls scontrol
    requeue (a stand-in here records the call). The requeued task resumes; a SIGTERM (scancel) saves
    and stops it without a requeue; started again, it finishes the run with every update counted once."""
    root, script = str(tmp_path / "g"), str(tmp_path / "grid.sbatch")
    only = ["--only", "algo=pomo", "env=tsp10", "seed=42"]
    subprocess.run(grid_cmd("--root", root, *only, "--slurm", script, "--flags=--train-size 25600"), cwd=ROOT,
                   check=True, capture_output=True)  # fmt: skip
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "scontrol"
    fake.write_text(f'#!/bin/sh\necho "$@" >> {tmp_path}/scontrol.calls\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SLURM_ARRAY_JOB_ID": "7",
        "SLURM_ARRAY_TASK_ID": "0",
    }

    def start(n):
        log = open(tmp_path / f"start{n}.log", "w")
        return subprocess.Popen(["bash", script], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), log.name

    def wait_for(condition, task):  # progress-based: the task's log and run folder must keep changing
        wait_until(condition, task, root, str(tmp_path / "start1.log"), str(tmp_path / "start2.log"))

    task, log = start(1)
    wait_for(lambda: glob.glob(os.path.join(root, "*", "*", "last.pt")), task)  # the end of epoch 0 of 2
    task.send_signal(signal.SIGUSR1)
    assert task.wait(timeout=CEILING_S) == 0
    output = open(log).read()
    assert "SIGTERM received: stopping after this batch" in output and "requeueing 7_0" in output
    assert (tmp_path / "scontrol.calls").read_text() == "requeue 7_0\n"
    assert results(root) == {}  # stopped mid-run: last.pt, no result yet

    task, log = start(2)  # the requeued task resumes; then scancel's SIGTERM stops it for good
    # The resumed run's TensorBoard file: it opens right before the stop handlers are installed.
    wait_for(lambda: len(glob.glob(os.path.join(root, "*", "*", "events.out.tfevents.*"))) == 2, task)
    time.sleep(0.5)
    task.send_signal(signal.SIGTERM)
    assert task.wait(timeout=CEILING_S) == 143
    assert "stopped: saved" in open(log).read() and (tmp_path / "scontrol.calls").read_text() == "requeue 7_0\n"

    finished = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=CEILING_S)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert "--resume" in finished.stdout
    (result,) = results(root).values()
    assert result["gradient_updates"] == 2 * 400  # 2 epochs of 25,600 / 64 batches, counted once across the stops
    again = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=CEILING_S)
    assert again.returncode == 0 and "done, skipped" in again.stdout  # a requeue after the end does nothing


# -- the GPU check -------------------------------------------------------------------------------------


def test_gpu_check_records_every_step_skips_past_its_budget_and_keeps_errors(tmp_path, monkeypatch, capsys):
    from benchmarks import gpu_check

    clock, out, seen_in_file, timeouts = [0.0], tmp_path / "check.json", [], []
    monkeypatch.setattr(gpu_check.time, "time", lambda: clock[0])

    def fake_case(algo, env_name, opts, compile_encoder, timeout_s):
        seen_in_file.append(len(json.loads(out.read_text())["throughput"]))  # the JSON so far, on disk
        timeouts.append(timeout_s)
        clock[0] += 20.0  # each case takes 20 s of the budget
        if algo == "ppo" and env_name == "cvrp10":
            raise RuntimeError("out of memory")
        return {"algo": algo, "env": env_name, "compile": compile_encoder}

    def fake_epoch(opts, rl4co, timeout_s):
        clock[0] += 20.0
        return {"rl4co": rl4co}

    monkeypatch.setattr(gpu_check, "throughput_case", fake_case)
    monkeypatch.setattr(gpu_check, "greedy_eval", lambda env_name, opts, timeout_s: {"env": env_name})
    monkeypatch.setattr(gpu_check, "reinforce_epoch", fake_epoch)
    monkeypatch.setattr(
        sys, "argv", ["gpu_check", "--smoke", "--device", "cpu", "--budget-s", "210", "--out", str(out)]
    )
    gpu_check.main()
    report = json.loads(out.read_text())
    assert report["machine"]["smoke"] and report["machine"]["device"] == "cpu"
    assert {key: report["machine"][key] for key in common.machine_info()} == common.machine_info()
    # step 1: the five scripts on both envs, then greedy evaluation; the JSON grew after every case
    assert [(r["algo"], r["env"]) for r in report["throughput"]][:5] == [
        (a, "tsp10") for a in gpu_check.UPDATES_PER_BATCH
    ]
    assert len(report["throughput"]) == 9 and report["errors"] == ["ppo cvrp10: RuntimeError: out of memory"]
    assert seen_in_file == list(range(10)) and timeouts == [210.0 - 20 * i for i in range(10)]
    assert report["greedy_eval"] == [{"env": "tsp10"}, {"env": "cvrp10"}]
    # step 2: the first epoch starts at 200 s of 210; the second finds the budget spent
    assert report["reinforce_epoch"] == [{"rl4co": False}] and report["skipped"][0] == "reinforce epoch tsp10 --rl4co"
    assert sum("--compile" in s for s in report["skipped"]) == 10


def test_large_n_limits_rows_name_their_machine():
    measure = runpy.run_path(os.path.join(ROOT, "results", "large_n", "limits.py"), run_name="imported")["measure"]
    row = measure("greedy", 10)
    assert (row["kind"], row["n"], row["instances"]) == ("greedy", 10, 16) and row["seconds_per_instance"] > 0
    assert {key: row[key] for key in common.machine_info()} == common.machine_info()


@pytest.mark.slow
def test_gpu_check_killed_after_step_1_keeps_step_1_in_its_json(tmp_path):
    """A GPU window may end at any moment: SIGKILL once step 1 is done, and its numbers are on disk."""
    out = tmp_path / "check.json"
    proc = subprocess.Popen(
        ["bash", os.path.join(ROOT, "benchmarks", "gpu_check"), "--smoke", "--device", "cpu", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines = wait_for_line(proc, "step 1 done")
    proc.kill()  # bash execs python: this is gpu_check itself; its step-2 run dies with it (PDEATHSIG)
    proc.wait(timeout=CEILING_S)
    report = json.loads(out.read_text())
    assert report["errors"] == [], "".join(lines)
    assert [(r["algo"], r["env"]) for r in report["throughput"]] == [
        (a, e) for e in ("tsp10", "cvrp10") for a in ("reinforce", "pomo", "grpo", "p3o", "ppo")
    ]
    assert all(r["ms_per_batch"] > 0 and r["peak_memory_mb"] > 0 and r["dtype"] == "fp32" for r in report["throughput"])
    assert [r["env"] for r in report["greedy_eval"]] == ["tsp10", "cvrp10"]
    assert all(r["precision"] == "float32" and r["greedy_eval_instances_per_s"] > 0 for r in report["greedy_eval"])


@pytest.mark.slow
def test_gpu_checks_reinforce_epoch_step_runs_and_reads_its_result(tmp_path):
    import argparse

    from benchmarks import gpu_check

    opts = argparse.Namespace(device="cpu", dtype="fp32", epoch_env="tsp10")
    opts.epoch_flags = (
        "--n-layers 1 --train-size 128 --batch-size 64 --val-size 32 --test-size 32 --bl-eval-size 32".split()
    )
    row = gpu_check.reinforce_epoch(opts, rl4co=True, timeout_s=CEILING_S)
    assert row["rl4co"] and row["gradient_updates"] == 2 and row["epoch_line"].startswith("epoch 0:")
    assert row["val_cost"] > 0 and row["test_cost"] > 0 and row["train_wall_time_s"] > 0
    with pytest.raises(TimeoutError, match="killed after 1 s"):
        gpu_check.reinforce_epoch(opts, rl4co=False, timeout_s=1.0)


# -- data parallel: torchrun, gloo on the CPU -----------------------------------------------------------


def _gradient_setup(normalization):
    from common import AttentionModel, generate, make_env

    torch.manual_seed(0)
    env = make_env("tsp10")
    policy = AttentionModel(env, embed_dim=32, n_layers=2, n_heads=4, normalization=normalization)
    instance = generate(env, 8, "cpu", torch.Generator().manual_seed(1))
    with torch.no_grad():
        actions = policy.sample(instance, 4, multistart=True, need_log_likelihood=False).actions  # (8, 4, 10)
    return policy, instance, actions


def _pomo_gradients(policy, instance, actions):
    from common import backward_and_clip, tour_cost
    from pomo import pomo_loss

    scored = policy.score(instance, actions, multistart=True)
    loss, _ = pomo_loss(tour_cost(policy.env, instance, actions), scored.log_likelihood)
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.0)
    backward_and_clip(loss, policy.parameters(), optimizer, torch.amp.GradScaler("cpu", enabled=False), 1e9)
    return [p.grad.clone() for p in policy.parameters()]


def _rank_gradients(rank, world, init_file, normalization, out):
    import torch.distributed as dist

    from common import index_instances

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    policy, instance, actions = _gradient_setup(normalization)
    rows = slice(rank * 8 // world, (rank + 1) * 8 // world)  # this rank's shard, as common.shard takes it
    grads = _pomo_gradients(policy, index_instances(instance, rows), actions[rows])
    torch.save(grads, f"{out}.{rank}")
    dist.destroy_process_group()


@pytest.mark.parametrize("normalization", ["instance", "batch"])
def test_the_averaged_gradient_of_two_ranks_is_the_single_process_gradient(tmp_path, normalization):
    """Each rank scores its half of the batch; backward_and_clip averages the gradients over the ranks.
    With instance norm that is exactly the one-process gradient of the whole batch (the loss is a mean
    over equal halves). Batch norm normalizes over each rank's half: close, not equal (docs/scale-out.md)."""
    import torch.multiprocessing as mp

    out = str(tmp_path / "grads")
    mp.spawn(_rank_gradients, args=(2, str(tmp_path / "init"), normalization, out), nprocs=2)
    rank0, rank1 = torch.load(f"{out}.0"), torch.load(f"{out}.1")
    single = _pomo_gradients(*_gradient_setup(normalization))
    assert all(torch.equal(a, b) for a, b in zip(rank0, rank1))  # every rank takes the same step
    gap = max((a - b).abs().max().item() for a, b in zip(rank0, single))
    scale = max(b.abs().max().item() for b in single)
    if normalization == "instance":
        assert gap <= 1e-6 * max(scale, 1.0)
    else:
        assert gap > 1e-4 * scale  # per-rank batch statistics change the gradient


def torchrun(*flags, timeout=CEILING_S):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *flags]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.slow
@pytest.mark.parametrize("script", ["grpo.py", "reinforce.py"])
def test_a_two_rank_run_counts_and_resumes_like_a_one_rank_run(tmp_path, script):
    tiny = ["--env", "tsp10", "--n-layers", "2", "--embed-dim", "32", "--n-heads", "4", "--batch-size", "64",
            "--train-size", "256", "--val-size", "64", "--test-size", "64", "--device", "cpu"]  # fmt: skip
    if script == "reinforce.py":
        tiny += ["--bl-eval-size", "64"]
    first = torchrun(script, *tiny, "--epochs", "1", "--run-dir", str(tmp_path / "two"))
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert first.stdout.count("test cost") == 1  # rank 0 alone prints
    (run_path,) = glob.glob(str(tmp_path / "two" / "*"))
    resumed = torchrun(script, "--resume", run_path, "--epochs", "2")
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    one = subprocess.run([sys.executable, script, *tiny, "--epochs", "2", "--run-dir", str(tmp_path / "one")],
                         cwd=ROOT, capture_output=True, text=True, timeout=CEILING_S)  # fmt: skip
    assert one.returncode == 0, one.stderr
    (one_path,) = glob.glob(str(tmp_path / "one" / "*"))
    with open(os.path.join(run_path, "result.json")) as f:
        two_ranks = json.load(f)
    with open(os.path.join(one_path, "result.json")) as f:
        one_rank = json.load(f)
    planned = 2 * 4 * (8 if script == "grpo.py" else 1)  # 2 epochs x 4 batches x updates per batch
    assert two_ranks["gradient_updates"] == one_rank["gradient_updates"] == planned  # counted once
    assert two_ranks["instances"] == one_rank["instances"] == 2 * 256
    assert two_ranks["args"]["total_gradient_updates"] == planned
    if script == "reinforce.py":  # the baseline's t-test set was scored on both ranks and gathered whole
        baseline = torch.load(os.path.join(run_path, "last.pt"), weights_only=True)["baseline"]
        assert baseline["eval_costs"].shape == (64,) and len(baseline["eval_set"]["locs"]) == 64


def test_torchrun_refuses_a_batch_that_does_not_split_evenly(tmp_path):
    proc = torchrun("pomo.py", "--env", "tsp10", "--batch-size", "63", "--device", "cpu", "--run-dir", str(tmp_path))
    assert proc.returncode != 0 and "expected every batch to be a multiple of 2" in proc.stderr
