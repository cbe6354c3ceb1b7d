"""Long runs survive interruption, bad input gets a clear answer, numbers are reproducible."""

import errno
import glob
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import types
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import common
from benchmarks.checkpoints import run_folder_holder
from helpers import CEILING_S, ROOT, TINY, exit_in_process, hold_lock, read_run, run_in_process, run_script

SCRIPTS = ["reinforce.py", "pomo.py", "grpo.py", "p3o.py", "ppo.py"]
# 3 epochs of 10 batches: long enough for a signal sent after epoch 0 to land inside the run.
RESUME_FLAGS = [
    "--env",
    "tsp10",
    "--n-layers",
    "1",
    "--embed-dim",
    "16",
    "--n-heads",
    "4",
    "--batch-size",
    "16",
    "--train-size",
    "160",
    "--epochs",
    "3",
    "--val-size",
    "32",
    "--test-size",
    "32",
    "--eval-batch-size",
    "32",
]


def extra(script):
    return ["--bl-eval-size", "32"] if script == "reinforce.py" else []


def costs(run_path):
    with open(os.path.join(run_path, "result.json")) as f:
        result = json.load(f)
    return {k: result[k] for k in ("test_cost", "best_val_cost", "best_epoch", "gradient_updates", "instances")}


def start_and_stop_after_epoch_0(script, run_dir, how):
    """Start a run, send `how` once it has printed epoch 0, wait; return (process, run folder)."""
    proc = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, script), "--run-dir", str(run_dir), *RESUME_FLAGS, *extra(script)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("epoch 0:"):
            proc.send_signal(how)
            break
    lines += proc.stdout.readlines()
    proc.wait(timeout=CEILING_S)
    runs = [os.path.join(run_dir, d) for d in os.listdir(run_dir)]
    return proc.returncode, "".join(lines), runs[0]


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_sigterm_then_resume_equals_an_uninterrupted_run(tmp_path, script):
    _, full = run_in_process(script, tmp_path / "full", *RESUME_FLAGS, *extra(script))
    code, output, cut = start_and_stop_after_epoch_0(script, tmp_path / "cut", signal.SIGTERM)
    assert code == 128 + signal.SIGTERM, output
    assert f"continue with: python {script} --resume {cut}" in output
    assert not os.path.exists(os.path.join(cut, "result.json"))
    stopped = torch.load(os.path.join(cut, "last.pt"), weights_only=True)
    assert stopped["loop"]["epoch"] == 1 and 0 < stopped["loop"]["batch"] <= 10  # stopped inside epoch 1
    proc, _ = run_script(script, tmp_path / "unused", "--resume", cut)
    assert "resuming" in proc.stdout
    assert costs(cut) == costs(full)
    _, scalars, _, _ = read_run(cut)
    # TensorBoard holds each batch once, on the same run: steps strictly increase.
    steps = [step for step, _ in scalars["charts/cost"]]
    assert steps == list(range(16, 16 * 30 + 1, 16))


@pytest.mark.slow
@pytest.mark.parametrize("script", ["reinforce.py"])
def test_sigkill_then_resume_from_the_epoch_checkpoint(tmp_path, script):
    _, full = run_in_process(script, tmp_path / "full", *RESUME_FLAGS, *extra(script))
    code, _, cut = start_and_stop_after_epoch_0(script, tmp_path / "cut", signal.SIGKILL)
    assert code == -signal.SIGKILL
    assert torch.load(os.path.join(cut, "last.pt"), weights_only=True)["loop"]["epoch"] >= 1
    run_script(script, tmp_path / "unused", "--resume", cut)
    assert costs(cut) == costs(full)


@pytest.mark.slow
def test_sigint_stops_with_a_resume_hint(tmp_path):
    code, output, cut = start_and_stop_after_epoch_0("pomo.py", tmp_path, signal.SIGINT)
    assert code == 128 + signal.SIGINT and "SIGINT received" in output and "--resume" in output
    assert os.path.exists(os.path.join(cut, "last.pt"))


def test_resume_can_extend_a_finished_run(tmp_path):
    _, run_path = run_in_process("pomo.py", tmp_path, *TINY)
    run_in_process("pomo.py", tmp_path, "--resume", run_path, "--epochs", "3")
    result, scalars, _, last = read_run(run_path)
    assert result["gradient_updates"] == 12 and last["loop"]["epoch"] == 3
    assert [step for step, _ in scalars["val/cost"]] == [0, 1, 2]


# -- a resume on other hardware: another precision, a random state that cannot move ---------------


def planned_and_taken(run_path):
    result = read_run(run_path)[0]
    return result["args"]["total_gradient_updates"], result["gradient_updates"] + result["scaler_skips"]


