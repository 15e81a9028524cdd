"""Doc 004 region proposal, labelling rule, normalisation and augmentation (terrainstudio.labels.patches)."""

from __future__ import annotations

import numpy as np
import pytest

from terrainstudio.labels.patches import (
    PatchConfig,
    PatchSet,
    augment,
    build_image_patches,
    central_bounds,
    extract_patches,
    grid_vertices,
    label_patches,
    propose_regions,
    side_channels,
)

H, W = 480, 640


def _flat(d: float) -> np.ndarray:
    return np.full((H, W), d, dtype=np.float32)


def _index(x: int, y: int) -> int:
    """Grid index of the vertex at pixel (x, y) of a 640 x 480 image (row-major 14 x 19)."""
    return (y - 32) // 32 * 19 + (x - 32) // 32


# ----------------------------------------------------------------------------- geometry
def test_grid_is_14_by_19_with_32px_spacing():
    centers, grid = grid_vertices(H, W)
    assert centers.shape == (266, 2)
    assert tuple(centers[0]) == (32, 32) and tuple(centers[1]) == (64, 32)
    assert tuple(centers[19]) == (32, 64) and tuple(centers[-1]) == (608, 448)
    assert tuple(grid[-1]) == (13, 18)
    assert set(np.unique(centers[:, 0])) == set(range(32, 609, 32))
    assert set(np.unique(centers[:, 1])) == set(range(32, 449, 32))


def test_grid_rejects_small_image():
    with pytest.raises(ValueError, match="image: expected at least"):
        grid_vertices(100, 100)


