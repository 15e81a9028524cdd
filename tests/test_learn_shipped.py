"""The shipped support checkpoints (models/) on held-out simulated runs: issue 13's done-criterion.

Every support checkpoint in ``models/`` is evaluated by ``evaluate_support`` on two runs simulated
here with a seed the training script does not use (``terrainstudio simulate --seed 7 --duration
20 --no-camera``: the maps and visual features come from the lidar, as in scripts/train_models.sh;
the test checks that no checkpoint's training data has the same content hash):

* Table I (``indoor_obstacles``, rigid): heightmap RMS ``li > r >= r+kkt`` and r+kkt's roll, pitch,
  z RMS no worse than r's;
* Table II (``outdoor_flexible``, flexible, against the true support): the shipped soft r+kkt
  model against r trained on the same flexible runs (``flexible_r``; the rigid r when there is
  none). Issue 13's target (roll, pitch and z each -50 %, support error -20 %) is measured on four
  60 s held-out runs in the README / docs/LEARN.md; this 20 s run (10 keyframes) is too short for
  roll (measured: roll -15 %, pitch -57 %, z -78 %, support -50 %), so it asserts, with slack:
  z halved, pitch cut by 40 %, the support error by the target's 20 %, and roll no worse than r.

Margins: a strict ordering must hold by :data:`STRICT_MARGIN` (li at least 5 % above r); a "no
worse" one within :data:`NO_WORSE_TOL` (a tie in expectation, so the tolerance absorbs the noise of
one short run: r+kkt at most 5 % above r on the heightmap, 10 % on each pose row). Reductions are
the ones named above (``FLEX_POSE_CUT``, ``FLEX_PITCH_REACHED``, ``FLEX_HM_REACHED``). The test is skipped only while ``models/`` holds
no support checkpoint (``TERRAINSTUDIO_TEST_MODELS=DIR`` evaluates the checkpoints of DIR instead).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
MODELS = Path(os.environ.get("TERRAINSTUDIO_TEST_MODELS", REPO / "models"))  # another folder of candidates
HELD_OUT_SEED = 7
DURATION_S = 20
KEYFRAMES = 10  # evenly spaced keyframes per run (of 20)
STRICT_MARGIN = 0.05
NO_WORSE_TOL = {"heightmap": 0.05, "roll": 0.10, "pitch": 0.10, "z": 0.10}
FLEX_POSE_CUT = 0.50  # z
FLEX_PITCH_REACHED = 0.40  # measured -57 % on this run
FLEX_HM_REACHED = 0.20  # the target; measured -50 % on this run


def _support_checkpoints() -> list[Path]:
    from terrainstudio.learn.checkpoint import read_card

    if not MODELS.is_dir():
        return []
    out = []
    for p in sorted(MODELS.iterdir()):
        if (p / "card.json").is_file() and read_card(p).task == "support":
            out.append(p)
    return out


@pytest.fixture(scope="session")
def checkpoints() -> list[Path]:
    cps = _support_checkpoints()
    if not cps:
        why = f"{MODELS} does not exist" if not MODELS.is_dir() else f"{MODELS} holds no support checkpoint (no */card.json with task 'support')"
        print(f"test_learn_shipped skipped: {why}")
        pytest.skip(why)
    return cps


@pytest.fixture(scope="session")
def held_out(tmp_path_factory) -> dict[str, Path]:
    """The two held-out runs, simulated through the command line (no camera: faster, same maps)."""
    from terrainstudio.cli import app

    out = tmp_path_factory.mktemp("held_out")
    runs = {}
    for world in ("indoor_obstacles", "outdoor_flexible"):
        res = CliRunner().invoke(app, ["simulate", "--world", world, "--seed", str(HELD_OUT_SEED),
                                       "--duration", str(DURATION_S), "--no-camera", "--out", str(out)])
        assert res.exit_code == 0, res.output
        runs[world] = out / f"{world}_s{HELD_OUT_SEED}"
        assert (runs[world] / "manifest.json").is_file(), res.output
    return runs


@pytest.fixture(scope="session")
def result(checkpoints, held_out) -> dict:
    from terrainstudio.learn.support.evaluate import evaluate_support, format_text

    res = evaluate_support(checkpoints, [held_out["indoor_obstacles"], held_out["outdoor_flexible"]], keyframes=KEYFRAMES)
    print(format_text(res))
    return res


def _role(m: dict) -> str:
    """``"r"``, ``"r+p"``, ``"r+kkt"`` or ``"soft r+kkt"`` of a column's method entry."""
    method = " ".join(w for w in m["method"].split() if w != "soft")
    return f"soft {method}" if m["soft"] else method