def test_the_lr_milestones_schedule_continues_on_resume(tmp_path):
    # RL4CO's experiment configs: MultiStepLR stepped per epoch. Epoch 0 at lr, epochs >= 1 at lr x 0.5,
    # epochs >= 2 at lr x 0.25, also when epochs 1 and 2 run in a resumed process.
    flags = ["--lr", "1e-3", "--lr-milestones", "1", "2", "--lr-gamma", "0.5", "--weight-decay", "1e-6"]
    _, run_path = run_in_process("pomo.py", tmp_path, *TINY, "--epochs", "1", *flags)
    run_in_process("pomo.py", tmp_path, "--resume", run_path, "--epochs", "3", "--weight-decay", "1e-5")
    result, scalars, _, last = read_run(run_path)
    per_batch = [v for _, v in scalars["charts/learning_rate"]]  # 4 batches per epoch
    assert per_batch == pytest.approx([1e-3] * 4 + [5e-4] * 4 + [2.5e-4] * 4)
    assert result["args"]["lr_milestones"] == [1, 2] and result["args"]["weight_decay"] == 1e-5
    assert last["optimizer"]["param_groups"][0]["weight_decay"] == 1e-5  # not the saved optimizer's 1e-6
    code, err = exit_in_process("pomo.py", "--run-dir", str(tmp_path), *TINY, "--lr-milestones", "5", "3")
    assert code == 2 and "--lr-milestones 5 3 / --lr-gamma 0.1 are invalid: expected increasing epochs" in err


def test_an_fp32_run_resumes_under_fp16_with_a_fresh_grad_scaler(tmp_path, monkeypatch):
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    _, run_path = run_in_process("grpo.py", tmp_path, *TINY, "--epochs", "1", "--device", "cpu", "--dtype", "fp32")
    assert torch.load(os.path.join(run_path, "last.pt"), weights_only=True)["scaler"] == {}
    out, _ = run_in_process("grpo.py", tmp_path, "--resume", run_path, "--epochs", "2", "--dtype", "fp16")
    assert "resume on cpu, float16 autocast, 1 rank(s) (saved on cpu, float32, 1 rank(s); " in out
    assert "the GradScaler starts at scale 65536 (saved without fp16)" in out
    planned, taken = planned_and_taken(run_path)
    assert planned == taken == 2 * 4 * 8  # 2 epochs of 4 batches, 8 updates each: taken or an fp16 skip
    last = torch.load(os.path.join(run_path, "last.pt"), weights_only=True)
    assert last["scaler"]["scale"] > 0 and last["hardware"]["precision"] == "float16 autocast"


def test_an_fp16_run_resumes_in_fp32_or_stops_with_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    _, run_path = run_in_process(
        "reinforce.py", tmp_path, *TINY, "--epochs", "1", "--dtype", "fp16", *extra("reinforce.py")
    )
    monkeypatch.delenv("CPU_AUTOCAST_FOR_TESTS")  # a machine where fp16 is not possible: the saved flag is refused
    code, err = exit_in_process("reinforce.py", "--resume", run_path, "--epochs", "2")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--dtype fp16 needs CUDA" in err and "--resume keeps the run's --device auto --dtype fp16" in err
    out, _ = run_in_process("reinforce.py", tmp_path, "--resume", run_path, "--epochs", "2", "--dtype", "fp32")
    assert "the saved fp16 GradScaler state is not used" in out
    planned, taken = planned_and_taken(run_path)
    assert planned == taken == 2 * 4 and read_run(run_path)[3]["loop"]["epoch"] == 2


def test_a_saved_cuda_generator_state_is_reseeded_on_a_cpu_resume(tmp_path, monkeypatch):
    _, run_path = run_in_process("reinforce.py", tmp_path, *TINY, "--epochs", "1", *extra("reinforce.py"))
    last_path = os.path.join(run_path, "last.pt")
    last = torch.load(last_path, weights_only=True)
    cuda_state = torch.tensor([42, 0, 0, 0, 0, 0, 0, 0, 128, 0, 0, 0, 0, 0, 0, 0], dtype=torch.uint8)  # seed, offset
    last["rng"]["generator"] = last["baseline"]["generator"] = cuda_state  # as a CUDA run saves them
    last["rng"]["cuda"] = [cuda_state]
    last["hardware"] = {"device": "cuda", "precision": "float16 autocast", "world": 1}
    torch.save(last, last_path)
    restored, set_rng_state = [], common.set_rng_state

    def recording(state, generator, reseed):  # the instance generator as the resume leaves it
        reseeded = set_rng_state(state, generator, reseed)
        restored.append(generator.get_state())
        return reseeded

    monkeypatch.setattr(common, "set_rng_state", recording)
    resumed = []
    for folder in ("a", "b"):  # the same resume twice: the same re-seeded draws
        shutil.copytree(run_path, tmp_path / folder)
        out, _ = run_in_process("reinforce.py", tmp_path, "--resume", str(tmp_path / folder), "--epochs", "2")
        assert "resume on cpu, float32, 1 rank(s) (saved on cuda, float16 autocast, 1 rank(s); " in out
        assert "the instance generator re-seeded from the seed, epoch and batch" in out
        assert "the baseline's evaluation-set generator re-seeded" in out
        planned, taken = planned_and_taken(str(tmp_path / folder))
        assert planned == taken == 2 * 4
        resumed.append(costs(str(tmp_path / folder)))
    assert resumed[0] == resumed[1]

    def stream(epoch, batch):  # the instance generator as a resume at (epoch, batch) re-seeds it
        run = types.SimpleNamespace(resumed={"args": last["args"], "loop": {"epoch": epoch, "batch": batch}})
        generator = torch.Generator()
        set_rng_state(last["rng"], generator, common.resume_seed(run))
        return generator.get_state()

    epoch, batch = last["loop"]["epoch"], last["loop"]["batch"]
    assert torch.equal(restored[0], stream(epoch, batch)) and torch.equal(restored[1], restored[0])
    # another epoch or batch, another stream; (epoch - 1, batch + 10_007) collided with a linear mix
    others = [stream(epoch, batch + 1), stream(epoch + 1, batch), stream(epoch - 1, batch + 10_007)]
    assert not any(torch.equal(restored[0], other) for other in others)
    assert not torch.equal(others[0], others[1])


