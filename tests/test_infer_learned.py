"""Checkpoints of a models folder register as inference methods (version = checkpoint hash); their
maps are the network's forward pass on each keyframe; the pose is solved on them; bad checkpoints
give clear errors and break nothing else."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from terrainstudio.infer.registry import get_method, list_methods
from terrainstudio.workspace import Workspace


def _card(name: str, robot: str, channels: list[str]):
    from terrainstudio.learn.checkpoint import ModelCard

    return ModelCard(name=name, task="support", method="r", robot=robot,
                     architecture={"name": "support_rigid_v1", "kwargs": {"in_channels": len(channels), "width": 4}},
                     input_channels=channels, data=[], config={}, git_commit=None, metrics={}, train_time_s=0.0,
                     n_parameters=0, weights_sha256="", created="")


@pytest.fixture(scope="module")
def models(tmp_path_factory, small_session):
    """A models folder with one valid checkpoint of the session's robot (``tiny_r``), one of another
    robot (``other_robot``), one with corrupted weights (``corrupt``) and a folder without a card."""
    from terrainstudio.learn.checkpoint import save_checkpoint
    from terrainstudio.learn.support.networks import RigidTerrainNet
    from terrainstudio.sessions import SessionReader

    robot = SessionReader(small_session).robot_name
    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    net = RigidTerrainNet(2, width=4)
    save_checkpoint(d / "tiny_r", net, _card("tiny_r", robot, ["height", "known"]))
    save_checkpoint(d / "other_robot", net, _card("other_robot", "no_such_robot", ["height", "known"]))
    save_checkpoint(d / "corrupt", net, _card("corrupt", robot, ["height", "known"]))
    w = d / "corrupt" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    (d / "not_a_model").mkdir()
    yield d, net
    from terrainstudio.infer.registry import unregister_method

    for name in ("tiny_r", "other_robot", "corrupt"):
        unregister_method(name)


def test_checkpoints_register_with_their_hash_as_version(models):
    from terrainstudio.infer.methods.learned import register_model_dirs
    from terrainstudio.learn.checkpoint import checkpoint_hash

    d, _ = models
    got = {m.name for m in register_model_dirs([d])}
    assert {"tiny_r", "other_robot", "corrupt"} <= got and "not_a_model" not in got
    m = get_method("tiny_r")
    assert m.kind == "map" and m.version == checkpoint_hash(d / "tiny_r") and m.info["learned"]
    assert m.info["card"]["robot"] and "predict support terrain" in m.title
    assert any(x.name == "tiny_r" for x in list_methods())


@pytest.fixture()
def ws(models, small_session, copy_session):
    """A Workspace on a private copy of the small session, with the module's models offered."""
    w = Workspace(copy_session(small_session).parent)
    w.add_models([models[0]])
    yield w
    w.close()


def test_prediction_job_equals_the_forward_pass_and_the_pose_solves_on_it(models, ws):
    from terrainstudio.sessions import SessionReader

    net = models[1]
    s = ws.data_dir / "run"
    job = ws.submit_inference("run", "tiny_r", "all")
    assert ws.jobs.wait(job.id, 120).status == "done", job.error
    r = SessionReader(s)
    for kf in range(len(r.keyframe_indices)):
        hm = r.input_heightmap(kf).elevation
        known = np.isfinite(hm)
        x = torch.from_numpy(np.stack([np.where(known, hm, 0.0), known.astype(np.float32)])[None].astype(np.float32))
        with torch.no_grad():
            want = net(x)[0].numpy()
        got = ws.cached_maps("run", kf)["tiny_r"].elevation
        np.testing.assert_allclose(got, want, atol=1e-5)
    pose = ws.submit_inference("run", "pose", "keyframes", {"map": "tiny_r"})
    assert ws.jobs.wait(pose.id, 120).status == "done", pose.error
    assert "tiny_r" in ws.cached_poses("run")
    res = ws.results("run")
    assert res["table"]["blocks"]["all"]["heightmap"]["tiny_r"] is not None and "tiny_r" in res["pose_errors"]


def test_a_retrained_model_does_not_reuse_old_results(models, small_session, copy_session, tmp_path):
    """The pose solved on a model's maps is keyed by the model's version too."""
    from terrainstudio.infer.cache import ResultCache
    from terrainstudio.infer.methods.learned import register_model_dirs
    from terrainstudio.learn.checkpoint import save_checkpoint
    from terrainstudio.learn.support.networks import RigidTerrainNet
    from terrainstudio.sessions import SessionReader

    d, _ = models
    robot = SessionReader(small_session).robot_name
    mine = tmp_path / "m"
    shutil.copytree(d / "tiny_r", mine / "tiny_r")
    register_model_dirs([mine])
    pose = get_method("pose")
    r = SessionReader(small_session)
    before = ResultCache(r).folder(pose, pose.resolve_params({"map": "tiny_r"}))
    torch.manual_seed(1)
    save_checkpoint(mine / "tiny_r", RigidTerrainNet(2, width=4), _card("tiny_r", robot, ["height", "known"]))
    register_model_dirs([mine])
    after = ResultCache(r).folder(pose, pose.resolve_params({"map": "tiny_r"}))
    assert before != after
    register_model_dirs([d])  # back to the module's model for the other tests


def test_bad_checkpoints_fail_their_job_with_a_clear_error(ws):
    other = ws.submit_inference("run", "other_robot", "all")
    assert ws.jobs.wait(other.id, 60).status == "failed"
    assert "no_such_robot" in other.error and "robot" in other.error
    bad = ws.submit_inference("run", "corrupt", "all")
    assert ws.jobs.wait(bad.id, 60).status == "failed"
    assert "safetensors" in bad.error.lower() or "corrupt" in bad.error.lower(), bad.error
    ok = ws.submit_inference("run", "li", "all")  # nothing else broke
    assert ws.jobs.wait(ok.id, 60).status == "done"


def test_a_broken_card_is_listed_with_its_reason(tmp_path):
    from terrainstudio.infer.methods.learned import LOAD_ERRORS, register_model_dirs

    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "card.json").write_text("{not json")
    (bad / "model.safetensors").write_bytes(b"")
    assert register_model_dirs([tmp_path]) == []
    assert "JSONDecodeError" in LOAD_ERRORS[str(bad)] or "Expecting" in LOAD_ERRORS[str(bad)]
    clash = tmp_path / "li"
    shutil.copytree(bad, clash)
    (clash / "card.json").write_text(json.dumps({"task": "support", "name": "li"}))
    register_model_dirs([tmp_path])
    assert get_method("li").version == "1"  # a checkpoint folder cannot replace a built-in method
    assert "taken" in LOAD_ERRORS[str(clash)]
