"""learn/trainer.py on a tiny real task (tests/_learn_tiny.py): learning, selection, resume, caps, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _learn_tiny import TinyNet, TinyTask
from safetensors.torch import load_file

from terrainstudio.learn.checkpoint import load_checkpoint
from terrainstudio.learn.trainer import TrainConfig, train

TESTS = Path(__file__).resolve().parent


def cfg(out, **kw) -> TrainConfig:
    kw = {"epochs": 4, "batch_size": 8, "lr": 3e-3, "device": "cpu", "threads": 1, "progress": False, **kw}
    return TrainConfig(out_dir=out, **kw)


def epochs_of(history: list[dict]) -> list[dict]:
    return [r for r in history if r["kind"] == "epoch" and not r.get("partial")]


def last_weights(out: Path) -> dict[str, torch.Tensor]:
    return {k: v for k, v in load_file(out / "last" / "state.safetensors").items() if k.startswith("model.")}


def test_training_lowers_validation_loss_and_writes_a_checkpoint(tmp_path):
    task = TinyTask()
    res = train(task, cfg(tmp_path / "m", log_every_steps=4))
    ep = epochs_of(res.history)
    assert [r["epoch"] for r in ep] == [1, 2, 3, 4]
    # validation loss of the untrained net, measured independently
    torch.manual_seed(0)
    untrained = task.validate(TinyNet(8).eval(), task.val_set, torch.device("cpu"))["val_loss"]
    assert ep[-1]["val_loss"] < 0.75 * untrained
    assert all(b["val_loss"] < a["val_loss"] for a, b in zip(ep, ep[1:]))
    # history.jsonl holds the same records (epochs and every 4th step)
    lines = [json.loads(s) for s in (tmp_path / "m" / "history.jsonl").read_text().splitlines()]
    assert lines == json.loads(json.dumps(res.history))
    assert [r["step"] for r in lines if r["kind"] == "step"] == list(range(4, 33, 4))
    # the selected checkpoint loads and reproduces its card's validation metric
    model, card = load_checkpoint(res.best_dir, task="tiny", robot="none")
    best = min(ep, key=lambda r: r["val_loss"])
    assert card.metrics["epoch"] == best["epoch"] and card.metrics["val_loss"] == best["val_loss"]
    with torch.no_grad():
        again = task.validate(model, task.val_set, torch.device("cpu"))["val_loss"]
    assert again == pytest.approx(best["val_loss"], rel=1e-6)
    assert card.n_parameters == sum(p.numel() for p in model.parameters())
    assert card.config["lr"] == 3e-3 and card.config["task"] == {"noise": 0.0, "hidden": 8}
    assert card.train_time_s > 0 and card.name == "m"


def test_selection_picks_the_best_epoch_not_the_last(tmp_path):
    # select_mode "max" on the falling val_loss: the first epoch is the best by that rule
    task = TinyTask()
    res = train(task, cfg(tmp_path / "m", epochs=3, select_mode="max"))
    ep = epochs_of(res.history)
    chosen = max(ep, key=lambda r: r["val_loss"])
    assert chosen["epoch"] == 1 and [r.get("selected", False) for r in ep] == [True, False, False]
    model, card = load_checkpoint(res.best_dir)
    assert card.metrics["epoch"] == 1
    with torch.no_grad():
        v = task.validate(model, task.val_set, torch.device("cpu"))["val_loss"]
    assert v == pytest.approx(chosen["val_loss"], rel=1e-6)
    assert v != pytest.approx(ep[-1]["val_loss"], rel=1e-3)


def test_validation_every_n_epochs_and_at_the_end(tmp_path, capsys):
    res = train(TinyTask(), cfg(tmp_path / "m", epochs=5, val_every_epochs=2, progress=True))
    assert [("val_loss" in r) for r in epochs_of(res.history)] == [False, True, False, True, True]
    err = capsys.readouterr()
    assert "tiny epoch 4/5: train_loss" in err.out + err.err and "[selected]" in err.out + err.err


class CrashTask(TinyTask):
    """Dies in its 14th training step, like a killed job."""

    def training_step(self, model, batch, device):
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == 14:
            raise RuntimeError("simulated crash")
        return super().training_step(model, batch, device)


def test_checkpoint_every_steps_resumes_after_a_crash_inside_an_epoch(tmp_path):
    full = train(TinyTask(noise=0.1), cfg(tmp_path / "full", epochs=2))
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(CrashTask(noise=0.1), cfg(tmp_path / "cut", epochs=2, checkpoint_every_steps=3))
    meta = json.loads((tmp_path / "cut" / "last" / "state.json").read_text())
    assert (meta["epoch"], meta["batch_in_epoch"], meta["step"]) == (1, 4, 12)
    res = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=2, resume=True))
    a, b = last_weights(tmp_path / "full"), last_weights(tmp_path / "cut")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert epochs_of(res.history)[-1]["train_loss"] == epochs_of(full.history)[-1]["train_loss"]


def test_resume_continues_bit_for_bit(tmp_path):
    # noise augmentation draws from the global torch RNG, so the RNG state must resume too
    full = train(TinyTask(noise=0.1), cfg(tmp_path / "full", epochs=3))
    part = cfg(tmp_path / "cut", epochs=3, max_steps=5)  # stops inside epoch 1
    r1 = train(TinyTask(noise=0.1), part)
    assert r1.stopped == "max_steps" and r1.history[-1]["partial"] and r1.history[-1]["step"] == 5
    assert (tmp_path / "cut" / "model.safetensors").is_file()  # a smoke run still leaves a checkpoint
    r2 = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=3, max_steps=13, resume=True))
    assert r2.stopped == "max_steps" and r2.history[-1]["step"] == 13
    again = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=3, max_steps=13, resume=True))
    assert again.stopped == "max_steps" and again.history == r2.history  # already at its cap: no step
    r3 = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=3, resume=True))
    assert r3.stopped is None
    a, b = last_weights(tmp_path / "full"), last_weights(tmp_path / "cut")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    def strip(rs):
        return [{k: v for k, v in r.items() if k not in ("time_s", "selected")} for r in epochs_of(rs)]

    assert strip(r3.history) == strip(full.history)
    # a completed run resumed again has nothing left to do
    r4 = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=3, resume=True))
    assert r4.history == r3.history
    # more epochs extend it; a fresh (non-resume) run starts over
    r5 = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=4, resume=True))
    assert epochs_of(r5.history)[-1]["epoch"] == 4
    r6 = train(TinyTask(noise=0.1), cfg(tmp_path / "cut", epochs=1))
    assert [r["epoch"] for r in r6.history] == [1]


def test_resume_refuses_another_architecture(tmp_path):
    train(TinyTask(), cfg(tmp_path / "m", epochs=1))
    with pytest.raises(ValueError, match="architecture"):
        train(TinyTask(hidden=4), cfg(tmp_path / "m", epochs=2, resume=True))


def test_time_limit_stops_and_no_pickles_are_written(tmp_path):
    res = train(TinyTask(), cfg(tmp_path / "m", time_limit_s=0.0, keep_last=False))
    assert res.stopped == "time_limit" and res.history[-1]["step"] == 1
    assert res.last_dir is not None  # an unfinished run keeps its resume state
    load_checkpoint(tmp_path / "m")
    files = [p for p in (tmp_path / "m").rglob("*") if p.is_file()]
    assert {p.suffix for p in files} <= {".safetensors", ".json", ".jsonl", ".md", ".png"}
    for p in files:
        head = p.read_bytes()[:16]
        if p.suffix == ".safetensors":  # 8-byte little-endian header length, then a JSON header
            assert head[8:9] == b"{"
        elif p.suffix == ".png":
            assert head[:8] == b"\x89PNG\r\n\x1a\n"
        else:
            assert head[:2] != b"\x80\x04" and b"\x80" not in head[:1]  # no pickle protocol header
    # keep_last=False removes last/ after a completed run
    res = train(TinyTask(), cfg(tmp_path / "m2", epochs=1, keep_last=False))
    assert res.last_dir is None and not (tmp_path / "m2" / "last").exists()


class GradNormTask(TinyTask):
    """Records the gradient norm left by the previous step (the trainer zeroes grads after the step)."""

    def training_step(self, model, batch, device):
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        if grads:
            self.norms = getattr(self, "norms", []) + [float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])))]
        return super().training_step(model, batch, device)


def test_grad_clip_bounds_the_gradient_norm(tmp_path):
    free, clipped = GradNormTask(), GradNormTask()
    train(free, cfg(tmp_path / "a", epochs=1))
    train(clipped, cfg(tmp_path / "b", epochs=1, grad_clip=0.05))
    assert len(clipped.norms) == 7 and max(clipped.norms) <= 0.05 * (1 + 1e-5)
    assert min(free.norms) > 0.05


def test_bad_config_and_task_errors(tmp_path):
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        TrainConfig(out_dir=tmp_path, epochs=0)
    with pytest.raises(ValueError, match="select_mode"):
        TrainConfig(out_dir=tmp_path, select_mode="best")
    with pytest.raises(ValueError, match="select_metric 'val_iou'"):
        train(TinyTask(), cfg(tmp_path / "m", epochs=1, select_metric="val_iou"))

    class Mismatch(TinyTask):
        def build_model(self):
            return TinyNet(4)

    with pytest.raises(ValueError, match="shape mismatch"):
        train(Mismatch(), cfg(tmp_path / "m2", epochs=1))


def test_without_validation_set_the_last_model_is_selected(tmp_path):
    res = train(TinyTask(n_val=0), cfg(tmp_path / "m", epochs=2))
    _, card = load_checkpoint(res.best_dir)
    assert card.metrics["epoch"] == 2 and "train_loss" in card.metrics


@pytest.mark.timeout(120)
def test_ddp_two_processes_gloo_equals_single_process(tmp_path):
    # single process, batch 8 == two ranks with batch 4 each (same global batch, mean losses)
    single = train(TinyTask(), cfg(tmp_path / "single", epochs=2, batch_size=8))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(TESTS)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(TESTS / "_learn_tiny.py"), str(tmp_path / "ddp"), str(tmp_path / "seen"), "4", "2"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=110)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    out = tmp_path / "ddp"
    # one checkpoint, written once (rank 0), that loads
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["model.safetensors", "card.json", "README.md", "loss_curve.png", "history.jsonl", "last"])
    model, card = load_checkpoint(out, task="tiny")
    assert card.config["batch_size"] == 4
    # the ranks saw disjoint halves of the data in every epoch
    seen = [json.loads((tmp_path / "seen" / f"rank{r}.json").read_text())["seen"] for r in (0, 1)]
    for e in ("0", "1"):
        assert not set(seen[0][e]) & set(seen[1][e])
        assert sorted(seen[0][e] + seen[1][e]) == list(range(64))
    # and the result equals the single-process run
    a, b = last_weights(tmp_path / "single"), last_weights(out)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    hs = epochs_of(single.history)
    hd = [json.loads(s) for s in (out / "history.jsonl").read_text().splitlines()]
    for x, y in zip(hs, epochs_of(hd)):
        assert y["train_loss"] == pytest.approx(x["train_loss"], rel=1e-4)
        assert y["val_loss"] == pytest.approx(x["val_loss"], rel=1e-4)


class NanValTask(TinyTask):
    def validate(self, model, dataset, device):
        out = super().validate(model, dataset, device)
        self.calls = getattr(self, "calls", 0) + 1
        return {**out, "val_loss": float("nan") if self.calls != 2 else out["val_loss"]}


def test_non_finite_validation_never_wins_but_a_checkpoint_exists(tmp_path):
    res = train(NanValTask(), cfg(tmp_path / "m", epochs=3))
    assert [r.get("selected", False) for r in res.history] == [True, True, False]
    assert res.card.metrics["epoch"] == 2
    res = train(NanValTask(), cfg(tmp_path / "m1", epochs=1))
    assert res.card.metrics["epoch"] == 1  # only NaN so far: the first model is still written


def test_process_wide_torch_settings_are_restored(tmp_path):
    before = torch.get_num_threads()
    train(TinyTask(), cfg(tmp_path / "m", epochs=1, threads=1 if before != 1 else 2, deterministic=True))
    assert torch.get_num_threads() == before and not torch.are_deterministic_algorithms_enabled()


def test_history_and_card_are_strict_json(tmp_path):
    res = train(NanValTask(), cfg(tmp_path / "m", epochs=1))
    for line in (tmp_path / "m" / "history.jsonl").read_text().splitlines():
        json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in history.jsonl"))
    json.loads((tmp_path / "m" / "card.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in card.json"))
    assert res.history[0]["val_loss"] is None and res.card.metrics["val_loss"] is None


class BiasTask(TinyTask):
    """Loss = the sum of conv2's bias: its gradient is exactly 1, so Adam moves it by exactly the
    step's learning rate (m_hat / sqrt(v_hat) = 1); records the bias before every step."""

    def training_step(self, model, batch, device):
        self.bias = getattr(self, "bias", []) + [float(model.conv2.bias.detach()[0])]
        loss = model.conv2.bias.sum()
        return loss, {}