def resume_seed_at(seed, epoch, batch):
    resumed = {"args": {"seed": seed}, "loop": {"epoch": epoch, "batch": batch}}
    return common.resume_seed(types.SimpleNamespace(resumed=resumed))


def test_resume_seeds_do_not_collide_and_are_the_same_in_every_process():
    # the pairs a linear mix seed * 1_000_003 + epoch * 10_007 + batch sends to one seed, and a grid
    positions = [(0, 1, 0), (0, 0, 10_007), (1, 0, 0), (0, 99, 9_310)]
    positions += [(s, e, b) for s in (0, 1, 42) for e in range(3) for b in (1, 2, 10_008)]
    seeds = [resume_seed_at(*position) for position in positions]
    assert len(set(seeds)) == len(positions) and all(0 <= s < 2**63 for s in seeds)
    env = {**os.environ, "PYTHONHASHSEED": "123"}  # not Python's hash() of a tuple, which differs by process
    code = (
        "import types, common; resumed = {'args': {'seed': 42}, 'loop': {'epoch': 3, 'batch': 7}}; "
        "print(common.resume_seed(types.SimpleNamespace(resumed=resumed)))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert int(out.stdout) == resume_seed_at(42, 3, 7)


@pytest.mark.parametrize("saved, here, reseeded", [(0, 1, [0]), (1, 1, []), (8, 1, []), (1, 3, [1, 2])])
def test_each_saved_cuda_state_with_a_device_is_restored_and_only_the_rest_reseeded(monkeypatch, saved, here, reseeded):
    # A fake CUDA machine with `here` GPUs resumes a run saved with `saved` (0: on a machine without CUDA).
    generator = torch.Generator()
    state = common.rng_state(generator)
    state["cuda"] = [torch.full((16,), 10 + i, dtype=torch.uint8) for i in range(saved)]  # 16 bytes, as CUDA's
    gpus = {}  # GPU -> what its generator holds at the end: ("state", first byte) or ("seed", seed)

    def seed_all(seed):
        gpus.update(dict.fromkeys(range(here), ("seed", seed)))

    def set_states(states):
        gpus.update({i: ("state", int(s[0])) for i, s in enumerate(states)})

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: here)
    monkeypatch.setattr(torch.cuda, "manual_seed_all", seed_all)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, device: gpus.update({int(device): ("state", int(s[0]))}))
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", set_states)
    changes = common.set_rng_state(state, generator, 1000)
    assert gpus == {i: ("seed", 1001) if i in reseeded else ("state", 10 + i) for i in range(here)}
    # a run saved without CUDA never drew from it: nothing to report
    cuda_lines = ["the CUDA generators of cuda:1..cuda:2 (saved 1, here 3)"] if saved and reseeded else []
    assert [change for change in changes if "CUDA" in change] == cuda_lines


class OtherDeviceStream(torch.Generator):
    """A generator made for a device (`torch.Generator(device)`, as the scripts make theirs) that draws
    another stream than the CPU's for the same seed, as CUDA's Philox does against the CPU's mt19937;
    the CPU's default one (`torch.Generator()`) draws the CPU's stream."""

    def __new__(cls, *device):
        generator = super().__new__(cls, *device)
        generator.other = bool(device)
        return generator

    def manual_seed(self, seed):
        return super().manual_seed(seed + self.other)


