"""The ground reaction score of doc 001 (sec. II-B2): a learned-free terrain property from the feet's forces.

Pipeline (pure numpy functions; :func:`ground_reaction_score` runs them on a session):

1. **stance segmentation** from the foot force signals (:func:`segment_stances`): a foot is in
   stance where its force magnitude exceeds ``on_fraction`` of its robust peak (95th percentile),
   with runs shorter than ``min_stance_s`` dropped and gaps shorter than ``min_gap_s`` closed;
2. **segments of equal length** (:func:`stance_segments`): each stance with ``pad`` samples before
   touch-down and after lift-off, resampled to ``length`` samples per force axis;
3. **continuous wavelet transform with the generalized Morse wavelet** (:func:`morse_cwt`),
   computed in numpy by FFT: ``W(s, t) = IFFT(X(w) conj(Psi(s w)))`` with the analytic Morse
   wavelet ``Psi(w) = 2 a w^beta exp(-w^gamma)`` (``w > 0``; ``a`` so that its peak is 2, at
   ``w_p = (beta / gamma)^(1 / gamma)``). PyWavelets has no Morse wavelet; the FFT engine
   (:func:`cwt_fft`) is the one PyWavelets uses for its complex Morlet with ``method="fft"``, and is
   tested against ``pywt.cwt`` with the complex Morlet, against the analytic CWT of a sinusoid, and
   the Morse transform against ssqueezepy's generalized Morse wavelet CWT (a test-time reference);
4. **PCA per leg and direction** (:func:`pca_scores`): the ``|W|`` features of each stance are
   split into ``2 F`` sets (leg x sign of the longitudinal velocity); in each set the first
   principal component, rescaled to zero mean and unit variance, is the score. Its sign is fixed
   so that it grows with the sharpness of the touch-down impact (the largest force change between
   samples early in the stance; doc 001 Fig. 7a: the score grows with rigidity).

The impact transient lasts 50-100 ms: the force signals must be sampled fast enough to resolve
it (doc 001: F/T sensors at 100 Hz). Simulated ``terrain_classes`` runs at ``--rate 100`` give
the materials' stiffness order (eta^2 = 0.98); at the world's default 20 Hz only sand stands apart.

The result is stored as a derived signal: ``<session>/derived/terrain/ground_reaction.npz``
(per stance: foot, frames, score, second component, set; per frame ``(N, F)``: the score of the
stance in progress) plus ``ground_reaction.json`` (explained variance per set, settings).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "GroundReactionConfig",
    "GroundReactionResult",
    "morse_wavelet",
    "morlet_wavelet",
    "cwt_fft",
    "cwt_features",
    "touchdown_sharpness",
    "stance_truth_class",
    "morse_cwt",
    "morse_peak_frequency",
    "segment_stances",
    "stance_segments",
    "pca_scores",
    "ground_reaction_score",
    "load_ground_reaction",
    "separation_report",
    "DERIVED_FILE",
]

DERIVED_FILE = Path("derived") / "terrain" / "ground_reaction.npz"


@dataclass
class GroundReactionConfig:
    """Settings of the ground reaction score (stored with the result).

    Attributes:
        on_fraction: stance where the force magnitude exceeds this fraction of its 95th percentile.
        min_force: ... and at least this many newtons.
        min_stance_s, max_stance_s: stances outside this duration range are not scored (standing).
        min_gap_s: shorter gaps inside a stance are closed (sensor noise at the threshold).
        pad: samples before touch-down / after lift-off included in the segment.
        length: samples per segment after resampling (equal length, doc 001).
        n_scales: CWT scales, log-spaced over periods ``min_period .. length`` samples.
        min_period: shortest period (samples) of the CWT.
        gamma, beta: Morse wavelet parameters (gamma = 3: the Airy family, MATLAB's default).
        min_speed: stances with ``|v_x|`` below this (m/s) are not scored.
        min_set: sets (leg x direction) with fewer stances get no score (NaN).
    """

    on_fraction: float = 0.15
    min_force: float = 5.0
    min_stance_s: float = 0.1
    max_stance_s: float = 2.0
    min_gap_s: float = 0.03
    pad: int = 2
    length: int = 64
    n_scales: int = 24
    min_period: float = 2.5
    gamma: float = 3.0
    beta: float = 20.0
    min_speed: float = 0.05
    min_set: int = 5


@dataclass
class GroundReactionResult:
    """Per stance (``S`` stances) and per frame results (see the module docstring)."""

    foot: np.ndarray  # (S,) int
    start: np.ndarray  # (S,) first stance frame
    end: np.ndarray  # (S,) exclusive
    mid: np.ndarray  # (S,) middle frame
    direction: np.ndarray  # (S,) +1 forward / -1 backward
    set_id: np.ndarray  # (S,) 2 * foot + (direction < 0)
    score: np.ndarray  # (S,) first principal component, standardised per set (NaN: not scored)
    pc2: np.ndarray  # (S,) second principal component, standardised
    frame_score: np.ndarray  # (N, F) score of the stance in progress, NaN elsewhere
    explained: dict = field(default_factory=dict)  # set id -> explained variance ratio of PC1
    config: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, foot=self.foot, start=self.start, end=self.end, mid=self.mid, direction=self.direction,
                 set_id=self.set_id, score=self.score, pc2=self.pc2, frame_score=self.frame_score)
        path.with_suffix(".json").write_text(json.dumps({"explained": {str(k): v for k, v in self.explained.items()},
                                                         "config": self.config}, indent=1))
        return path


# ---------------------------------------------------------------- wavelets
def _morse_a(gamma: float, beta: float) -> float:
    return float(np.exp(beta / gamma * (1.0 + np.log(gamma) - np.log(beta))))


def morse_peak_frequency(gamma: float = 3.0, beta: float = 20.0) -> float:
    """Peak angular frequency ``(beta / gamma)^(1 / gamma)`` (rad per unit scale)."""
    return float((beta / gamma) ** (1.0 / gamma))


def morse_wavelet(omega: np.ndarray, gamma: float = 3.0, beta: float = 20.0) -> np.ndarray:
    """Generalized Morse wavelet in the frequency domain, ``2 a w^beta exp(-w^gamma)`` for ``w > 0``
    (analytic: 0 for ``w <= 0``); peak value 2 at :func:`morse_peak_frequency` (Lilly & Olhede)."""
    w = np.asarray(omega, float)
    pos = w > 0
    wp = np.where(pos, w, 1.0)
    with np.errstate(over="ignore", under="ignore"):
        val = 2.0 * np.exp(np.log(_morse_a(gamma, beta)) + beta * np.log(wp) - wp**gamma)
    return np.where(pos, val, 0.0)


def morlet_wavelet(omega: np.ndarray, bandwidth: float = 1.5, center: float = 1.0) -> np.ndarray:
    """Fourier transform of PyWavelets' complex Morlet ``cmorB-C``:
    ``psi(t) = exp(-t^2 / B) exp(2 pi i C t) / sqrt(pi B)`` -> ``exp(-B (w - 2 pi C)^2 / 4)``."""
    w = np.asarray(omega, float)
    return np.exp(-bandwidth * (w - 2 * np.pi * center) ** 2 / 4.0)


def cwt_fft(x: np.ndarray, scales: np.ndarray, wavelet_hat, norm: str = "l2", shift: float = 0.0) -> np.ndarray:
    """Continuous wavelet transform by FFT along the last axis.

    ``W(s, t) = c(s) IFFT(X(w) conj(Psi(s w)) e^{i w shift})`` with ``c(s) = sqrt(s)`` (``norm="l2"``,
    PyWavelets' convention) or ``1`` (``"l1"``, MATLAB's: a sinusoid of amplitude A gives
    ``|W| = A |Psi(s w_0)| / 2``). The signal is zero-padded to four times its length (no wrap).

    Args:
        x: ``(..., T)`` real or complex samples (unit sample spacing).
        scales: ``(S,)``; wavelet_hat: ``callable(omega) -> Psi(omega)``.

    Returns:
        ``(..., S, T)`` complex.
    """
    x = np.asarray(x)
    T = x.shape[-1]
    n = 1 << int(np.ceil(np.log2(4 * T)))
    X = np.fft.fft(x, n, axis=-1)
    w = 2 * np.pi * np.fft.fftfreq(n)
    s = np.asarray(scales, float)
    psi = np.conj(wavelet_hat(s[:, None] * w[None, :]))  # (S, n)
    if shift:
        psi = psi * np.exp(1j * w * shift)[None]
    c = np.sqrt(s) if norm == "l2" else np.ones_like(s)
    out = np.fft.ifft(X[..., None, :] * psi, axis=-1)[..., :T]
    return out * c[:, None]


def morse_cwt(x: np.ndarray, periods: np.ndarray, gamma: float = 3.0, beta: float = 20.0) -> np.ndarray:
    """Morse CWT at the given periods (samples): scale ``s = w_p period / (2 pi)``; ``norm="l1"``.

    Returns ``(..., P, T)`` complex; for ``x = A cos(2 pi t / period_k)`` the magnitude at period
    ``k`` is ``A`` away from the edges (the wavelet's peak value is 2)."""
    wp = morse_peak_frequency(gamma, beta)
    scales = wp * np.asarray(periods, float) / (2 * np.pi)
    return cwt_fft(x, scales, lambda w: morse_wavelet(w, gamma, beta), norm="l1")


# ---------------------------------------------------------------- stances
def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start / exclusive end of the True runs of a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def segment_stances(force: np.ndarray, rate_hz: float, cfg: GroundReactionConfig | None = None) -> np.ndarray:
    """Stance masks from foot forces.

    Args:
        force: ``(N, F, 3)`` newtons; rate_hz: frame rate.

    Returns:
        ``(N, F)`` bool.
    """
    cfg = cfg or GroundReactionConfig()
    f = np.linalg.norm(np.asarray(force, float), axis=-1)  # (N, F)
    N, F = f.shape
    out = np.zeros((N, F), bool)
    gap = int(round(cfg.min_gap_s * rate_hz))
    short = int(round(cfg.min_stance_s * rate_hz))
    for j in range(F):
        thr = max(cfg.min_force, cfg.on_fraction * float(np.percentile(f[:, j], 95)))
        m = f[:, j] > thr
        s, e = _runs(~m)  # close short gaps between stances
        for a, b in zip(s.tolist(), e.tolist()):
            if 0 < a and b < N and b - a <= gap:
                m[a:b] = True
        s, e = _runs(m)
        for a, b in zip(s.tolist(), e.tolist()):
            if b - a >= max(short, 2):
                out[a:b, j] = True
    return out


def stance_segments(force: np.ndarray, stance: np.ndarray, rate_hz: float, cfg: GroundReactionConfig | None = None):
    """Stances of every foot as equal-length segments.

    Returns:
        ``(foot (S,), start (S,), end (S,), segments (S, 3, length))``, stances sorted by start;
        stances longer than ``max_stance_s`` (standing) are left out.
    """
    cfg = cfg or GroundReactionConfig()
    force = np.asarray(force, float)
    N, F, _ = force.shape
    feet, starts, ends, segs = [], [], [], []
    t_new = np.linspace(0.0, 1.0, cfg.length)
    for j in range(F):
        s, e = _runs(stance[:, j])
        for a, b in zip(s.tolist(), e.tolist()):
            if (b - a) > cfg.max_stance_s * rate_hz:
                continue
            lo, hi = max(a - cfg.pad, 0), min(b + cfg.pad, N)
            seg = force[lo:hi, j, :]  # (n, 3)
            t_old = np.linspace(0.0, 1.0, seg.shape[0])
            segs.append(np.stack([np.interp(t_new, t_old, seg[:, k]) for k in range(3)]))
            feet.append(j)
            starts.append(a)
            ends.append(b)
    if not segs:
        return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3, cfg.length)))
    order = np.argsort(np.asarray(starts), kind="stable")
    return (np.asarray(feet)[order], np.asarray(starts)[order], np.asarray(ends)[order], np.stack(segs)[order])


