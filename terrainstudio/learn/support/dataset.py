"""Doc 000 support-terrain samples from sessions: one sample per keyframe (lazy, via SessionReader).

A sample (a dict of numpy arrays) is one keyframe map, optionally cropped and flipped:

* ``input`` ``(C, H, W)`` float32: sparse heights (NaN -> 0), the known-cell mask (1 known, 0
  unknown), then the session's visual feature channels (NaN -> 0) when ``features=True``;
  channel names in :attr:`SupportDataset.input_channels`;
* ``target`` ``(H, W)`` the ground-truth dense map (NaN unknown);
* ``support`` ``(H, W)`` the true support layer (simulated runs, ``truth/``) or all NaN;
* ``poses`` ``(P, 6)`` ``[x, y, z, roll, pitch, yaw]`` of the frames that stand on this map, in
  the keyframe's robot-centric frame (x, y rotated by ``-yaw_kf``, z minus ``z_kf``, yaw minus
  ``yaw_kf``; the frame the map's heights are in), padded to ``max_poses`` with zeros;
  ``pose_mask`` ``(P,)`` marks the real ones; ``joints`` ``(P, J)`` their joint angles;
* ``center`` ``(2,)`` the (crop's) map centre in the keyframe frame, ``resolution``,
  ``session``, ``keyframe``.

Which poses: every frame of the run whose base_link lies on the (cropped) map at least
``margin`` metres from its edge (the terrain is static, so a frame recorded before or after the
keyframe constrains the map as well as the keyframe's own frames do). ``pose_source="truth"``
(default ``"auto"``: truth when the session has it) takes the simulator's noise-free poses
(``truth/frame_pose.npy``) of the frames, expressed relative to the *recorded* keyframe pose the
map was cropped at; real recordings have only the recorded (SLAM) poses.

Quasi-static poses (``max_pose_rate``): doc 000's first-principle model is a static equilibrium
(eq. 5), so a frame whose roll or pitch changes faster than ``max_pose_rate`` (deg/s; central
differences of the chosen poses over the session's timestamps) is no equilibrium of any terrain
(the robot tips over an edge or falls off a step) and its pose is left out of the sample's poses
(the KKT and pose-predicting losses); ``None`` keeps every frame (doc 000). The crops still follow
every frame's path.

Augmentation (``augment=True``): a random crop of ``crop`` cells centred near a random pose of the
run on the map (so crops follow the robot's path), and a random mirror ``y -> -y`` that keeps the
physics valid: heights flip along axis 1, the centre's and each pose's y, roll and yaw change
sign, pitch and z stay, and the joints of the left and right side swap (``joint_mirror``, derived
from the joint names ``*_left`` / ``*_right``; no mirror when a robot has unpaired joints).
Without augmentation the crop is centred on the keyframe's base_link (the evaluated region).

Example:
    >>> ds = SupportDataset(["sample_data/indoor_obstacles"], crop=64)
    >>> s = ds[0]
    >>> s["input"].shape, s["target"].shape, s["poses"].shape[1]
    ((2, 64, 64), (64, 64), 6)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from terrainstudio.core.poses import relative_pose

__all__ = ["SupportDataset", "collate_support", "mirror_sample", "joint_mirror_permutation", "quasi_static_frames",
           "attitude_rates"]


def attitude_rates(poses: np.ndarray, timestamps_ns: np.ndarray) -> np.ndarray:
    """``(N, 2)`` roll and pitch rates (deg/s) of ``poses (N, 6)`` at ``timestamps_ns (N,)``: central
    differences (one-sided at the ends) of the unwrapped angles; 0 for a single frame."""
    poses = np.asarray(poses, float).reshape(-1, 6)
    t = np.asarray(timestamps_ns, np.float64).reshape(-1) * 1e-9
    if len(t) != len(poses):
        raise ValueError(f"timestamps: expected one per pose ({len(poses)}), found {len(t)}")
    if len(t) < 2:
        return np.zeros((len(t), 2))
    if np.any(np.diff(t) <= 0):
        raise ValueError("timestamps: expected strictly increasing times")
    ang = np.unwrap(poses[:, 3:5], axis=0)
    return np.degrees(np.gradient(ang, t, axis=0))


def quasi_static_frames(poses: np.ndarray, timestamps_ns: np.ndarray, max_rate: float | None) -> np.ndarray:
    """``(N,)`` bool: the frames whose roll and pitch rates are both at most ``max_rate`` deg/s
    (every frame when ``max_rate`` is None)."""
    n = len(np.asarray(poses).reshape(-1, 6))
    if max_rate is None:
        return np.ones(n, bool)
    if not float(max_rate) > 0:
        raise ValueError(f"max_pose_rate: expected a positive rate in deg/s or None, found {max_rate!r}")
    return np.all(np.abs(attitude_rates(poses, timestamps_ns)) <= float(max_rate), axis=1)


def joint_mirror_permutation(joint_names: list[str]) -> np.ndarray | None:
    """Index permutation that swaps each ``*left*`` joint with its ``*right*`` twin (None if unpaired)."""
    names = list(joint_names)
    perm = np.arange(len(names))
    for i, n in enumerate(names):
        if "left" in n:
            twin = n.replace("left", "right")
        elif "right" in n:
            twin = n.replace("right", "left")
        else:
            return None  # a joint on the axis of symmetry would need its own mirror rule
        if twin not in names:
            return None
        perm[i] = names.index(twin)
    return perm


def mirror_sample(sample: dict, joint_perm: np.ndarray) -> dict:
    """The mirror image ``y -> -y`` of a sample (see the module docstring); a new dict."""
    out = dict(sample)
    for k in ("input", "target", "support"):
        out[k] = np.ascontiguousarray(sample[k][..., ::-1])
    p = sample["poses"].copy()
    p[:, 1] *= -1.0
    p[:, 3] *= -1.0
    p[:, 5] *= -1.0
    out["poses"] = p
    out["joints"] = np.ascontiguousarray(sample["joints"][:, joint_perm])
    c = np.array(sample["center"], np.float32).copy()
    c[1] *= -1.0
    out["center"] = c
    return out


class _SessionIndex:
    """What a dataset needs of one session, read once (small arrays); maps stay memory-mapped."""

    def __init__(self, path: Path, pose_source: str, max_pose_rate: float | None = None):
        from terrainstudio.sessions import SessionReader

        self.path = Path(path)
        self.reader = SessionReader(self.path, validate=False)
        r = self.reader
        if len(r.keyframe_indices) == 0:
            raise ValueError(f"{self.path}: the session has no keyframes (no maps to learn from)")
        g = r.keyframe_grid
        self.shape = tuple(g["shape"])
        self.resolution = float(g["resolution"])
        self.center = np.asarray(g["center"], float)
        self.kf_frames = np.asarray(r.keyframe_indices, int)
        recorded = np.asarray(r.poses, float)
        truth = r.truth_poses
        if pose_source == "auto":
            pose_source = "truth" if truth is not None else "recorded"
        if pose_source == "truth" and truth is None:
            raise ValueError(f"{self.path}: pose_source 'truth' but the session has no truth/frame_pose.npy")
        self.pose_source = pose_source
        self.kf_ref = recorded[self.kf_frames]  # the maps are cropped at the recorded keyframe poses
        self.frame_poses = np.asarray(truth if pose_source == "truth" else recorded, float)
        self.pose_ok = np.ones(len(self.frame_poses), bool)  # the frames whose poses the losses may use
        if max_pose_rate is not None:
            try:
                self.pose_ok = quasi_static_frames(self.frame_poses, r.timestamps, max_pose_rate)
            except ValueError as e:  # timestamps that give no rates: name the session
                raise ValueError(f"{self.path}: {e}") from None
        j = r.joints
        self.joints = np.zeros((r.n_frames, 0), np.float32) if j is None else np.asarray(j, np.float32)
        self.joint_names = r.joint_names
        self.feature_names = r.feature_names
        self.robot_name = r.robot_name
        self.has_support = r.truth_support_heightmap(0) is not None


class SupportDataset(torch.utils.data.Dataset):
    """Doc 000 keyframe samples of one or more sessions (see the module docstring).

    Args:
        sessions: session folders.
        crop: crop size in cells (a multiple of 4 for the networks) or None for the whole map.
        augment: random crops along the path and random mirrors (training); else centred, unflipped.
        features: add the sessions' visual feature channels (every session must have the same ones).
        max_poses: poses per sample (padded; a random subset when more stand on the crop).
        margin: minimum distance (m) of a pose from the crop's edge.
        pose_source: ``"auto"``, ``"truth"`` or ``"recorded"``.
        keyframes: optional ``{session_index: keyframe positions}``: only these (a session left out of
            the dict contributes none; splits).
        seed: base seed of the augmentation (``set_epoch`` reseeds per epoch).
        max_pose_rate: leave out the poses of frames whose roll or pitch rate exceeds this (deg/s);
            None: every frame (see the module docstring).
    """

    def __init__(
        self,
        sessions,
        crop: int | None = 128,
        augment: bool = False,
        features: bool = False,
        max_poses: int = 32,
        margin: float = 0.8,
        pose_source: str = "auto",
        keyframes: dict | None = None,
        seed: int = 0,
        max_pose_rate: float | None = None,
    ):
        if isinstance(sessions, (str, Path)):
            sessions = [sessions]
        if not sessions:
            raise ValueError("sessions: expected at least one session folder")
        if pose_source not in ("auto", "truth", "recorded"):
            raise ValueError(f"pose_source: expected 'auto', 'truth' or 'recorded', found {pose_source!r}")
        if crop is not None and (int(crop) < 8 or int(crop) % 4):
            raise ValueError(f"crop: expected a multiple of 4 of at least 8 cells or None, found {crop!r}")
        if max_pose_rate is not None and not float(max_pose_rate) > 0:
            raise ValueError(f"max_pose_rate: expected a positive rate in deg/s or None, found {max_pose_rate!r}")
        self.max_pose_rate = None if max_pose_rate is None else float(max_pose_rate)
        self.sessions = [_SessionIndex(Path(p), pose_source, self.max_pose_rate) for p in sessions]
        robots = {s.robot_name for s in self.sessions}
        if len(robots) != 1:
            raise ValueError(f"sessions: expected one robot, found {sorted(robots)}")
        self.robot_name = robots.pop()
        self.features = bool(features)
        names = [tuple(s.feature_names) for s in self.sessions]
        if self.features:
            if not names[0] or len(set(names)) != 1:
                raise ValueError(f"features: every session needs the same visual feature channels, found {sorted(set(names))}")
        self.feature_names = list(names[0]) if self.features else []
        self.input_channels = ["height", "known"] + self.feature_names
        self.crop = None if crop is None else int(crop)
        self.augment = bool(augment)
        self.max_poses = int(max_poses)
        self.margin = float(margin)
        self.seed = int(seed)
        self.epoch = 0
        self.joint_names = self.sessions[0].joint_names
        self.joint_perm = joint_mirror_permutation(self.joint_names)
        self.items = []
        for si, s in enumerate(self.sessions):
            kfs = np.arange(len(s.kf_frames)) if keyframes is None else np.asarray(keyframes.get(si, []), int)
            self.items.extend((si, int(k)) for k in kfs)

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def pose_sources(self) -> list[str]:
        return [s.pose_source for s in self.sessions]

    def _rng(self, idx: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, idx])

    def __getitem__(self, idx: int) -> dict:
        si, kf = self.items[idx]
        s = self.sessions[si]
        r = s.reader
        rng = self._rng(idx) if self.augment else None
        H, W = s.shape
        res = s.resolution
        rel = relative_pose(s.frame_poses, s.kf_ref[kf])
        # continuous cell index of each frame's base_link on the full map
        u = (rel[:, 0] - s.center[0]) / res + (H - 1) / 2
        v = (rel[:, 1] - s.center[1]) / res + (W - 1) / 2
        S = self.crop
        if S is None or S >= min(H, W):
            i0, j0, Sh, Sw = 0, 0, H, W
        else:
            Sh = Sw = S
            if rng is not None:
                m = self.margin / res
                on = np.nonzero((u >= m) & (u <= H - 1 - m) & (v >= m) & (v <= W - 1 - m))[0]
                k = int(rng.choice(on)) if on.size else int(s.kf_frames[kf])
                ci, cj = u[k] + rng.uniform(-S / 4, S / 4), v[k] + rng.uniform(-S / 4, S / 4)
            else:
                ci, cj = (H - 1) / 2, (W - 1) / 2
            i0 = int(np.clip(round(ci - (S - 1) / 2), 0, H - S))
            j0 = int(np.clip(round(cj - (S - 1) / 2), 0, W - S))
        sl = (slice(i0, i0 + Sh), slice(j0, j0 + Sw))
        sparse = np.asarray(r.input_heightmap(kf).elevation, np.float32)[sl]
        known = np.isfinite(sparse)
        chans = [np.where(known, sparse, 0.0), known.astype(np.float32)]
        if self.features:
            f = np.asarray(r.input_features(kf), np.float32)[(slice(None),) + sl]
            chans.extend(np.nan_to_num(f, nan=0.0))
        target = np.asarray(r.ground_truth_heightmap(kf).elevation, np.float32)[sl]
        sup = r.truth_support_heightmap(kf) if s.has_support else None
        support = np.full((Sh, Sw), np.nan, np.float32) if sup is None else np.asarray(sup.elevation, np.float32)[sl]
        cx = s.center[0] + (i0 + (Sh - 1) / 2 - (H - 1) / 2) * res
        cy = s.center[1] + (j0 + (Sw - 1) / 2 - (W - 1) / 2) * res
        m = self.margin / res
        lu, lv = u - i0, v - j0
        on = np.nonzero((lu >= m) & (lu <= Sh - 1 - m) & (lv >= m) & (lv <= Sw - 1 - m) & s.pose_ok)[0]
        P = self.max_poses
        if on.size > P:
            on = np.sort(rng.choice(on, P, replace=False)) if rng is not None else on[np.linspace(0, on.size - 1, P).round().astype(int)]
        poses = np.zeros((P, 6), np.float32)
        joints = np.zeros((P, s.joints.shape[1]), np.float32)
        mask = np.zeros(P, bool)
        poses[: on.size] = rel[on]
        joints[: on.size] = s.joints[on]
        mask[: on.size] = True
        sample = {
            "input": np.stack(chans).astype(np.float32),
            "target": target,
            "support": support,
            "poses": poses,
            "joints": joints,
            "pose_mask": mask,
            "center": np.array([cx, cy], np.float32),
            "resolution": np.float32(res),
            "session": s.reader.name,
            "keyframe": kf,
        }
        if rng is not None and self.joint_perm is not None and rng.random() < 0.5:
            sample = mirror_sample(sample, self.joint_perm)
        return sample

    def data_info(self) -> list[dict]:
        """``[{"name", "path", "pose_source", "keyframes"}]`` of the sessions (for model cards)."""
        out = []
        for si, s in enumerate(self.sessions):
            out.append({"name": s.reader.name, "path": str(s.path), "pose_source": s.pose_source,
                        "keyframes": sum(1 for a, _ in self.items if a == si)})
        return out


def collate_support(samples: list[dict]) -> dict:
    """Stack samples into a batch: tensors batch first; ``session`` / ``keyframe`` as lists.

    Poses are padded to the largest ``P`` of the batch (samples of one dataset share ``max_poses``).
    """
    P = max(s["poses"].shape[0] for s in samples)

    def pad(a, fill=0):
        if a.shape[0] == P:
            return a
        out = np.full((P,) + a.shape[1:], fill, a.dtype)
        out[: a.shape[0]] = a
        return out

    return {
        "input": torch.from_numpy(np.stack([s["input"] for s in samples])),
        "target": torch.from_numpy(np.stack([s["target"] for s in samples])),
        "support": torch.from_numpy(np.stack([s["support"] for s in samples])),
        "poses": torch.from_numpy(np.stack([pad(s["poses"]) for s in samples])),
        "joints": torch.from_numpy(np.stack([pad(s["joints"]) for s in samples])),
        "pose_mask": torch.from_numpy(np.stack([pad(s["pose_mask"], False) for s in samples])),
        "center": torch.from_numpy(np.stack([s["center"] for s in samples])),
        "resolution": float(samples[0]["resolution"]),
        "session": [s["session"] for s in samples],
        "keyframe": [int(s["keyframe"]) for s in samples],
    }