@pytest.mark.parametrize("d, s", [(2.0, 40), (3.0, 27), (2.5, 32), (1.6, 50), (8.0, 10), (0.5, 160), (3.2, 25)])
def test_patch_size_hand_computed(d, s):
    # s_i = round(s_far * d_far / d_i) = round(10 * 8 / d)
    p = propose_regions(_flat(d))
    assert np.all(p.size == s)
    assert np.allclose(p.depth, d)
    assert tuple(p.origin[0]) == (32 - s // 2, 32 - s // 2)


def test_vertex_depth_is_50x50_window_mean_of_known_pixels():
    x = np.arange(W, dtype=np.float64)
    depth = np.broadcast_to(1.0 + x / 100.0, (H, W)).astype(np.float32).copy()
    p = propose_regions(depth)
    # window columns px-25 .. px+24: mean column px - 0.5
    assert np.allclose(p.depth, 1.0 + (p.centers[:, 0] - 0.5) / 100.0, atol=1e-5)
    # unknown pixels are left out of the mean; a window without depth is flagged
    depth = _flat(2.0)
    depth[7:57, 7:32] = 4.0  # left half of vertex (32, 32)'s window
    depth[7:57, 32:57] = np.nan  # right half unknown
    depth[200:260, 300:350] = 0.0  # zero = unknown too: window of (320, 224) is rows 199..248, cols 295..344
    depth[199:249, 295:345] = np.nan
    p = propose_regions(depth)
    assert p.depth[0] == pytest.approx(4.0)
    k = _index(320, 224)
    assert not p.depth_valid[k] and np.isnan(p.depth[k]) and p.size[k] == 10
    assert p.depth_valid.sum() == 265


def test_d_far_none_takes_largest_vertex_depth():
    depth = _flat(2.0)
    depth[:, 320:] = 4.0
    p = propose_regions(depth, PatchConfig(d_far=None))
    assert p.d_far == pytest.approx(4.0)
    assert p.size.min() == 10 and p.size.max() == 20


def test_central_bounds_hand_computed():
    lo, hi = central_bounds(np.array([0, 0, 0, 300]), np.array([60, 10, 27, 40]))
    # 60 px: centres in [6, 54) -> pixels 6..53; 10 px: [1, 9) -> 1..8; 27 px: [2.7, 24.3) -> 3..23;
    # 40 px at 300: [304, 336) -> 304..335
    assert lo.tolist() == [6, 1, 3, 304] and hi.tolist() == [54, 9, 24, 336]


# ----------------------------------------------------------------------------- labelling rule
K = _index(320, 224)  # depth 2 m -> s = 40, patch cols/rows 300..339 / 204..243, central 304..335 / 208..239


def _label(mask: np.ndarray):
    return label_patches(mask, propose_regions(_flat(2.0)))


@pytest.mark.parametrize("n, positive", [(20, False), (21, True)])
def test_threshold_20_vs_21_pixels(n, positive):
    mask = np.zeros((H, W), np.uint8)
    mask[220, 304:304 + n] = 1
    lab = _label(mask)
    assert lab.counts[K, 0] == n and lab.counts[K, 1] == 0
    assert bool(lab.foot[K]) is positive and not lab.hand[K]


def test_inside_vs_outside_central_80_percent():
    mask = np.zeros((H, W), np.uint8)
    mask[204:225, 300:304] = 1  # 84 pixels in the left border ring (cols 300..303): outside
    lab = _label(mask)
    assert lab.counts[K, 0] == 0 and not lab.foot[K]
    mask[:] = 0
    mask[208:229, 304] = 1  # 21 pixels on the first column inside
    lab = _label(mask)
    assert lab.counts[K, 0] == 21 and lab.foot[K]
    mask[:] = 0
    mask[208:229, 336] = 1  # first column past the central region (336 = hi): outside
    assert _label(mask).counts[K, 0] == 0
    mask[:] = 0
    mask[239, 304:325] = 1  # last row inside
    assert _label(mask).foot[K]
    mask[:] = 0
    mask[240, 304:325] = 1  # first row below
    assert not _label(mask).foot[K]


def test_classes_count_for_foot_hand_both():
    mask = np.zeros((H, W), np.uint8)
    mask[220, 304:325] = 2  # 21 hand pixels
    lab = _label(mask)
    assert lab.hand[K] and not lab.foot[K]
    mask[220, 304:325] = 3  # both -> foot and hand
    lab = _label(mask)
    assert lab.hand[K] and lab.foot[K]
    mask[:] = 0
    mask[220, 304:315] = 1  # 11 foot + 11 both = 22 foot-or-both, 11 hand-or-both
    mask[221, 304:315] = 3
    lab = _label(mask)
    assert lab.counts[K].tolist() == [22, 11] and lab.foot[K] and not lab.hand[K]


def test_target_is_centroid_of_labelled_central_pixels():
    mask = np.zeros((H, W), np.uint8)
    mask[230, 310:331] = 1  # 21 px, centres x 310.5..330.5 -> mean 320.5; y 230.5
    mask[230, 300:304] = 1  # border pixels are ignored
    lab = _label(mask)
    assert lab.targets[K, 0] == pytest.approx((320.5 - 300) / 40)
    assert lab.targets[K, 1] == pytest.approx((230.5 - 204) / 40)
    assert lab.targets[K, 2:].tolist() == [0.5, 0.5]  # negative hand


def test_labels_match_brute_force_reference():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.8, 6.0, (H, W)).astype(np.float32)
    depth = np.repeat(np.repeat(depth[::40, ::40], 40, 0), 40, 1)[:H, :W]
    mask = np.zeros((H, W), np.uint8)
    for _ in range(60):
        x, y, r = rng.integers(0, W), rng.integers(0, H), rng.integers(2, 15)
        mask[max(0, y - r):y + r, max(0, x - r):x + r] = rng.integers(1, 4)
    prop = propose_regions(depth)
    lab = label_patches(mask, prop)
    for i in range(0, len(prop), 7):  # reference: explicit pixel-centre test per patch
        s = prop.size[i]
        x0, y0 = prop.origin[i]
        cx = np.arange(W) + 0.5
        cy = np.arange(H) + 0.5
        inx = (cx >= x0 + 0.1 * s - 1e-9) & (cx <= x0 + 0.9 * s + 1e-9)  # closed: symmetric
        iny = (cy >= y0 + 0.1 * s - 1e-9) & (cy <= y0 + 0.9 * s + 1e-9)
        region = iny[:, None] & inx[None, :]
        for k, cls in enumerate(((1, 3), (2, 3))):
            sel = region & np.isin(mask, cls)
            n = int(sel.sum())
            assert lab.counts[i, k] == n
            assert bool((lab.foot, lab.hand)[k][i]) == (n > 20)
            if n > 20:
                yy, xx = np.nonzero(sel)
                assert lab.targets[i, 2 * k] == pytest.approx(((xx + 0.5).mean() - x0) / s, abs=1e-5)
                assert lab.targets[i, 2 * k + 1] == pytest.approx(((yy + 0.5).mean() - y0) / s, abs=1e-5)


# ----------------------------------------------------------------------------- normalisation
def _ramp():
    r, c = np.mgrid[0:H, 0:W].astype(np.float64)
    return 0.3 * c + 0.1 * r  # grey 0 .. 239.6, linear -> bilinear sampling is exact


@pytest.mark.parametrize("d", [2.0, 0.6])  # s = 40 (level 0) and s = 133 (pyramid level 1)
def test_patch_resampling_is_exact_on_linear_image(d):
    cfg = PatchConfig()
    prop = propose_regions(_flat(d), cfg)
    k = _index(320, 224)
    out = extract_patches(_ramp().astype(np.float32), _flat(d), prop, cfg)
    assert out.shape == (266, 2, 60, 60)
    s = prop.size[k]
    x0, y0 = prop.origin[k]
    u = x0 + (np.arange(60) + 0.5) * s / 60  # continuous sample positions
    v = y0 + (np.arange(60) + 0.5) * s / 60
    ref = (0.3 * (u[None, :] - 0.5) + 0.1 * (v[:, None] - 0.5)) / 127.5 - 1.0
    assert np.allclose(out[k, 0], ref, atol=2e-4)
    assert np.allclose(out[k, 1], 0.0, atol=1e-6)  # flat depth minus its mean


