"""Issue 16 point 1: the ground reaction score (doc 001 sec. II-B2).

The FFT wavelet engine against PyWavelets' complex Morlet path, the Morse wavelet against its
analytic properties and the analytic CWT of a sinusoid, the Morse CWT against ssqueezepy's
generalized Morse wavelet CWT, stance segmentation from forces against the
simulator's contacts, and the score's separation of the materials of a simulated run.
"""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.learn.terrain import ground_reaction as G


def test_fft_cwt_matches_pywavelets_complex_morlet():
    pywt = pytest.importorskip("pywt")
    x = np.random.default_rng(0).normal(size=512)
    scales = np.array([8.0, 16.0, 32.0])
    ref, _ = pywt.cwt(x, scales, "cmor1.5-1.0", method="conv", precision=14)
    # PyWavelets differentiates the integrated wavelet: its samples sit half a sample later
    ours = G.cwt_fft(x, scales, lambda w: G.morlet_wavelet(w, 1.5, 1.0), norm="l2", shift=-0.5)
    mid = slice(150, 360)
    for i, tol in enumerate((0.03, 0.01, 0.005)):
        err = np.max(np.abs(ref[i, mid] - ours[i, mid])) / np.max(np.abs(ours[i, mid]))
        assert err < tol, (scales[i], err)


def test_morse_wavelet_peak_and_analyticity():
    for gamma, beta in ((3.0, 20.0), (3.0, 5.0), (2.0, 8.0)):
        wp = G.morse_peak_frequency(gamma, beta)
        w = np.linspace(-5, 10, 30001)
        psi = G.morse_wavelet(w, gamma, beta)
        assert np.all(psi[w <= 0] == 0)
        assert abs(w[np.argmax(psi)] - wp) < 1e-3
        np.testing.assert_allclose(psi.max(), 2.0, rtol=1e-6)


def test_morse_cwt_of_a_sinusoid_is_analytic():
    T = 1024
    t = np.arange(T)
    periods = np.geomspace(8, 128, 25)
    k = 12
    A = 3.0
    x = A * np.cos(2 * np.pi * t / periods[k] + 0.4)
    W = G.morse_cwt(x, periods, gamma=3.0, beta=20.0)
    mid = slice(300, 700)
    # analytic: W = A/2 Psi(s w0) e^{i (w0 t + phase)}; at the matching period |W| = A
    np.testing.assert_allclose(np.abs(W[k, mid]), A, rtol=2e-3)
    # the phase advances at the signal's frequency
    dphi = np.angle(W[k, 301:701] / W[k, 300:700])
    np.testing.assert_allclose(dphi, 2 * np.pi / periods[k], atol=1e-3)
    # the magnitude at another period is A |Psi(s w0)| / 2
    wp = G.morse_peak_frequency(3.0, 20.0)
    for j in (8, 16):
        s = wp * periods[j] / (2 * np.pi)
        expect = A * G.morse_wavelet(np.array([s * 2 * np.pi / periods[k]]), 3.0, 20.0)[0] / 2
        np.testing.assert_allclose(np.abs(W[j, mid]).mean(), expect, rtol=5e-3)


def _reference_signals(T: int) -> dict:
    t = np.arange(T)
    return {
        "chirp": np.cos(2 * np.pi * (t / 40 + 0.5 * (1 / 3 - 1 / 40) * t**2 / T)),  # period 40 -> 3 samples
        "sines": np.cos(2 * np.pi * t / 5 + 0.3) + 0.5 * np.cos(2 * np.pi * t / 17) + 0.25 * np.sin(2 * np.pi * t / 45),
        "noise": np.random.default_rng(1).normal(size=T),
    }