def cwt_features(segments: np.ndarray, cfg: GroundReactionConfig | None = None) -> np.ndarray:
    """``|W|`` of the Morse CWT of each axis of each segment, flattened: ``(S, 3 * n_scales * length)``."""
    cfg = cfg or GroundReactionConfig()
    periods = np.geomspace(cfg.min_period, cfg.length, cfg.n_scales)
    W = morse_cwt(np.asarray(segments, float), periods, cfg.gamma, cfg.beta)  # (S, 3, P, L)
    return np.abs(W).reshape(len(segments), -1)


def pca_scores(features: np.ndarray, set_id: np.ndarray, orient: np.ndarray, min_set: int = 5):
    """First two principal components per set, standardised (zero mean, unit variance per set).

    Args:
        features: ``(S, D)``; set_id: ``(S,)``; orient: ``(S,)`` a quantity the first component
            must correlate positively with (fixes PCA's sign ambiguity).

    Returns:
        ``score (S,)``, ``pc2 (S,)`` (NaN in sets smaller than ``min_set``) and
        ``{set: explained variance ratio of PC1}``.
    """
    S = features.shape[0]
    score = np.full(S, np.nan)
    pc2 = np.full(S, np.nan)
    explained = {}
    for k in np.unique(set_id).tolist():
        idx = np.flatnonzero(set_id == k)
        if idx.size < max(min_set, 3):
            continue
        X = features[idx] - features[idx].mean(0)
        U, sv, _ = np.linalg.svd(X, full_matrices=False)
        pcs = U[:, :2] * sv[:2]
        pcs = (pcs - pcs.mean(0)) / np.maximum(pcs.std(0), 1e-12)
        o = np.asarray(orient, float)[idx]
        if np.corrcoef(pcs[:, 0], o)[0, 1] < 0:
            pcs[:, 0] *= -1
        score[idx] = pcs[:, 0]
        pc2[idx] = pcs[:, 1] if pcs.shape[1] > 1 else 0.0
        explained[int(k)] = float(sv[0] ** 2 / max(np.sum(sv**2), 1e-12))
    return score, pc2, explained


