"""The robot as a set of mass points ``(p_i, m_i)`` in ``base_link`` (doc 000 sec. III-B1).

Articulated parts (flippers, legs) hang on revolute joints. Every point is stored at **zero joint
angles** and attached to at most one joint; a joint has a parent joint (or the body), a pivot and an
axis, both given in ``base_link`` at zero angles. Forward kinematics is the product of exponentials

    p(theta) = E_root(theta_root) ... E_parent(theta_parent) E_j(theta_j) p(0),

``E_k`` being the rotation by ``theta_k`` about the axis of joint ``k`` through its pivot (right-hand
rule). Joint angles are radians. For the tracked robot a flipper angle is the rotation about
``base_link`` +y: a front flipper at ``-45 deg`` points up and forward, a hind flipper at
``+45 deg`` up and backward, exactly the signs of doc 002 Table 2.1.

Example:
    >>> from terrainstudio.robots import load_robot
    >>> robot = load_robot("tracked_flippers")
    >>> robot.points_at("front_obstacle").shape == robot.points.shape
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Joint", "RobotModel", "axis_angle_matrices"]


@dataclass(frozen=True)
class Joint:
    """A revolute joint.

    Attributes:
        name: joint name (as in recorded ``joint_names``).
        parent: index of the parent joint in ``RobotModel.joints``, or -1 for the body.
        pivot: ``(3,)`` a point on the axis, ``base_link`` at zero angles.
        axis: ``(3,)`` unit axis, ``base_link`` at zero angles.
        limits: ``(lower, upper)`` in rad, informative only.
    """

    name: str
    parent: int
    pivot: np.ndarray
    axis: np.ndarray
    limits: tuple[float, float] = (-np.pi, np.pi)


def axis_angle_matrices(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrices ``(*S, 3, 3)`` about unit ``axis: (3,)`` by ``angle: S``."""
    a = np.asarray(axis, float)
    th = np.asarray(angle, float)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s = np.sin(th)[..., None, None]
    c = np.cos(th)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


