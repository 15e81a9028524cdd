"""learn/checkpoint.py: safetensors round trip, model cards, every bad-input error, hashes."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _learn_tiny import TinyNet
from PIL import Image
from safetensors.torch import save_file

from terrainstudio.learn.checkpoint import (
    ModelCard,
    build_model,
    check_checkpoint_size,
    checkpoint_hash,
    data_entry,
    git_commit,
    load_checkpoint,
    register_architecture,
    save_checkpoint,
    session_content_hash,
)

REPO = Path(__file__).resolve().parents[1]


def make_card(**kw) -> ModelCard:
    base = dict(
        name="tiny", task="tiny", method="r", robot="tracked_flippers",
        architecture={"name": "test_tiny_conv", "kwargs": {"hidden": 8}}, input_channels=["heights", "mask"],
        data=[{"name": "s1", "path": "/x/s1", "hash": "abc", "split": "train"}],
        config={"lr": 1e-4, "select_metric": "val_loss"}, git_commit=None,
        metrics={"val_loss": 0.25, "epoch": 3}, train_time_s=1.5, n_parameters=0, weights_sha256="", created="",
    )
    base.update(kw)
    return ModelCard(**base)


HISTORY = [{"kind": "epoch", "epoch": e, "train_loss": 1.0 / e, "val_loss": 1.2 / e} for e in range(1, 5)]


@pytest.fixture
def ckpt(tmp_path) -> Path:
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ck", TinyNet(8), make_card(), HISTORY)
    return tmp_path / "ck"


def test_round_trip_card_readme_and_curve(ckpt):
    torch.manual_seed(0)
    net = TinyNet(8)
    model, card = load_checkpoint(ckpt, task="tiny", robot="tracked_flippers")
    assert not model.training
    for k, v in net.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)
    data = (ckpt / "model.safetensors").read_bytes()
    assert card.weights_sha256 == hashlib.sha256(data).hexdigest()
    assert checkpoint_hash(ckpt) == card.weights_sha256[:12]
    assert card.n_parameters == sum(p.numel() for p in net.parameters()) and card.created
    assert json.loads((ckpt / "card.json").read_text()) == card.to_dict()
    readme = (ckpt / "README.md").read_text()
    assert readme.startswith("# tiny") and "| val_loss | 0.25 |" in readme and "tracked_flippers" in readme
    assert "![loss curve](loss_curve.png)" in readme and "| s1 | train | `abc` |" in readme
    img = Image.open(ckpt / "loss_curve.png")
    assert img.format == "PNG" and img.size == (640, 400)
    assert np.asarray(img.convert("RGB")).std() > 10  # something is drawn
    # a file path inside the folder works too
    load_checkpoint(ckpt / "model.safetensors")
    assert check_checkpoint_size(ckpt) < 50_000


def edit_card(ckpt: Path, **changes) -> None:
    d = json.loads((ckpt / "card.json").read_text())
    d.update(changes)
    (ckpt / "card.json").write_text(json.dumps(d))


def rewrite_weights(ckpt: Path, state: dict) -> None:
    save_file(state, ckpt / "model.safetensors")
    edit_card(ckpt, weights_sha256=hashlib.sha256((ckpt / "model.safetensors").read_bytes()).hexdigest())


def test_wrong_task_and_robot(ckpt):
    with pytest.raises(ValueError, match="is a 'tiny' model, not 'holds'"):
        load_checkpoint(ckpt, task="holds")
    with pytest.raises(ValueError, match="trained for robot 'tracked_flippers', not 'quadruped'"):
        load_checkpoint(ckpt, robot="quadruped")


def test_missing_files(ckpt, tmp_path):
    with pytest.raises(ValueError, match="checkpoint folder .* not found"):
        load_checkpoint(tmp_path / "nope")
    (ckpt / "model.safetensors").unlink()
    with pytest.raises(ValueError, match="model.safetensors not found"):
        load_checkpoint(ckpt)
    (ckpt / "card.json").unlink()
    with pytest.raises(ValueError, match="card.json not found"):
        load_checkpoint(ckpt)


def test_bad_cards(ckpt):
    good = (ckpt / "card.json").read_text()
    (ckpt / "card.json").write_text("{not json")
    with pytest.raises(ValueError, match="card.json is not valid JSON"):
        load_checkpoint(ckpt)
    d = json.loads(good)
    del d["robot"], d["weights_sha256"]
    (ckpt / "card.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="missing the field.*robot, weights_sha256"):
        load_checkpoint(ckpt)
    (ckpt / "card.json").write_text(good)
    edit_card(ckpt, colour="red")
    with pytest.raises(ValueError, match="unknown field.*colour"):
        load_checkpoint(ckpt)
    (ckpt / "card.json").write_text(good)
    edit_card(ckpt, format_version=99)
    with pytest.raises(ValueError, match="format_version 99 is not supported"):
        load_checkpoint(ckpt)


def test_unknown_architecture_and_bad_kwargs(ckpt):
    edit_card(ckpt, architecture={"name": "no_such_net", "kwargs": {}})
    with pytest.raises(ValueError, match="unknown architecture 'no_such_net'.*test_tiny_conv"):
        load_checkpoint(ckpt)
    edit_card(ckpt, architecture={"name": "test_tiny_conv", "kwargs": {"depth": 3}})
    with pytest.raises(ValueError, match="does not accept the kwargs"):
        load_checkpoint(ckpt)
    edit_card(ckpt, architecture={"name": "no_such_net", "kwargs": {}, "module": "terrainstudio.no_such_module"})
    with pytest.raises(ValueError, match="cannot be imported"):
        load_checkpoint(ckpt)


def test_sha_mismatch_and_corrupted_file(ckpt):
    data = bytearray((ckpt / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (ckpt / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256 of model.safetensors .* the card says .*changed or corrupted"):
        load_checkpoint(ckpt)
    (ckpt / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00garbage, not json")
    edit_card(ckpt, weights_sha256=hashlib.sha256((ckpt / "model.safetensors").read_bytes()).hexdigest())
    with pytest.raises(ValueError, match="not a valid safetensors file"):
        load_checkpoint(ckpt)


def test_tensor_names_and_shapes_checked(ckpt):
    state = {k: v.clone() for k, v in TinyNet(8).state_dict().items()}
    missing = {k: v for k, v in state.items() if k != "conv2.bias"}
    rewrite_weights(ckpt, missing)
    with pytest.raises(ValueError, match="tensors missing from the weights: conv2.bias"):
        load_checkpoint(ckpt)
    rewrite_weights(ckpt, {**state, "conv3.weight": torch.zeros(2)})
    with pytest.raises(ValueError, match="tensors the network does not have: conv3.weight"):
        load_checkpoint(ckpt)
    rewrite_weights(ckpt, TinyNet(4).state_dict())
    with pytest.raises(ValueError, match=r"shape mismatch: conv1.weight \(4, 1, 3, 3\) vs network \(8, 1, 3, 3\)"):
        load_checkpoint(ckpt)


def test_registry():
    @register_architecture("test_tiny_other")
    def other(width: int = 2) -> torch.nn.Module:
        return torch.nn.Linear(width, 1)

    register_architecture("test_tiny_other", other)  # the same factory again is fine
    with pytest.raises(ValueError, match="already registered"):
        register_architecture("test_tiny_other", lambda: torch.nn.Linear(1, 1))
    assert build_model({"name": "test_tiny_other", "kwargs": {"width": 3}}).in_features == 3

    @register_architecture("test_not_a_module")
    def bad():
        return 3

    with pytest.raises(ValueError, match="not a torch.nn.Module"):
        build_model({"name": "test_not_a_module"})


def test_checkpoint_size_limit(ckpt):
    (ckpt / "last").mkdir()
    (ckpt / "last" / "state.safetensors").write_bytes(b"\0" * 200_000)  # resume state does not count
    size = check_checkpoint_size(ckpt, max_bytes=100_000)
    with pytest.raises(ValueError, match="over the limit"):
        check_checkpoint_size(ckpt, max_bytes=size - 1)


def make_session(root: Path) -> Path:
    (root / "keyframes").mkdir(parents=True)
    (root / "manifest.json").write_text('{"format": "terrainstudio-session", "version": 1}')
    np.save(root / "keyframes" / "sparse.npy", np.arange(12, dtype=np.float32).reshape(3, 2, 2))
    (root / "cameras").mkdir()
    (root / "cameras" / "0.png").write_bytes(b"png-bytes")
    return root


def test_session_content_hash(tmp_path):
    s = make_session(tmp_path / "s")
    h = session_content_hash(s)
    assert len(h) == 16 and h == session_content_hash(s)
    # a copy elsewhere hashes the same; derived/ does not count
    c = tmp_path / "copy"
    shutil.copytree(s, c)
    (c / "derived").mkdir()
    (c / "derived" / "x.npy").write_bytes(b"cache")
    assert session_content_hash(c) == h
    # same size, other bytes in an array file: another hash
    arr = np.load(c / "keyframes" / "sparse.npy")
    arr[0, 0, 0] = 42.0
    time.sleep(0.01)
    np.save(c / "keyframes" / "sparse.npy", arr)
    assert session_content_hash(c) != h
    # the manifest counts too
    shutil.rmtree(c)
    shutil.copytree(s, c)
    (c / "manifest.json").write_text('{"format": "terrainstudio-session", "version": 2}')
    assert session_content_hash(c) != h
    with pytest.raises(ValueError, match="not a session folder"):
        session_content_hash(tmp_path)
    e = data_entry(s, split="val")
    assert e == {"name": "s", "path": str(s), "hash": h, "split": "val"}


def test_session_content_hash_of_a_sample_run_is_fast_and_stable():
    run = REPO / "sample_data" / "indoor_obstacles"
    if not run.is_dir():
        pytest.skip("sample_data is absent")
    t0 = time.perf_counter()
    h = session_content_hash(run)
    assert time.perf_counter() - t0 < 5.0
    assert session_content_hash(run) == h


def test_git_commit(tmp_path):
    c = git_commit(REPO)
    if (REPO / ".git").exists():
        assert c is not None and len(c) == 40 and int(c, 16) >= 0
    assert git_commit(tmp_path) is None


def test_write_card_adds_metrics_and_keeps_weights(ckpt):
    from terrainstudio.learn.checkpoint import read_card, write_card

    card = read_card(ckpt)
    card.metrics["table_i"] = {"roll_rms_deg": 1.5}
    card.metrics["heightmap_rms_m"] = 0.031
    write_card(ckpt, card)
    _, again = load_checkpoint(ckpt)
    assert again.metrics["table_i"] == {"roll_rms_deg": 1.5}
    assert "| heightmap_rms_m | 0.031 |" in (ckpt / "README.md").read_text()
    card.weights_sha256 = "0" * 64
    with pytest.raises(ValueError, match="weights_sha256"):
        write_card(ckpt, card)