def test_morse_cwt_matches_ssqueezepy_gmw():
    """The project's Morse CWT against ssqueezepy's generalized Morse wavelet CWT (an independent
    implementation, test-time only) at the project's 24 periods, gamma = 3, beta = 20.

    Conventions: ssqueezepy samples ``psih(scale * w)`` with ``w`` in rad/sample
    (``centered_scale=False``) and its ``norm="bandpass"`` (``l1_norm=True``) GMW has peak value 2:
    the project's ``morse_wavelet`` and ``norm="l1"``, so the scales are passed as they are and no
    constant per scale is fitted. ``dtype="float64"``: ssqueezepy's default is float32.
    """
    ssq = pytest.importorskip("ssqueezepy")
    cfg = G.GroundReactionConfig()
    periods = np.geomspace(cfg.min_period, cfg.length, cfg.n_scales)
    scales = G.morse_peak_frequency(cfg.gamma, cfg.beta) * periods / (2 * np.pi)

    def ref_cwt(x, padtype):
        gmw = ("gmw", {"gamma": cfg.gamma, "beta": cfg.beta, "dtype": "float64"})
        return np.asarray(ssq.cwt(x, wavelet=gmw, scales=scales.copy(), padtype=padtype)[0])

    # 1. the segments' length (64 samples), both on the project's frame: x zero-padded to the
    # FFT length of cwt_fft (256). The one difference is the Nyquist bin: numpy's fftfreq puts it
    # at -pi, where the analytic wavelet is 0; ssqueezepy at +pi with half weight (jLab issue 13).
    # It reaches |W| only at periods under 4 samples (Psi(s pi) = 0.3 at 2.5, < 1e-14 from 4).
    # Measured: max ||W| - |W_ssq|| / max |W| = 3.0e-3 (noise), 5.1e-4 (chirp), 4.7e-4 (sines),
    # all at period 2.5; with that half Nyquist term taken out of ssqueezepy's result the complex
    # transforms agree to 2e-15. Tolerances: 1e-2 on |W|, 1e-10 on the corrected complex W.
    T = cfg.length
    n = 1 << int(np.ceil(np.log2(4 * T)))
    for name, x in _reference_signals(T).items():
        ours = G.morse_cwt(x, periods, cfg.gamma, cfg.beta)
        xp = np.zeros(n)
        xp[:T] = x
        ref = ref_cwt(xp, None)[:, :T]
        scale = np.abs(ours).max()
        err = np.abs(np.abs(ours) - np.abs(ref)).max() / scale
        assert err < 1e-2, (name, err)
        nyq = np.fft.fft(xp)[n // 2] * G.morse_wavelet(scales * np.pi, cfg.gamma, cfg.beta) / (2 * n)
        ref_full = ref - nyq[:, None] * (-1.0) ** np.arange(T)[None, :]
        err = np.abs(ours - ref_full).max() / scale
        assert err < 1e-10, (name, err)

    # 2. ssqueezepy's own framing (512 samples zero-padded to 1024, centred) against the project's
    # (appended zeros to 2048), in the middle half: measured max ||W| - |W_ssq|| / max |W| =
    # 1.1e-3 (noise), 1.1e-4 (chirp), 7.4e-5 (sines), again the Nyquist bin at period 2.5. Tolerance 3e-3.
    # (A reference with beta = 21 or gamma = 3.1 instead differs by 0.08-0.23 in both parts.)
    T = 512
    mid = slice(T // 4, 3 * T // 4)
    for name, x in _reference_signals(T).items():
        ours = np.abs(G.morse_cwt(x, periods, cfg.gamma, cfg.beta))[:, mid]
        ref = np.abs(ref_cwt(x, "zero"))[:, mid]
        err = np.abs(ours - ref).max() / ours.max()
        assert err < 3e-3, (name, err)


@pytest.fixture(scope="module")
def legged_run(tmp_path_factory):
    from terrainstudio.sessions.simulate.run import SimConfig, simulate

    d = tmp_path_factory.mktemp("grs")
    cfg = SimConfig(world="terrain_classes", seed=101, duration_s=120.0, rate_hz=100.0, features=False,
                    camera=False, keyframe_interval_s=60.0)
    return simulate(cfg, d).path


def test_stance_segmentation_from_forces_matches_contacts(legged_run):
    from terrainstudio.sessions import SessionReader

    r = SessionReader(legged_run)
    st = G.segment_stances(r.foot_force, 100.0)
    agree = (st == np.asarray(r.foot_contact)).mean()
    print(f"stance from forces vs simulator contacts: {agree:.4f} of frames x feet agree")
    assert agree > 0.98


def test_ground_reaction_score_separates_the_materials(legged_run):
    from terrainstudio.sessions import SessionReader
    from terrainstudio.sessions.simulate.materials import MATERIALS

    r = SessionReader(legged_run)
    res = G.ground_reaction_score(r)
    assert (legged_run / G.DERIVED_FILE).exists()
    back = G.load_ground_reaction(legged_run)
    np.testing.assert_array_equal(back.score, res.score)
    assert res.frame_score.shape == (r.n_frames, 4)
    assert set(res.explained) == set(np.unique(res.set_id[np.isfinite(res.score)]).tolist())
    cls = G.stance_truth_class(r, res)
    rep = G.separation_report(res.score, cls, r.truth_class_names)
    print({k: (round(v["mean"], 2), round(v["std"], 2), v["n"]) for k, v in rep["classes"].items()})
    print("eta2", round(rep["eta2"], 3), "order", rep["order"], [round(p["cohen_d"], 2) for p in rep["neighbours"]],
          "PC1 explained", {k: round(v, 3) for k, v in res.explained.items()})
    assert {"asphalt", "gravel", "grass", "dirt", "sand"} <= set(rep["classes"])
    assert rep["eta2"] > 0.9
    # the class means follow the materials' stiffness (sand softest .. asphalt hardest)
    stiff = {m.name: m.stiffness for m in MATERIALS}
    assert rep["order"] == sorted(rep["order"], key=lambda n: stiff[n])
    assert min(p["cohen_d"] for p in rep["neighbours"]) > 0.5


def test_session_without_forces_says_so(tmp_path):
    from terrainstudio.sessions import SessionReader
    from terrainstudio.testing.synthetic import make_synthetic_session

    p = make_synthetic_session(tmp_path, "tracked", n_frames=50, n_images=0, robot="tracked_flippers",
                               with_lidar=False, n_keyframes=1, grid_shape=(16, 16))
    with pytest.raises(ValueError, match="foot force"):
        G.ground_reaction_score(SessionReader(p), write=False)