def test_ppos_fixed_training_set_is_the_same_set_on_any_device(tmp_path, monkeypatch):
    # --reuse-train-set (implied by --rl4co) trains on one set drawn from the seed. The device change is
    # faked: the run's generator draws another stream. The set, and so the whole run, must not change.
    flags = ["--env", "tsp10", *TINY, "--epochs", "1", "--reuse-train-set"]
    _, on_cpu = run_in_process("ppo.py", tmp_path / "cpu", *flags)
    monkeypatch.setattr(torch, "Generator", OtherDeviceStream)
    _, elsewhere = run_in_process("ppo.py", tmp_path / "elsewhere", *flags)
    monkeypatch.undo()
    (result, _, _, last), (other_result, _, _, other_last) = read_run(on_cpu), read_run(elsewhere)
    assert all(torch.equal(last["model"][key], other_last["model"][key]) for key in last["model"])
    assert result["test_cost"] == other_result["test_cost"]
    assert not torch.equal(last["rng"]["generator"], other_last["rng"]["generator"])  # the fake did change it


@pytest.mark.slow
def test_a_resume_keeps_the_temperature_schedule_of_the_run(tmp_path):
    # Annealing over 0.9 x 2 = 1.8 epochs, fixed at the start: extending the run to 3 epochs must
    # not stretch it to 0.9 x 3 = 2.7 epochs (which would put epoch 2 back at T = 1.26).
    _, run_path = run_in_process("grpo.py", tmp_path, *TINY, "--temp-anneal-fraction", "0.9")
    run_in_process("grpo.py", tmp_path, "--resume", run_path, "--epochs", "3")
    result, scalars, _, _ = read_run(run_path)
    assert result["args"]["temp_anneal_epochs"] == pytest.approx(1.8)
    per_batch = [v for _, v in scalars["charts/temperature"]]  # 4 batches per epoch
    assert per_batch[0] == 2.0 and per_batch[4] == pytest.approx(2.0 - 1 / 1.8)
    assert per_batch[8:] == [1.0] * 4


KILL_WRITER = """
import sys, torch
from common import save_atomic
for i in range(1000):
    save_atomic({"i": i, "payload": torch.full((2_000_000,), float(i))}, sys.argv[1])
"""


@pytest.mark.slow
def test_a_kill_mid_write_leaves_the_previous_checkpoint_intact(tmp_path):
    path = str(tmp_path / "last.pt")
    for delay in (0.3, 0.55, 0.8):
        proc = subprocess.Popen([sys.executable, "-c", KILL_WRITER, path], cwd=ROOT)
        while not os.path.exists(path):  # its first save; a busy machine only delays it
            assert proc.poll() is None, "the writer ended before its first save"
            time.sleep(0.01)
        time.sleep(delay)
        proc.kill()
        proc.wait()
        state = torch.load(path, weights_only=True)  # always a whole checkpoint
        assert state["payload"].shape == (2_000_000,) and (state["payload"] == state["i"]).all()


def test_a_failing_save_keeps_the_old_file_and_no_temporary(tmp_path):
    path = str(tmp_path / "best.pt")
    common.save_atomic({"epoch": 1}, path)
    with pytest.raises(Exception):
        common.save_atomic({"epoch": 2, "bad": lambda: None}, path)  # cannot be pickled, fails mid-write
    assert torch.load(path, weights_only=True) == {"epoch": 1}
    assert os.listdir(tmp_path) == ["best.pt"]


# -- numerics -----------------------------------------------------------------------------------


def poison_scores(monkeypatch, every):
    """Make every `every`-th call of the parallel scorer return NaN log-likelihoods."""
    original, calls = common.AttentionModel.score, [0]

    def score(self, *args, **kwargs):
        calls[0] += 1
        scored = original(self, *args, **kwargs)
        return scored._replace(log_likelihood=scored.log_likelihood * math.nan) if calls[0] % every == 0 else scored

    monkeypatch.setattr(common.AttentionModel, "score", score)


@pytest.mark.parametrize("script", ["reinforce.py", "grpo.py", "ppo.py"])
def test_non_finite_updates_are_skipped_and_counted(tmp_path, monkeypatch, script):
    poison_scores(monkeypatch, every=3)
    _, run_path = run_in_process(script, tmp_path, "--env", "tsp10", *TINY, *extra(script))
    result, scalars, best, last = read_run(run_path)
    planned = result["args"]["total_gradient_updates"]
    assert result["skipped_updates"] > 0
    assert result["gradient_updates"] + result["skipped_updates"] == planned
    assert scalars["charts/skipped_updates"][-1][1] == result["skipped_updates"]
    assert scalars["charts/gradient_updates"][-1][1] == result["gradient_updates"]
    assert all(torch.isfinite(v).all() for v in last["model"].values() if v.is_floating_point())


def test_many_non_finite_updates_in_a_row_stop_the_run(tmp_path, monkeypatch):
    poison_scores(monkeypatch, every=1)
    with pytest.raises(SystemExit) as stop:
        run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY, "--max-consecutive-skips", "3")
    assert "3 updates in a row had a non-finite loss or gradient" in str(stop.value.code)
    assert "Try a lower --lr" in str(stop.value.code)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fp16_overflow_is_not_a_failure(tmp_path):
    _, run_path = run_script("reinforce.py", tmp_path, "--env", "tsp10", *TINY, "--device", "cuda", "--dtype", "fp16")
    result, _, _, _ = read_run(run_path)
    assert result["skipped_updates"] == 0


