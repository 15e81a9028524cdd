"""Issue 16 point 1: the ground reaction score (doc 001 sec. II-B2).

The FFT wavelet engine against PyWavelets' complex Morlet path, the Morse wavelet against its
analytic properties and the analytic CWT of a sinusoid, stance segmentation from forces against the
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