def _pick(res: dict, role: str, table: str) -> str:
    """The column playing ``role`` in ``table``: among several, the one trained on runs of the
    table's world (doc 000 trains every Table II method on the flexible data), else the first."""
    world = res["tables"][table]["sessions"][0].rsplit("_s", 1)[0]
    cands = [c for c, m in res["methods"].items() if c != "li" and _role(m) == role]
    assert cands, f"models/ has no {role!r} checkpoint (methods: {[(c, _role(m)) for c, m in res['methods'].items()]})"
    same = [c for c in cands if any(str(n).startswith(world) for n in res["methods"][c].get("data", []))]
    return (same or cands)[0]


def test_held_out_runs_were_not_trained_on(checkpoints, held_out):
    from terrainstudio.learn.checkpoint import read_card, session_content_hash

    hashes = {session_content_hash(p): p.name for p in held_out.values()}
    for cp in checkpoints:
        card = read_card(cp)
        assert card.robot == "tracked_flippers", cp
        used = {d.get("hash") for d in card.data}
        clash = sorted(hashes[h] for h in used if h in hashes)
        assert not clash, f"{cp.name} was trained on the held-out run(s) {clash}: pick other training seeds"


def test_table_i_rigid_ordering(result):
    t = result["tables"]["rigid"]
    assert t is not None and t["sessions"] == [f"indoor_obstacles_s{HELD_OUT_SEED}"], result["sessions"]
    a = t["blocks"]["all"]
    r, kkt = _pick(result, "r", "rigid"), _pick(result, "r+kkt", "rigid")
    assert a["heightmap"]["li"] > (1 + STRICT_MARGIN) * a["heightmap"][r], a["heightmap"]
    assert a["heightmap"][kkt] <= (1 + NO_WORSE_TOL["heightmap"]) * a["heightmap"][r], a["heightmap"]
    for row in ("roll", "pitch", "z"):
        assert a[row][kkt] <= (1 + NO_WORSE_TOL[row]) * a[row][r], (row, a[row])


def _table_ii(result):
    t = result["tables"]["flexible"]
    assert t is not None and t["sessions"] == [f"outdoor_flexible_s{HELD_OUT_SEED}"], result["sessions"]
    assert t["reference"] == "truth_support"
    r, soft = _pick(result, "r", "flexible"), _pick(result, "soft r+kkt", "flexible")
    return t["blocks"]["all"], r, soft


def test_table_ii_soft_model_lowers_z_pitch_and_support_error(result):
    """The shipped soft r+kkt model on the held-out flexible run against r (measured at seed 7, 20 s:
    roll -15 %, pitch -57 %, z -78 %, support error -50 %), asserted with slack: z at least halved,
    pitch cut by 40 %, the error against the true support by 20 %, roll no worse."""
    a, r, soft = _table_ii(result)
    assert a["roll"][soft] <= a["roll"][r], a["roll"]
    assert a["z"][soft] <= (1 - FLEX_POSE_CUT) * a["z"][r], a["z"]
    assert a["pitch"][soft] <= (1 - FLEX_PITCH_REACHED) * a["pitch"][r], a["pitch"]
    assert a["heightmap"][soft] <= (1 - FLEX_HM_REACHED) * a["heightmap"][r], a["heightmap"]