def test_cosine_lr_decay_follows_half_a_cosine_and_resumes_on_schedule(tmp_path):
    import math

    from terrainstudio.learn.trainer import scheduled_lr

    n, lr = 12, 1e-2
    want = [lr * 0.5 * (1 + math.cos(math.pi * k / n)) for k in range(n)]  # step k's rate, k = 0 .. n-1
    c = cfg(tmp_path / "a", epochs=3, lr=lr, lr_decay="cosine", max_steps=n)
    assert [scheduled_lr(c, k) for k in range(n)] == pytest.approx(want, rel=1e-12)
    assert scheduled_lr(c, n) == 0.0 and scheduled_lr(cfg(tmp_path, lr=lr), 7) == lr  # constant by default
    t = BiasTask(n_val=0)
    res = train(t, c)
    steps = [a - b for a, b in zip(t.bias, t.bias[1:])]  # the first n - 1 steps' moves
    assert res.stopped == "max_steps" and len(t.bias) == n
    assert steps == pytest.approx(want[: n - 1], rel=1e-5)
    assert epochs_of(res.history)[0]["lr"] == pytest.approx(want[7], rel=1e-12)  # the epoch's last step (8 per epoch)
    # a run killed in its 6th step (after 5) and resumed moves by the same rates from step 5 on
    class Killed(BiasTask):
        def training_step(self, model, batch, device):
            if len(getattr(self, "bias", [])) == 5:
                raise RuntimeError("simulated crash")
            return super().training_step(model, batch, device)

    with pytest.raises(RuntimeError, match="simulated crash"):
        train(Killed(n_val=0), cfg(tmp_path / "b", epochs=3, lr=lr, lr_decay="cosine", max_steps=n, checkpoint_every_steps=1))
    more = BiasTask(n_val=0)
    train(more, cfg(tmp_path / "b", epochs=3, lr=lr, lr_decay="cosine", max_steps=n, resume=True))
    assert more.bias[0] == pytest.approx(t.bias[5], rel=1e-6)
    assert [a - b for a, b in zip(more.bias, more.bias[1:])] == pytest.approx(want[5: n - 1], rel=1e-5)
    with pytest.raises(ValueError, match="lr_decay must be one of"):
        TrainConfig(out_dir=tmp_path, lr_decay="linear")
    with pytest.raises(ValueError, match="needs max_steps"):
        TrainConfig(out_dir=tmp_path, lr_decay="cosine")