@dataclass
class RobotModel:
    """A robot's mass-point model.

    Attributes:
        name: robot name.
        points: ``(N, 3)`` float64 ``base_link`` points in the default configuration (the default
            mode if the robot has modes and one was chosen, else zero joint angles).
        masses: ``(N,)`` float64 kg (sum = ``total_mass``).
        parts: part name -> ``(K,)`` int64 indices into ``points``.
        joint_names: names of the joints, the order of joint-angle vectors.
        modes: mode name -> {joint name: angle rad} (doc 002 Table 2.1 for ``tracked_flippers``,
            a standing posture for legged robots).
        contact_parts: names of the parts that touch the ground (tracks, flippers, feet).
        length, width, height: extents (m) of ``points`` along x, y, z.
        total_mass: kg.
        foot_names: foot names (legged robots, else empty).
        foot_positions_nominal: ``(F, 3)`` ``base_link`` foot positions in the default configuration
            (``(0, 3)`` for robots without feet).
        joints: the :class:`Joint` definitions (same order as ``joint_names``).
        point_joint: ``(N,)`` int64 index of the joint each point hangs on (-1 = body).
        points_zero: ``(N, 3)`` points at zero joint angles.
        default_mode: the mode ``points`` is in (``None`` = zero angles).
        spacing: the point spacing used to build the model (m).
        mode_numbers: mode number (as in recorded ``flipper_mode``) -> mode name.
        foot_point_indices: ``(F,)`` index of each foot's point.
        meta: the description's other fields (source, body dimensions, ...).
    """

    name: str
    points: np.ndarray
    masses: np.ndarray
    parts: dict[str, np.ndarray]
    joint_names: list[str]
    modes: dict[str, dict[str, float]]
    contact_parts: list[str]
    length: float
    width: float
    height: float
    total_mass: float
    foot_names: list[str] = field(default_factory=list)
    foot_positions_nominal: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    joints: list[Joint] = field(default_factory=list)
    point_joint: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    points_zero: np.ndarray | None = None
    default_mode: str | None = None
    spacing: float = 0.1
    mode_numbers: dict[int, str] = field(default_factory=dict)
    foot_point_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, np.float64)
        self.masses = np.asarray(self.masses, np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.points.shape[0] == 0:
            raise ValueError(f"points: expected a non-empty (N, 3) array, found shape {self.points.shape}")
        N = self.points.shape[0]
        if self.masses.shape != (N,):
            raise ValueError(f"masses: expected shape ({N},), found {self.masses.shape}")
        if not np.all(np.isfinite(self.points)):
            raise ValueError("points: expected finite coordinates, found NaN or inf")
        if not (np.all(np.isfinite(self.masses)) and np.all(self.masses > 0)):
            raise ValueError(f"masses: expected positive finite kg, found min {self.masses.min()}")
        if self.points_zero is None:
            self.points_zero = self.points.copy()
        if self.point_joint.shape != (N,):
            self.point_joint = np.full(N, -1, np.int64)
        self.parts = {k: np.asarray(v, np.int64) for k, v in self.parts.items()}
        for k in self.contact_parts:
            if k not in self.parts:
                raise ValueError(f"contact_parts: expected names of parts {sorted(self.parts)}, found {k!r}")

    # ------------------------------------------------------------------ joint angles
    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def mode_angles(self, mode: str | int) -> np.ndarray:
        """``(J,)`` joint angles (rad) of a mode given by name or by its number (Table 2.1)."""
        name = self.resolve_mode(mode)
        angles = self.default_angles(zero=True)
        for j, jn in enumerate(self.joint_names):
            if jn in self.modes[name]:
                angles[j] = self.modes[name][jn]
        return angles

    def resolve_mode(self, mode: str | int) -> str:
        """The mode name for a name, a number (``3``) or a numeric string (``"3"``)."""
        if isinstance(mode, (int, np.integer)) or (isinstance(mode, str) and mode.strip().isdigit()):
            num = int(mode)
            if num in self.mode_numbers:
                return self.mode_numbers[num]
            raise ValueError(f"mode: expected one of the numbers {sorted(self.mode_numbers)} of robot {self.name!r}, found {num}")
        if mode not in self.modes:
            raise ValueError(f"mode: expected one of {sorted(self.modes)} for robot {self.name!r}, found {mode!r}")
        return mode

    def default_angles(self, zero: bool = False) -> np.ndarray:
        """``(J,)`` joint angles of the default configuration (zeros if ``zero`` or no default mode)."""
        if zero or self.default_mode is None:
            return np.zeros(self.n_joints)
        return self.mode_angles(self.default_mode)

    def joint_angles(self, spec=None) -> np.ndarray:
        """Normalise a joint-angle spec to ``(J,)`` or ``(B, J)`` float64.

        ``spec``: ``None`` (default configuration), a mode name / number, a dict joint name -> rad
        (missing joints take the default), or an array ``(J,)`` / ``(B, J)``.
        """
        if spec is None:
            return self.default_angles()
        if isinstance(spec, (str, int, np.integer)):
            return self.mode_angles(spec)
        if isinstance(spec, dict):
            angles = self.default_angles()
            for k, v in spec.items():
                if k not in self.joint_names:
                    raise ValueError(f"joint_angles: expected joint names from {self.joint_names}, found {k!r}")
                angles[self.joint_names.index(k)] = float(v)
            return angles
        a = np.asarray(spec, np.float64)
        J = self.n_joints
        if a.ndim not in (1, 2) or a.shape[-1] != J:
            raise ValueError(f"joint_angles: expected shape ({J},) or (B, {J}) for joints {self.joint_names}, found {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("joint_angles: expected finite angles (rad), found NaN or inf")
        return a

    def points_at(self, joint_angles=None) -> np.ndarray:
        """Body-frame points for given joint angles.

        Args:
            joint_angles: ``(J,)`` or ``(B, J)`` rad, a dict joint name -> rad, a mode name/number,
                or ``None`` for the default configuration.

        Returns:
            ``(N, 3)`` for a single configuration, ``(B, N, 3)`` for a batch.
        """
        a = self.joint_angles(joint_angles)
        single = a.ndim == 1
        A = a[None] if single else a
        B = A.shape[0]
        P = np.broadcast_to(self.points_zero, (B, self.n_points, 3)).copy()
        if self.n_joints:
            # subtree membership: point i is moved by joint k if k is on its chain
            for k in self._joints_deepest_first():
                idx = self._subtree_points[k]
                if idx.size == 0:
                    continue
                jt = self.joints[k]
                R = axis_angle_matrices(jt.axis, A[:, k])  # (B, 3, 3)
                rel = P[:, idx] - jt.pivot
                P[:, idx] = np.einsum("bij,bnj->bni", R, rel) + jt.pivot
        return P[0] if single else P

    def contact_point_indices(self) -> np.ndarray:
        """Sorted ``(K,)`` indices of the points of the contact parts."""
        if not self.contact_parts:
            return np.arange(self.n_points)
        return np.unique(np.concatenate([self.parts[p] for p in self.contact_parts]))

    def points_with_feet(self, foot_positions) -> np.ndarray:
        """Default-configuration points with the foot points moved to measured positions.

        Legged robots' contacts come from recorded kinematics (doc 001): pass the feet in
        ``base_link``.

        Args:
            foot_positions: ``(F, 3)`` or ``(B, F, 3)`` in ``base_link``, order ``foot_names``.

        Returns:
            ``(N, 3)`` or ``(B, N, 3)``.
        """
        F = len(self.foot_names)
        f = np.asarray(foot_positions, np.float64)
        if F == 0:
            raise ValueError(f"foot_positions: robot {self.name!r} has no feet")
        if f.shape[-2:] != (F, 3) or f.ndim not in (2, 3):
            raise ValueError(f"foot_positions: expected shape ({F}, 3) or (B, {F}, 3) for feet {self.foot_names}, found {f.shape}")
        base = self.points_at(None)
        if f.ndim == 2:
            out = base.copy()
            out[self.foot_point_indices] = f
            return out
        out = np.broadcast_to(base, (f.shape[0],) + base.shape).copy()
        out[:, self.foot_point_indices] = f
        return out

    # ------------------------------------------------------------------ internals
    def _joints_deepest_first(self) -> list[int]:
        depth = []
        for k in range(self.n_joints):
            d, p = 0, self.joints[k].parent
            while p >= 0:
                d, p = d + 1, self.joints[p].parent
            depth.append(d)
        return sorted(range(self.n_joints), key=lambda k: -depth[k])

    @property
    def _subtree_points(self) -> list[np.ndarray]:
        cache = self.__dict__.get("_subtree_cache")
        if cache is None:
            J = self.n_joints
            member = np.zeros((J, self.n_points), bool)
            for i_joint in range(J):
                member[i_joint] = self.point_joint == i_joint
            # propagate membership from children to ancestors
            for k in self._joints_deepest_first():
                p = self.joints[k].parent
                if p >= 0:
                    member[p] |= member[k]
            cache = [np.flatnonzero(member[k]) for k in range(J)]
            self.__dict__["_subtree_cache"] = cache
        return cache

    def summary(self) -> str:
        """One-line description: name, points, mass, extents, parts."""
        return (
            f"{self.name}: {self.n_points} points, {self.total_mass:.1f} kg, "
            f"{self.length:.2f} x {self.width:.2f} x {self.height:.2f} m, parts {sorted(self.parts)}, "
            f"joints {self.joint_names}, modes {sorted(self.modes)}"
        )
