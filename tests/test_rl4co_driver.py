"""results/rl4co_tsp100/driver.py: a run stopped at a batch and resumed equals one that was never stopped;
results/rl4co_tsp100/table.py: RL4CO's and our per-epoch validation side by side.

The driver's tests need RL4CO 0.7.0 (the git-ignored .rl4co_venv, see results/rl4co_tsp100/run.sh) and are
skipped without it; the table's does not (CI has no RL4CO):
    .rl4co_venv/bin/python -m pytest -q tests/test_rl4co_driver.py
"""

import importlib.util
import json
import os

import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
DRIVER = os.path.join(HERE, "..", "results", "rl4co_tsp100", "driver.py")
# tsp10, 2 layers, 4 heads of 8 (RL4CO's smallest head), 4 batches of 16 per epoch, 32 validation (and
# baseline) instances; lr 1e-3 so that the baseline's t-test replaces it once in 3 epochs.
TINY = "--num-loc 10 --layers 2 --heads 4 --embed-dim 32 --batch-size 16 --train-size 64 --val-size 32 --kool-size 32".split()
TINY += ["--lr", "1e-3", "--epochs", "3", "--save-every", "3"]  # saves mid-epoch, as against a SIGKILL


def load_driver():
    pytest.importorskip("rl4co")
    spec = importlib.util.spec_from_file_location("rl4co_driver", DRIVER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read(out, name):
    with open(os.path.join(out, f"{name}.jsonl")) as f:
        return [json.loads(line) for line in f]


def tensors(obj) -> list:
    """Every tensor in a nested state (dicts, lists), in a fixed order."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for key in sorted(obj, key=str) for t in tensors(obj[key])]
    if isinstance(obj, (list, tuple)):
        return [t for value in obj for t in tensors(value)]
    return []


def without_seconds(rows):
    return [{k: v for k, v in row.items() if k != "seconds"} for row in rows]


def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path):
    driver = load_driver()
    whole, parts = str(tmp_path / "whole"), str(tmp_path / "parts")
    driver.main(TINY + ["--out", whole])
    # Stop inside the warm-up epoch 0 (after its batch 1), then inside epoch 1 (after its batch 1: the
    # rollout baseline's first epoch), then run to the end; each stop saves state.pt as a signal would.
    driver.main(TINY + ["--out", parts, "--stop-after-batches", "2"])
    state = torch.load(os.path.join(parts, "state.pt"), weights_only=False)
    assert (state["epoch"], state["batch"], state["baseline"]["alpha"]) == (0, 2, 0)
    assert [(b["epoch"], b["batch"]) for b in read(parts, "batches")] == [(0, 0), (0, 1)]
    driver.main(TINY + ["--out", parts, "--stop-after-batches", "4"])
    state = torch.load(os.path.join(parts, "state.pt"), weights_only=False)
    assert (state["epoch"], state["batch"], state["baseline"]["alpha"]) == (1, 2, 1.0)
    assert "extra" in state["train_data"]  # epoch 1's data carries the rollout baseline's values
    # Stop at epoch 1's last batch: the run goes through RL4CO's epoch end (t-test, new data) and stops
    # before epoch 2's first batch.
    driver.main(TINY + ["--out", parts, "--stop-after-batches", "2"])
    state = torch.load(os.path.join(parts, "state.pt"), weights_only=False)
    assert (state["epoch"], state["batch"], len(state["epochs"])) == (2, 0, 2)
    driver.main(TINY + ["--out", parts])
    # A finished 2-epoch run extended to 3 epochs: RL4CO made no data after its last epoch; the resume does.
    extended = str(tmp_path / "extended")
    driver.main([v if v != "3" else "2" for v in TINY] + ["--out", extended])
    driver.main(TINY + ["--out", extended])

    batches, epochs = read(whole, "batches"), read(whole, "epochs")
    assert [(b["epoch"], b["batch"]) for b in batches] == [(e, b) for e in range(3) for b in range(4)]
    assert without_seconds(read(parts, "batches")) == without_seconds(batches)  # losses, rewards, grad norms
    assert without_seconds(read(parts, "epochs")) == without_seconds(epochs)  # validation, t-test
    assert without_seconds(read(extended, "batches")) == without_seconds(batches)
    assert [e["warmup_alpha"] for e in epochs] == [1.0, 1.0, 1.0]
    assert [e["bl_replaced"] for e in epochs] == [True, False, False]  # both of the t-test's outcomes resumed
    final = [torch.load(os.path.join(out, "state.pt"), weights_only=False) for out in (whole, parts, extended)]
    assert [f["epoch"] for f in final] == [3, 3, 3]
    for other in final[1:]:  # bit-identical: CPU, one thread
        for key in ("policy", "optimizer", "baseline"):
            a, b = tensors(final[0][key]), tensors(other[key])
            assert len(a) == len(b) > 0 and all(torch.equal(x, y) for x, y in zip(a, b)), key
    # A rerun of a finished run does nothing and keeps its logs.
    driver.main(TINY + ["--out", parts])
    assert without_seconds(read(parts, "batches")) == without_seconds(batches)


def test_resume_refuses_a_changed_size(tmp_path, capsys):
    driver = load_driver()
    out = str(tmp_path / "run")
    driver.main(TINY + ["--out", out, "--stop-after-batches", "1"])
    changed = [v if v != "16" else "8" for v in TINY]  # --batch-size 8
    with pytest.raises(SystemExit) as stop:
        driver.main(changed + ["--out", out])
    assert stop.value.code == 2
    assert "--batch-size 8 differs from 16" in capsys.readouterr().err
    with open(os.path.join(out, "state.pt"), "wb") as f:  # a truncated or foreign state: one line, exit 2
        f.write(b"not a state")
    with pytest.raises(SystemExit) as stop:
        driver.main(TINY + ["--out", out])
    assert stop.value.code == 2 and "cannot resume from it" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        driver.main(TINY + ["--out", str(tmp_path / "other"), "--num-loc", "1"])
    assert stop.value.code == 2 and "--num-loc 1 is invalid" in capsys.readouterr().err


def test_table_puts_rl4co_and_ours_side_by_side(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    spec = importlib.util.spec_from_file_location("rl4co_table", os.path.join(os.path.dirname(DRIVER), "table.py"))
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    rl4co = tmp_path / "rl4co"
    rl4co.mkdir()
    rows = [
        {"epoch": 0, "val_cost": 9.5, "kool_val_cost": 9.4567, "bl_replaced": True, "bl_p_one_sided": 0.0},
        {"epoch": 1, "val_cost": 30.25, "kool_val_cost": 30.1, "bl_replaced": False, "bl_p_one_sided": 0.75},
    ]
    (rl4co / "epochs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    batches = [(0, -12.0), (0, -10.0), (1, -30.5), (2, -11.0)]  # epoch 2: one batch run so far
    (rl4co / "batches.jsonl").write_text("".join(json.dumps({"epoch": e, "reward": r}) + "\n" for e, r in batches))
    ours = tmp_path / "ours" / "tsp100__reinforce__42__1"
    writer = SummaryWriter(str(ours))
    for epoch, cost in enumerate([9.6, 9.7, 9.5]):
        writer.add_scalar("val/cost", cost, epoch)
    for step, cost in [(50_000, 12.0), (100_000, 11.0), (150_000, 10.0)]:  # batches of 50,000: 2 in epoch 0
        writer.add_scalar("charts/cost", cost, step)
    writer.close()
    text = table.table([("RL4CO", str(rl4co)), ("ours", str(tmp_path / "ours")), ("absent", str(tmp_path / "x"))])
    lines = text.splitlines()
    sampled = "sampled cost, mean / max (batches)"
    assert lines[0] == (
        f"| epoch | RL4CO: Kool val | RL4CO: own val | RL4CO: baseline (p) | RL4CO: {sampled} | ours: Kool val | "
        f"ours: {sampled} |"
    )
    assert lines[2:] == [
        "| 0 | 9.457 | 9.500 | replaced (0.000) | 11.00 / 12.00 (2) | 9.600 | 11.50 / 12.00 (2) |",
        "| 1 | 30.100 | 30.250 | kept (0.750) | 30.50 / 30.50 (1) | 9.700 | 10.00 / 10.00 (1) |",
        "| 2 |  |  |  | 11.00 / 11.00 (1) | 9.500 |  |",
    ]
