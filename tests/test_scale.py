"""Scaling out: the grid's parallel runner and its Slurm job array (the requeue path by hand)."""

import glob
import json
import os
import signal
import stat
import subprocess
import sys
import time

import pytest

from benchmarks import grid as grid_module
from tests.helpers import ROOT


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
    for line in ("#SBATCH --time=02:00:00", "#SBATCH --requeue", "#SBATCH --signal=B:TERM@120", "#SBATCH --gres=gpu:1"):
        assert line + "\n" in text
    assert "--only algo=pomo,grpo '--flags=--dtype fp32' --index \"$SLURM_ARRAY_TASK_ID\" &" in text
    assert 'scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"' in text and "trap requeue TERM" in text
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
                          capture_output=True, text=True, timeout=300)  # fmt: skip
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
    """The array task's shell as Slurm runs it: SIGTERM (what --signal=B:TERM@120 sends before the time
    limit) mid-run reaches the training script, which saves last.pt; the task calls scontrol requeue
    (a stand-in here records the call); the requeued task resumes and finishes the run."""
    root, script = str(tmp_path / "g"), str(tmp_path / "grid.sbatch")
    only = ["--only", "algo=pomo", "env=tsp10", "seed=42"]
    subprocess.run(grid_cmd("--root", root, *only, "--slurm", script, "--flags=--train-size 12800"), cwd=ROOT,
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
    task = subprocess.Popen(
        ["bash", script], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    deadline = time.time() + 120
    while not glob.glob(os.path.join(root, "*", "*", "last.pt")):  # written at the end of epoch 0 of 2
        assert time.time() < deadline and task.poll() is None, "the run ended before epoch 0 did"
        time.sleep(0.05)
    task.send_signal(signal.SIGTERM)
    output = task.communicate(timeout=120)[0]
    assert task.returncode == 0, output
    assert "SIGTERM received: stopping after this batch" in output and "requeueing 7_0" in output
    assert (tmp_path / "scontrol.calls").read_text() == "requeue 7_0\n"
    assert results(root) == {}  # stopped mid-run: last.pt, no result yet
    requeued = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert requeued.returncode == 0, requeued.stdout + requeued.stderr
    assert "--resume" in requeued.stdout and "resuming" in requeued.stdout
    (result,) = results(root).values()
    assert result["gradient_updates"] == 2 * 200  # 2 epochs of 12,800 / 64 batches, counted once across the stop
    finished = subprocess.run(["bash", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert finished.returncode == 0 and "done, skipped" in finished.stdout  # a requeue after the end does nothing


# -- the GPU check -------------------------------------------------------------------------------------


def test_gpu_check_records_every_step_skips_past_its_budget_and_keeps_errors(tmp_path, monkeypatch, capsys):
    from benchmarks import gpu_check

    clock = [0.0]
    monkeypatch.setattr(gpu_check.time, "time", lambda: clock[0])

    def fake_case(algo, env_name, opts, compile_encoder):
        clock[0] += 20.0  # each case takes 20 s of the budget
        if algo == "ppo" and env_name == "cvrp10":
            raise RuntimeError("out of memory")
        return {"algo": algo, "env": env_name, "compile": compile_encoder}

    monkeypatch.setattr(gpu_check, "throughput_case", fake_case)
    monkeypatch.setattr(gpu_check, "time_eval_and_encoder", lambda env_name, opts, device: (1000.0, 5.0))
    monkeypatch.setattr(gpu_check, "reinforce_epoch", lambda opts, rl4co, timeout_s: {"rl4co": rl4co})
    out = tmp_path / "check.json"
    monkeypatch.setattr(
        sys, "argv", ["gpu_check", "--smoke", "--device", "cpu", "--budget-s", "190", "--out", str(out)]
    )
    gpu_check.main()
    report = json.loads(out.read_text())
    assert report["machine"]["smoke"] and report["machine"]["device"] == "cpu"
    assert [(r["algo"], r["env"]) for r in report["throughput"]][:5] == [
        (a, "tsp10") for a in gpu_check.UPDATES_PER_BATCH
    ]
    assert len(report["throughput"]) == 9 and report["errors"] == ["ppo cvrp10: RuntimeError: out of memory"]
    assert report["greedy_eval"][0] == {
        "env": "tsp10",
        "greedy_eval_instances_per_s": 1000.0,
        "encoder_fwd_bwd_ms": 5.0,
    }
    assert report["reinforce_epoch"] == [] and "reinforce epoch tsp10" in report["skipped"]  # 10 x 20 s > 190 s
    assert sum("--compile" in s for s in report["skipped"]) == 10


@pytest.mark.slow
def test_gpu_check_runs_its_steps_at_toy_size_on_the_cpu(tmp_path):
    out = tmp_path / "check.json"
    proc = subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_check"), "--smoke", "--device", "cpu",
                           "--budget-s", "20", "--out", str(out)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert report["errors"] == [] and report["throughput"] and report["greedy_eval"]
    first = report["throughput"][0]
    assert first["algo"] == "reinforce" and first["ms_per_batch"] > 0 and first["peak_memory_mb"] > 0