def touchdown_sharpness(segments: np.ndarray, n: int) -> np.ndarray:
    """``(S,)`` the largest force change between samples in the first ``n`` samples (all axes)."""
    if len(segments) == 0:
        return np.zeros(0)
    return np.abs(np.diff(np.asarray(segments, float)[:, :, : max(n, 2)], axis=2)).max(axis=(1, 2))


# ---------------------------------------------------------------- session driver
def ground_reaction_score(reader, cfg: GroundReactionConfig | None = None, write: bool = True) -> GroundReactionResult:
    """The ground reaction score of a legged session (``frames/foot_force.npy``).

    Raises:
        ValueError: the session records no foot forces (the message says so).
    """
    cfg = cfg or GroundReactionConfig()
    force = reader.foot_force
    if force is None:
        raise ValueError(f"session {reader.name!r}: the ground reaction score needs foot force signals "
                         "(frames/foot_force.npy), and this session records none")
    force = np.asarray(force, float)
    t = np.asarray(reader.timestamps, np.int64)
    rate = float((len(t) - 1) / max((t[-1] - t[0]) * 1e-9, 1e-9)) if len(t) > 1 else 1.0
    N, F, _ = force.shape
    stance = segment_stances(force, rate, cfg)
    foot, start, end, segs = stance_segments(force, stance, rate, cfg)
    mid = (start + end - 1) // 2
    vel = reader.velocity
    if vel is not None:
        vx = np.asarray(vel, float)[:, 0]
    else:  # longitudinal velocity from the poses
        p = np.asarray(reader.poses, float)
        v = np.gradient(p[:, :2], axis=0) * rate
        vx = v[:, 0] * np.cos(p[:, 5]) + v[:, 1] * np.sin(p[:, 5])
    vmid = vx[mid] if mid.size else np.zeros(0)
    moving = np.abs(vmid) >= cfg.min_speed
    direction = np.where(vmid >= 0, 1, -1).astype(np.int64)
    set_id = 2 * foot + (direction < 0)
    feats = cwt_features(segs, cfg) if len(segs) else np.zeros((0, 1))
    # orientation: the sharpness of the touch-down impact (peak force rate in the first third)
    impact = touchdown_sharpness(segs, cfg.length // 3)
    score = np.full(len(foot), np.nan)
    pc2 = np.full(len(foot), np.nan)
    explained = {}
    if moving.any():
        s_m, p_m, explained = pca_scores(feats[moving], set_id[moving], impact[moving], cfg.min_set)
        score[moving], pc2[moving] = s_m, p_m
    frame_score = np.full((N, F), np.nan)
    for j, a, b, sc in zip(foot.tolist(), start.tolist(), end.tolist(), score.tolist()):
        frame_score[a:b, j] = sc
    res = GroundReactionResult(foot.astype(np.int64), start.astype(np.int64), end.astype(np.int64), mid.astype(np.int64),
                               direction, set_id.astype(np.int64), score, pc2, frame_score, explained, asdict(cfg))
    if write:
        res.save(Path(reader.path) / DERIVED_FILE)
    return res


def load_ground_reaction(session_path: str | Path) -> GroundReactionResult | None:
    """The stored derived signal of a session, or None."""
    p = Path(session_path) / DERIVED_FILE
    if not p.exists():
        return None
    z = np.load(p)
    meta = json.loads(p.with_suffix(".json").read_text()) if p.with_suffix(".json").exists() else {}
    return GroundReactionResult(z["foot"], z["start"], z["end"], z["mid"], z["direction"], z["set_id"], z["score"],
                                z["pc2"], z["frame_score"], {int(k): v for k, v in meta.get("explained", {}).items()},
                                meta.get("config", {}))


def stance_truth_class(reader, res: GroundReactionResult) -> np.ndarray | None:
    """Simulated runs: the true class under each stance's foot (world class map at the foot position)."""
    wt = reader.world_truth()
    fp = reader.foot_positions
    if wt is None or wt.get("support") is None or fp is None:
        return None
    hm = wt["support"]
    xy = np.asarray(fp, float)[res.mid, res.foot, :2]
    return np.asarray(hm.sample(xy, "label", "nearest")).astype(np.int64)


def separation_report(score: np.ndarray, classes: np.ndarray, names: list[str] | None = None) -> dict:
    """How well a score separates classes: per class mean / std / n, the between-class share of
    the variance (eta^2), and Cohen's d of every pair of classes with neighbouring means."""
    ok = np.isfinite(score) & (np.asarray(classes) > 0)
    s, c = np.asarray(score)[ok], np.asarray(classes)[ok]
    rows = {}
    for k in np.unique(c).tolist():
        v = s[c == k]
        nm = names[k] if names and k < len(names) else str(k)
        rows[nm] = {"id": int(k), "n": int(v.size), "mean": float(v.mean()), "std": float(v.std())}
    total = float(np.sum((s - s.mean()) ** 2)) if s.size else 0.0
    between = float(sum(r["n"] * (r["mean"] - s.mean()) ** 2 for r in rows.values())) if s.size else 0.0
    order = sorted(rows, key=lambda n: rows[n]["mean"])
    pairs = []
    for a, b in zip(order[:-1], order[1:]):
        ra, rb = rows[a], rows[b]
        pooled = np.sqrt((ra["std"] ** 2 + rb["std"] ** 2) / 2)
        pairs.append({"low": a, "high": b, "cohen_d": float((rb["mean"] - ra["mean"]) / max(pooled, 1e-12))})
    return {"classes": rows, "eta2": between / total if total else float("nan"), "order": order, "neighbours": pairs}