def test_depth_normalised_by_range_minus_mean():
    r, c = np.mgrid[0:H, 0:W].astype(np.float64)
    depth = (2.0 + 0.001 * c).astype(np.float32)
    cfg = PatchConfig()
    prop = propose_regions(depth, cfg)
    k = _index(320, 224)
    out = extract_patches(np.zeros((H, W, 3), np.uint8), depth, prop, cfg)
    u = prop.origin[k, 0] + (np.arange(60) + 0.5) * prop.size[k] / 60
    d = (2.0 + 0.001 * (u - 0.5)) / (8.0 - 0.4)
    ref = np.broadcast_to(d - d.mean(), (60, 60))
    assert np.allclose(out[k, 1], ref, atol=1e-5)
    assert np.allclose(out[k, 0], -1.0)  # black -> -1
    assert abs(out[:, 1].mean()) < 1e-4


def test_unknown_depth_and_outside_are_zero_and_minmax_intensity():
    depth = _flat(0.5)  # s = 160: corner patches reach outside the image
    depth[:, :100] = np.nan
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    cfg = PatchConfig(intensity="minmax")
    prop = propose_regions(depth, cfg)
    out = extract_patches(rgb, depth, prop, cfg)
    assert np.isfinite(out).all()
    assert out[:, 0].min() >= -1 and out[:, 0].max() <= 1
    k = _index(320, 224)
    assert out[k, 0].min() == pytest.approx(-1) and out[k, 0].max() == pytest.approx(1)
    k2 = _index(608, 32)  # s = 160: samples from x 528 .. 688, y -48 .. 112
    assert prop.size[k2] == 160
    assert out[k2, 0, 0, -1] == 0.0 and out[k2, 1, 0, -1] == 0.0  # outside the image
    assert out[k2, 0, 30, 0] != 0.0
    k3 = _index(64, 224)  # depth unknown in the window -> s = s_far, depth channel 0
    assert prop.size[k3] == 10 and np.all(out[k3, 1] == 0.0)


def test_side_channels():
    sc = side_channels(np.array([np.pi / 4, -np.pi / 2, 0.0]))
    assert np.allclose(sc, [[np.sqrt(0.5), np.sqrt(0.5), 0.5], [0, -1, -1], [1, 0, 0]], atol=1e-7)


# ----------------------------------------------------------------------------- augmentation
def _scene(seed=1):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    mask = np.zeros((H, W), np.uint8)
    mask[150:190, 100:140] = 1
    mask[300:330, 400:450] = 2
    mask[220:250, 520:560] = 3
    return rgb, mask


def test_x9_augmentation_and_mirrored_targets():
    rgb, mask = _scene()
    ps = build_image_patches(rgb, _flat(2.0), mask, tilt=0.3, rng=np.random.default_rng(5))
    N = 266
    assert len(ps) == 9 * N and ps.images.shape == (9 * N, 2, 60, 60)
    assert ps.labels[:N].any(axis=0).all()
    base, mir = slice(0, N), slice(N, 2 * N)
    assert np.array_equal(ps.images[mir], ps.images[base][..., ::-1])
    assert ps.mirrored[mir].all() and not ps.mirrored[base].any()
    pos = ps.labels[base].astype(bool)
    assert np.allclose(ps.targets[mir][:, 0][pos[:, 0]], 1 - ps.targets[base][:, 0][pos[:, 0]])
    assert np.allclose(ps.targets[mir][:, 1], ps.targets[base][:, 1])
    assert np.allclose(ps.targets[mir][:, 2][pos[:, 1]], 1 - ps.targets[base][:, 2][pos[:, 1]])
    for v in range(9):
        sl = slice(v * N, (v + 1) * N)
        assert np.array_equal(ps.labels[sl], ps.labels[base])
        assert bool(ps.mirrored[sl].all()) == (v % 2 == 1)
        # depth is never jittered; intensity is c * I + b clipped
        ref = ps.images[base] if v % 2 == 0 else ps.images[base][..., ::-1]
        assert np.array_equal(ps.images[sl, 1], ref[:, 1])
        c, b = ps.contrast[sl][:, None, None], ps.brightness[sl][:, None, None]
        assert np.allclose(ps.images[sl, 0], np.clip(c * ref[:, 0] + b, -1, 1), atol=1e-6)
    assert (ps.contrast[2 * N:] != 1).all() and np.ptp(ps.brightness[2 * N:]) > 0.2
    assert np.allclose(ps.side, side_channels(0.3))