# -- the GPU's default precision (fp16 autocast + GradScaler), run on the CPU ----------------------


def cpu_autocast():
    """(enabled, dtype) of CPU autocast here, on every torch the README lists."""
    try:
        return torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")
    except TypeError:  # torch < 2.4: no device argument yet
        return torch.is_autocast_cpu_enabled(), torch.get_autocast_cpu_dtype()


@pytest.mark.parametrize("script", SCRIPTS)
def test_fp16_with_a_grad_scaler_on_the_cpu(tmp_path, monkeypatch, script):
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    original, seen = common.AttentionModel.logits, []

    def logits(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        seen.append((*cpu_autocast(), out.dtype))
        return out

    monkeypatch.setattr(common.AttentionModel, "logits", logits)
    flags = ["--env", "cvrp10", *TINY, "--device", "cpu", "--dtype", "fp16", *extra(script)]
    _, run_path = run_in_process(script, tmp_path, *flags)
    result, scalars, best, last = read_run(run_path)
    assert any(enabled and dtype == torch.float16 for enabled, dtype, _ in seen)  # autocast was on
    assert all(out_dtype == torch.float32 for _, _, out_dtype in seen)  # the logits stayed fp32
    assert last["scaler"]["scale"] > 0  # the GradScaler was active and saved
    assert all(math.isfinite(v) for _, v in scalars["losses/policy_loss"])
    # every planned update is either taken or an fp16 overflow skipped by the GradScaler
    assert result["gradient_updates"] > 0 and result["skipped_updates"] == 0
    assert result["gradient_updates"] + result["scaler_skips"] == result["args"]["total_gradient_updates"]
    assert scalars["charts/scaler_skips"][-1][1] == result["scaler_skips"]
    assert [v for _, v in scalars["charts/loss_scale"]][-1] == last["scaler"]["scale"]  # after each batch
    assert (
        all(v >= 0 for _, v in scalars["charts/update_norm"]) and max(v for _, v in scalars["charts/update_norm"]) > 0
    )
    policy = common.AttentionModel(common.make_env("cvrp10"), 32, 2, 4)
    policy.load_state_dict(best["model"])  # the checkpoint reloads into a plain fp32 policy
    assert all(torch.isfinite(p).all() and p.dtype == torch.float32 for p in policy.parameters())


# 4 batches: under fp16 the GradScaler may skip the first updates (an overflow at the initial scale).
GRADIENT_FLAGS = ["--env", "tsp10", *TINY, "--train-size", "256", "--epochs", "1"]


class FirstUpdateTaken(Exception):
    pass


@pytest.mark.parametrize("dtype", ["fp16", "bf16"])
@pytest.mark.parametrize("script", SCRIPTS)
def test_every_parameter_gets_a_gradient_in_a_real_update_under_autocast(tmp_path, monkeypatch, script, dtype):
    """Autocast caches its low-precision weight copies within a block; on torch 2.3-2.9 (fixed since) a
    copy made under no_grad and reused with gradients silently leaves that weight without a gradient
    (Adam then skips it). The first update each script takes must reach every parameter of the policy (and of PPO's
    critic) with a finite gradient; nonzero too, except POMO's TSP placeholder: POMO forces the first
    node, so the placeholder's query is never scored."""
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    policies, grads = [], {}
    build_policy = common.build_policy
    monkeypatch.setattr(common, "build_policy", lambda *a, **k: policies.append(build_policy(*a, **k)) or policies[-1])

    def step(optimizer, *args, **kwargs):  # the first update the GradScaler lets through; the run ends there
        grads.update({id(p): p.grad for p in optimizer.param_groups[0]["params"]})
        grads["params"] = optimizer.param_groups[0]["params"]
        raise FirstUpdateTaken

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    with pytest.raises(FirstUpdateTaken):
        run_in_process(script, tmp_path, *GRADIENT_FLAGS, "--device", "cpu", "--dtype", dtype, *extra(script))
    for folder in [key for key in common._held_locks if key.startswith(os.path.realpath(tmp_path))]:
        common._held_locks.pop(folder).close()  # the run stopped at the exception, not at its end
    names = {id(p): name for name, p in policies[0].named_parameters()}  # the rest: PPO's critic
    count = len(grads["params"])
    assert count > len(names) if script == "ppo.py" else count == len(names)
    for i, p in enumerate(grads["params"]):
        name, grad = names.get(id(p), f"critic parameter {i - len(names)}"), grads[id(p)]
        assert grad is not None, f"{script} {dtype}: {name} got no gradient"
        assert grad.isfinite().all(), f"{script} {dtype}: {name} has a non-finite gradient"
        if not (script == "pomo.py" and name == "placeholder"):
            assert grad.abs().sum() > 0, f"{script} {dtype}: {name} has an all-zero gradient"


@pytest.mark.parametrize("script", ["grpo.py", "ppo.py"])
def test_non_finite_losses_under_fp16_with_rl4cos_scaled_clipping(tmp_path, monkeypatch, script):
    # --rl4co clips the loss-scaled gradients, then unscales: a NaN loss must still be a counted skip.
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    poison_scores(monkeypatch, every=3)
    _, run_path = run_in_process(
        script, tmp_path, "--env", "tsp10", *TINY, "--device", "cpu", "--dtype", "fp16", "--rl4co"
    )
    result, _, _, _ = read_run(run_path)
    assert result["skipped_updates"] > 0 and result["args"]["rl4co_clip_scaled_gradients"]
    assert (
        result["gradient_updates"] + result["skipped_updates"] + result["scaler_skips"]
        == result["args"]["total_gradient_updates"]
    )


class InfiniteGradient(torch.autograd.Function):
    """Identity forward, infinite gradient backward: a finite loss whose gradients overflow."""

    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * math.inf


def test_a_collapsed_fp16_loss_scale_stops_the_run(tmp_path, monkeypatch):
    monkeypatch.setenv("CPU_AUTOCAST_FOR_TESTS", "1")
    original = common.AttentionModel.score

    def score(self, *args, **kwargs):
        scored = original(self, *args, **kwargs)
        return scored._replace(log_likelihood=InfiniteGradient.apply(scored.log_likelihood))

    monkeypatch.setattr(common.AttentionModel, "score", score)
    with pytest.raises(SystemExit) as stop:
        run_in_process("grpo.py", tmp_path, "--env", "tsp10", *TINY, "--device", "cpu", "--dtype", "fp16")
    message = str(stop.value.code)
    # The scale is read before the skip halves it: 65536 / 2**17 = 0.5 at the 18th overflow in a row.
    assert "the fp16 loss scale fell below 1 after 18 overflow skips" in message
    assert "Try --dtype bf16 or fp32" in message


# -- determinism --------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("script", ["grpo.py"])
def test_same_seed_same_result(tmp_path, script):
    first = costs(run_in_process(script, tmp_path / "a", "--env", "cvrp10", *TINY, *extra(script))[1])
    second = costs(run_in_process(script, tmp_path / "b", "--env", "cvrp10", *TINY, *extra(script))[1])
    other = costs(run_in_process(script, tmp_path / "c", "--env", "cvrp10", *TINY, *extra(script), "--seed", "7")[1])
    assert first == second
    assert other["test_cost"] != first["test_cost"]


# -- bad input ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("finished")
    return {
        script: run_in_process(script, base / script, "--env", "tsp10", *TINY, *extra(script))[1]
        for script in ("reinforce.py", "grpo.py")
    }


SHARED_CASES = [
    (["--env", "knapsack50"], "unknown env 'knapsack50': expected tsp<N> or cvrp<N>"),
    (["--env", "tsp1"], "unknown env 'tsp1'"),
    (["--batch-size", "0"], "--batch-size 0 is invalid: expected an integer >= 1"),
    (["--dtype", "fp16", "--device", "cpu"], "--dtype fp16 needs CUDA; on the CPU use --dtype fp32 or bf16"),
    (["--run-dir", "README.md/runs"], "run folder 'README.md/runs' is not writable"),
]
CASES = [
    ("reinforce.py", ["--device", "cuda"], "--device cuda was asked for but CUDA is not available here"),
    ("reinforce.py", ["--device", "tpu"], "unknown device 'tpu'"),
    ("reinforce.py", ["--train-size", "-5"], "--train-size -5 is invalid: expected an integer >= 1"),
    ("reinforce.py", ["--val-size", "20000"], "--val-size 20000 is too large: the fixed sets have 10000 instances"),
    ("reinforce.py", ["--embed-dim", "100"], "--embed-dim 100 is invalid with --n-heads 8: expected a multiple of it"),
    ("reinforce.py", ["--lr", "-1"], "expected lr >= 0 and max-grad-norm > 0"),
    ("reinforce.py", ["--bl-alpha", "1.5"], "expected beta in [0, 1), alpha in (0, 1)"),
    ("grpo.py", ["--group-size", "1"], "--group-size 1 is invalid: a group needs >= 2 trajectories"),
    ("grpo.py", ["--minibatch-fraction", "1.5"], "--minibatch-fraction 1.5 is invalid with --batch-size 256"),
    ("p3o.py", ["--minibatch-fraction", "-0.25"], "--minibatch-fraction -0.25 is invalid"),
    ("p3o.py", ["--temp-anneal-fraction", "2"], "--temp-anneal-fraction 2.0 is invalid: expected a number in [0, 1]"),
    ("ppo.py", ["--vf-coef", "-1"], "--vf-coef -1.0 is invalid: expected a number >= 0"),
    ("pomo.py", ["--num-starts", "20"], "--num-starts 20 is invalid for tsp10: expected 2..10"),
    (
        "grpo.py",
        ["--resume", "RESUME:reinforce.py"],
        "is a run of reinforce.py, not grpo.py: resume it with that script",
    ),
    (
        "reinforce.py",
        ["--resume", "RESUME:reinforce.py", "--env", "cvrp10"],
        "--env cvrp10 does not match the run in --resume",
    ),
    (
        "reinforce.py",
        ["--resume", "RESUME:reinforce.py", "--embed-dim", "64"],
        "--embed-dim 64 does not match the run in --resume",
    ),
    ("grpo.py", ["--resume", "RESUME:grpo.py", "--n-layers", "6"], "--n-layers 6 does not match the run in --resume"),
    (
        "grpo.py",
        ["--resume", "RESUME:grpo.py", "--train-size", "400"],
        "--train-size 400 does not match the run in --resume",
    ),
    ("grpo.py", ["--resume", "no/such/run"], "--resume no/such/run: cannot read no/such/run/last.pt"),
]


def check_bad_inputs(tmp_path, cases):
    """Run each (script, flags, message) in this process (the real process's exit path: the
    subprocess tests below) and check: exit status 2, the message, one line, no run folder."""
    for index, (script, flags, message) in enumerate(cases):
        run_dir = tmp_path / str(index)
        run_dir.mkdir()
        env_flags = [] if "--resume" in flags or "--env" in flags else ["--env", "tsp10"]
        dir_flags = [] if "--run-dir" in flags else ["--run-dir", str(run_dir)]
        code, stderr = exit_in_process(script, *dir_flags, *env_flags, *flags)
        where = f"{script} {' '.join(flags)}: {stderr!r}"
        assert code == 2 and message in stderr, where
        assert len(stderr.strip().splitlines()) == 1, where  # one line, no traceback
        assert os.listdir(run_dir) == [], where  # no run folder was made


@pytest.mark.parametrize("script", SCRIPTS)
def test_shared_bad_input_in_every_script(tmp_path, script):
    check_bad_inputs(tmp_path, [(script, flags, message) for flags, message in SHARED_CASES])


def test_bad_input_gets_one_line_and_status_2(tmp_path, finished_runs):
    cases = [
        (script, [finished_runs[f[len("RESUME:") :]] if f.startswith("RESUME:") else f for f in flags], message)
        for script, flags, message in CASES
        if not ("cuda" in flags and torch.cuda.is_available())
    ]
    check_bad_inputs(tmp_path, cases)


def check_bad_inputs_in_subprocesses(tmp_path, cases):
    """Run each (script, flags, message) as its own subprocess, a few at a time (each one mostly
    imports torch), and check: exit status 2, the message, one line, no run folder."""

    def run(index, script, flags, message):
        run_dir = tmp_path / str(index)
        run_dir.mkdir()
        env_flags = [] if "--resume" in flags or "--env" in flags else ["--env", "tsp10"]
        dir_flags = [] if "--run-dir" in flags else ["--run-dir", str(run_dir)]
        proc = subprocess.run(
            [sys.executable, script, *dir_flags, *env_flags, *flags],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=CEILING_S,
        )
        return script, flags, message, proc, os.listdir(run_dir)

    with ThreadPoolExecutor(max_workers=3) as pool:
        results = list(pool.map(lambda case: run(*case), [(i, *c) for i, c in enumerate(cases)]))
    for script, flags, message, proc, left in results:
        where = f"{script} {' '.join(flags)}: {proc.stderr!r}"
        assert proc.returncode == 2 and message in proc.stderr, where
        assert len(proc.stderr.strip().splitlines()) == 1, where  # one line, no traceback
        assert left == [], where  # no run folder was made


@pytest.mark.slow
def test_bad_input_in_real_processes(tmp_path, finished_runs):
    cases = [(script, flags, message) for script in SCRIPTS for flags, message in SHARED_CASES]
    cases += [
        (script, [finished_runs[f[len("RESUME:") :]] if f.startswith("RESUME:") else f for f in flags], message)
        for script, flags, message in CASES
        if not ("cuda" in flags and torch.cuda.is_available())
    ]
    check_bad_inputs_in_subprocesses(tmp_path, cases)


def test_a_truncated_checkpoint_is_refused_clearly(tmp_path, finished_runs):
    broken = tmp_path / "broken"
    broken.mkdir()
    with open(os.path.join(finished_runs["grpo.py"], "last.pt"), "rb") as f:
        (broken / "last.pt").write_bytes(f.read()[:1000])
    proc = subprocess.run(
        [sys.executable, "grpo.py", "--resume", str(broken)], cwd=ROOT, capture_output=True, text=True
    )
    assert proc.returncode == 2 and "cannot read" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


# -- faults while writing, and one process per run folder ---------------------------------------


def fail_writes_of(monkeypatch, name, after=0):
    """torch.save into `name` (last.pt, best.pt) raises ENOSPC after `after` good writes of it."""
    original, writes = torch.save, [0]

    def save(obj, f, *args, **kwargs):
        if getattr(f, "name", "").endswith(f"{name}.tmp"):
            writes[0] += 1
            if writes[0] > after:
                f.write(b"half a checkpoint")
                raise OSError(errno.ENOSPC, "No space left on device")
        return original(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)


def test_a_full_disk_stops_the_run_with_the_last_good_checkpoint_and_the_resume_command(tmp_path, monkeypatch):
    fail_writes_of(monkeypatch, "last.pt", after=1)  # epoch 0's last.pt is written, epoch 1's is not
    with pytest.raises(SystemExit) as stop:
        run_in_process("grpo.py", tmp_path, "--env", "tsp10", *TINY)
    message, (run_path,) = str(stop.value.code), os.listdir(tmp_path)
    run_path = str(tmp_path / run_path)
    assert (
        message.startswith(f"error: cannot write {run_path}/last.pt (No space left on device; ") and "\n" not in message
    )
    assert f"the last good checkpoint is {run_path}/last.pt (it resumes at epoch 1, batch 0)" in message
    assert message.endswith(f"then: python grpo.py --resume {run_path}")
    assert not [f for f in os.listdir(run_path) if f.endswith(".tmp")]
    last = torch.load(os.path.join(run_path, "last.pt"), weights_only=True)  # intact and loadable
    assert last["loop"]["epoch"] == 1 and torch.load(os.path.join(run_path, "best.pt"), weights_only=True)
    monkeypatch.undo()  # the disk has space again: the resume finishes the run
    run_in_process("grpo.py", tmp_path, "--resume", run_path)
    assert json.load(open(os.path.join(run_path, "result.json")))["gradient_updates"] == 64


def test_a_failed_first_best_checkpoint_says_there_is_no_good_checkpoint(tmp_path, monkeypatch):
    fail_writes_of(monkeypatch, "best.pt")
    with pytest.raises(SystemExit) as stop:
        run_in_process("pomo.py", tmp_path, "--env", "tsp10", *TINY)
    message = str(stop.value.code)
    assert "cannot write" in message and "best.pt (No space left on device" in message
    assert "no readable" in message and "last.pt is left: start the run again" in message


def test_a_failed_result_json_keeps_the_checkpoints(tmp_path, monkeypatch):
    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(common.json, "dump", no_space)
    with pytest.raises(SystemExit) as stop:
        run_in_process("reinforce.py", tmp_path, "--env", "tsp10", *TINY, *extra("reinforce.py"))
    message, run_path = str(stop.value.code), str(tmp_path / os.listdir(tmp_path)[0])
    assert message.startswith(f"error: cannot write {run_path}/result.json (No space left on device")
    assert "(it resumes at epoch 2, batch 0)" in message  # finished: a resume only reruns the test
    assert sorted(f for f in os.listdir(run_path) if not f.startswith("events")) == ["best.pt", "last.pt", "run.lock"]


def test_a_vanished_run_folder_is_a_message(tmp_path, monkeypatch):
    original, calls = common.evaluate, [0]

    def evaluate_then_lose_the_folder(*args, **kwargs):
        calls[0] += 1
        if calls[0] == 2:  # epoch 1's validation: a cleaned scratch disk
            folder = glob.glob(str(tmp_path / "*"))[0]
            os.rename(folder, f"{folder}.gone")  # atomic, unlike rmtree beside TensorBoard's writer thread
        return original(*args, **kwargs)

    monkeypatch.setattr(common, "evaluate", evaluate_then_lose_the_folder)
    with pytest.raises(SystemExit) as stop:
        run_in_process("grpo.py", tmp_path, "--env", "tsp10", *TINY)
    message = str(stop.value.code)
    assert "cannot write" in message and "(No such file or directory; the run folder is gone)" in message
    assert "start the run again" in message


def test_one_process_per_run_folder_and_a_killed_holder_does_not_block(tmp_path, finished_runs):
    folder = str(tmp_path / "run")
    shutil.copytree(finished_runs["grpo.py"], folder)
    holder = hold_lock(folder)
    try:
        assert run_folder_holder(folder) == str(holder.pid)
        code, stderr = exit_in_process("grpo.py", "--resume", folder, "--epochs", "3")
        assert code == 2 and f"run folder {folder} is in use by process {holder.pid}" in stderr, stderr
        assert len(stderr.strip().splitlines()) == 1
        with pytest.raises(SystemExit):  # a new run that lands on the same folder: the same answer
            common.lock_run_folder(common.Run("grpo.py", folder, None, None, None, None))
    finally:
        holder.kill()  # SIGKILL: the kernel drops its flock
        holder.wait()
    assert run_folder_holder(folder) is None
    run_in_process("grpo.py", tmp_path, "--resume", folder, "--epochs", "3")
    assert json.load(open(os.path.join(folder, "result.json")))["args"]["epochs"] == 3
    assert run_folder_holder(folder) is None  # released at the end of the run