def test_mirror_variant_equals_pipeline_on_mirrored_image():
    """Independent check: with even patch sizes the grid is symmetric, so the patches of the
    mirrored image are the mirror variants, with targets x -> 1 - x."""
    rgb, mask = _scene(2)
    cfg = PatchConfig(n_variants=2)
    a = build_image_patches(rgb, _flat(2.0), mask, 0.1, cfg)
    b = build_image_patches(rgb[:, ::-1].copy(), _flat(2.0), mask[:, ::-1].copy(), 0.1, cfg)
    N = 266
    order = np.arange(N).reshape(14, 19)[:, ::-1].ravel()  # grid column b <-> 18 - b
    assert np.array_equal(b.labels[:N], a.labels[:N][order])
    assert np.allclose(b.images[:N], a.images[N:][order], atol=1e-4)  # cv2.remap: 1/32 px weights
    assert np.allclose(b.targets[:N], a.targets[N:][order], atol=1e-6)


def test_augment_rejects_nothing_and_is_seeded():
    rgb, mask = _scene()
    p1 = build_image_patches(rgb, _flat(2.0), mask, 0.0, rng=np.random.default_rng(1))
    p2 = build_image_patches(rgb, _flat(2.0), mask, 0.0, rng=np.random.default_rng(1))
    assert np.array_equal(p1.images, p2.images)


def test_bad_inputs_raise_value_error_naming_argument():
    rgb, mask = _scene()
    with pytest.raises(ValueError, match="class_map"):
        build_image_patches(rgb, _flat(2.0), mask.astype(np.uint8) + 3, 0.0)
    with pytest.raises(ValueError, match="class_map: expected shape"):
        build_image_patches(rgb, _flat(2.0), mask[:10], 0.0)
    with pytest.raises(ValueError, match="tilt"):
        build_image_patches(rgb, _flat(2.0), mask, float("nan"))
    with pytest.raises(ValueError, match="PatchConfig.d_far"):
        PatchConfig(d_far=0.1)
    with pytest.raises(ValueError, match="depth"):
        propose_regions(np.zeros((H, W), np.uint16))


def test_npz_round_trip(tmp_path):
    rgb, mask = _scene()
    ps = build_image_patches(rgb, _flat(2.0), mask, 0.2, PatchConfig(n_variants=3), source="cam/0")
    both = PatchSet.concatenate([ps, ps])
    assert both.image_index.max() == 1 and both.sources == ["cam/0", "cam/0"]
    both.save_npz(tmp_path / "d.npz")
    back = PatchSet.load_npz(tmp_path / "d.npz")
    for k in PatchSet.ARRAYS:
        assert np.array_equal(getattr(back, k), getattr(both, k)), k
    from terrainstudio.labels.patches_dataset import HoldPatchDataset

    ds = HoldPatchDataset(tmp_path / "d.npz")
    item = ds[5]
    assert len(ds) == len(both) and tuple(item["image"].shape) == (2, 60, 60)
    assert tuple(item["side"].shape) == (3,) and tuple(item["target"].shape) == (4,)


def test_central_bounds_symmetric_for_every_size():
    """The central region is the same under the mirror c -> s - 1 - c, for every patch size; and it
    equals a brute-force loop of the closed rule m <= c + 0.5 <= s - m (exact rational margin)."""
    from fractions import Fraction

    sizes = np.arange(1, 301)
    lo, hi = central_bounds(np.zeros_like(sizes), sizes)
    for s, a, b in zip(sizes.tolist(), lo.tolist(), hi.tolist()):
        inside = set(range(a, b))
        assert inside == {s - 1 - c for c in inside}, s
        m = Fraction(1, 10) * s
        brute = {c for c in range(s) if m <= Fraction(2 * c + 1, 2) <= s - m}
        assert inside == brute, s


def test_mirrored_variant_counts_equal_for_odd_sizes():
    """A hold painted on one side of a 35 px patch (0.1 s = 3.5 on a pixel centre) and its mirror
    image give the same counts."""
    depth = _flat(8.0 * 10 / 35)  # s = 35 everywhere
    p = propose_regions(depth)
    assert (p.size == 35).all()
    x0, y0 = p.origin[K]
    mask = np.zeros(depth.shape, np.uint8)
    mask[y0 + 3:y0 + 32, x0 + 3] = 1  # the leftmost central column
    mirror = np.zeros_like(mask)
    mirror[y0 + 3:y0 + 32, x0 + 35 - 1 - 3] = 1
    a, b = label_patches(mask, p), label_patches(mirror, p)
    assert a.counts[K, 0] == b.counts[K, 0] == 29
