"""Hold strokes in the label store: rasteriser, durability across reopen, undo / redo, two tabs,
import, COCO / PNG round trips (terrainstudio.labels.holds, holds_store, holds_coco)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from terrainstudio.labels.holds import (
    class_map_to_rgb,
    iou_per_class,
    pack_bits,
    rasterise_stroke,
    read_class_png,
    unpack_bits,
    write_class_png,
)
from terrainstudio.labels.holds_coco import coco_to_masks, masks_to_coco
from terrainstudio.labels.holds_store import ConflictError, HoldStore, LabelError
from terrainstudio.labels.store import LabelStore

SHAPE = (48, 64)


@pytest.fixture()
def hs(tmp_path):
    return HoldStore(LabelStore(tmp_path / "labels.sqlite"))


def _brute_stroke(points, r, shape):
    """Reference: distance of every pixel centre to every segment, plain loops."""
    H, W = shape
    out = np.zeros(shape, bool)
    pts = [tuple(map(float, p)) for p in points]
    segs = list(zip(pts[:-1], pts[1:])) or [(pts[0], pts[0])]
    for y in range(H):
        for x in range(W):
            px, py = x + 0.5, y + 0.5
            for (ax, ay), (bx, by) in segs:
                dx, dy = bx - ax, by - ay
                ll = dx * dx + dy * dy
                t = 0.0 if ll == 0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / ll))
                ex, ey = px - (ax + t * dx), py - (ay + t * dy)
                if ex * ex + ey * ey <= r * r:
                    out[y, x] = True
    return out


@pytest.mark.parametrize("points, r", [([[10, 10]], 3), ([[5, 5], [40, 20], [30, 40]], 2.5), ([[0, 0], [63.9, 47.9]], 1), ([[60, 2]], 6)])
def test_rasteriser_matches_brute_force(points, r):
    bbox, bits = rasterise_stroke(points, r, SHAPE)
    full = np.zeros(SHAPE, bool)
    x0, y0, w, h = bbox
    full[y0:y0 + h, x0:x0 + w] = bits
    assert np.array_equal(full, _brute_stroke(points, r, SHAPE))


def test_single_point_disc_hand_counted():
    # radius 1 around the centre of pixel (10, 10): the pixel and its 4 neighbours (distance 1)
    bbox, bits = rasterise_stroke([[10.5, 10.5]], 1.0, SHAPE)
    assert bits.sum() == 5


def test_pack_unpack_round_trip_and_length_check():
    bits = np.random.default_rng(0).random((7, 13)) > 0.5
    assert np.array_equal(unpack_bits(pack_bits(bits), 13, 7), bits)
    with pytest.raises(ValueError, match="pixels: expected 12 bytes"):
        unpack_bits(b"\x00" * 11, 13, 7)


def test_stroke_paints_and_persists_across_reopen(tmp_path):
    db = tmp_path / "labels.sqlite"
    hs = HoldStore(LabelStore(db))
    r1 = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 1, 3, [[10, 10], [30, 10]], client_stroke_id="a")
    r2 = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 2, 2, [[20, 5], [20, 30]], client_stroke_id="b")
    r3 = hs.add_stroke("s", "cam", 0, SHAPE, "eraser", 0, 2, [[20, 10]], client_stroke_id="c")
    assert (r1.version, r2.version, r3.version) == (1, 2, 3) and r2.prev_version == 1
    mask, v = hs.mask("s", "cam", 0)
    expected = np.zeros(SHAPE, np.uint8)
    for pts, r, val in (([[10, 10], [30, 10]], 3, 1), ([[20, 5], [20, 30]], 2, 2), ([[20, 10]], 2, 0)):
        expected[_brute_stroke(pts, r, SHAPE)] = val
    assert v == 3 and np.array_equal(mask, expected)
    # a new store on the same file (a restarted server) sees the same mask and history
    hs2 = HoldStore(LabelStore(db))
    mask2, v2 = hs2.mask("s", "cam", 0)
    assert v2 == 3 and np.array_equal(mask2, expected)
    st = hs2.state("s", "cam", 0)
    assert st.can_undo and not st.can_redo and st.n_strokes == 3 and (st.height, st.width) == SHAPE
    # undo after the "reload" takes back the eraser stroke
    hs2.undo("s", "cam", 0, base_version=3)
    m3, _ = hs2.mask("s", "cam", 0)
    exp2 = np.zeros(SHAPE, np.uint8)
    exp2[_brute_stroke([[10, 10], [30, 10]], 3, SHAPE)] = 1
    exp2[_brute_stroke([[20, 5], [20, 30]], 2, SHAPE)] = 2
    assert np.array_equal(m3, exp2)


def test_client_stroke_id_is_idempotent(hs):
    a = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 3, 2, [[5, 5]], client_stroke_id="x1")
    b = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 3, 2, [[5, 5]], client_stroke_id="x1")
    assert b.duplicate and b.stroke_id == a.stroke_id and hs.state("s", "cam", 0).n_strokes == 1


def test_exact_pixels_are_stored_as_sent(hs):
    bits = np.zeros((4, 5), bool)
    bits[0, 0] = bits[3, 4] = bits[2, 1] = True
    hs.add_stroke("s", "cam", 1, SHAPE, "brush", 2, 1.0, [[3, 3]], bbox=(10, 20, 5, 4), bits=bits)
    mask, _ = hs.mask("s", "cam", 1)
    assert mask.sum() == 6 and mask[20, 10] == 2 and mask[23, 14] == 2 and mask[22, 11] == 2
    rec = hs.strokes("s", "cam", 1)[0]
    assert rec.bbox == (10, 20, 5, 4) and np.array_equal(rec.pixels, bits)
    with pytest.raises(LabelError, match="bbox: expected a box inside"):
        hs.add_stroke("s", "cam", 1, SHAPE, "brush", 2, 1.0, [], bbox=(62, 0, 5, 4), bits=bits)
    with pytest.raises(LabelError, match="pixels: expected a \\(3, 5\\)"):
        hs.add_stroke("s", "cam", 1, SHAPE, "brush", 2, 1.0, [], bbox=(0, 0, 5, 3), bits=bits)
    with pytest.raises(LabelError, match="class_id"):
        hs.add_stroke("s", "cam", 1, SHAPE, "brush", 0, 1.0, [[1, 1]])
    with pytest.raises(LabelError, match="tool"):
        hs.add_stroke("s", "cam", 1, SHAPE, "spray", 1, 1.0, [[1, 1]])
    with pytest.raises(LabelError, match="shape"):
        hs.add_stroke("s", "cam", 1, (10, 10), "brush", 1, 1.0, [[1, 1]])


def test_undo_redo_order_and_new_stroke_drops_redo(hs):
    vals = []
    for k, c in enumerate((1, 2, 3)):
        hs.add_stroke("s", "cam", 0, SHAPE, "brush", c, 4, [[10 + 15 * k, 20]])
        vals.append(hs.mask("s", "cam", 0)[0].copy())
    st = hs.undo("s", "cam", 0, base_version=3)
    assert np.array_equal(hs.mask("s", "cam", 0)[0], vals[1]) and st.version == 4
    st = hs.undo("s", "cam", 0, base_version=4)
    assert np.array_equal(hs.mask("s", "cam", 0)[0], vals[0]) and st.can_redo
    st = hs.redo("s", "cam", 0, base_version=5)
    assert np.array_equal(hs.mask("s", "cam", 0)[0], vals[1])
    hs.add_stroke("s", "cam", 0, SHAPE, "brush", 1, 2, [[60, 40]])
    assert not hs.state("s", "cam", 0).can_redo
    with pytest.raises(LabelError, match="nothing to redo"):
        hs.redo("s", "cam", 0, base_version=hs.state("s", "cam", 0).version)
    # the rebuilt mask equals replaying the active strokes
    act = [s for s in hs.strokes("s", "cam", 0) if s.active]
    assert [s.class_id for s in act] == [1, 2, 1]


def test_two_tabs_never_overwrite_silently(hs):
    """Tab A and tab B paint the same image: both strokes land (ordered); A's undo made against a
    version that B changed is refused with a conflict instead of undoing B's stroke silently."""
    a = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 1, 3, [[10, 10]], client_id="A")
    b = hs.add_stroke("s", "cam", 0, SHAPE, "brush", 2, 3, [[40, 30]], client_id="B")
    assert b.prev_version == a.version  # B learns nothing is missing; A learns from the next answer
    mask, v = hs.mask("s", "cam", 0)
    assert (mask == 1).any() and (mask == 2).any() and v == 2
    with pytest.raises(ConflictError) as e:
        hs.undo("s", "cam", 0, base_version=a.version, client_id="A")
    assert e.value.current_version == 2
    assert (hs.mask("s", "cam", 0)[0] == 2).any()  # B's stroke untouched
    hs.undo("s", "cam", 0, base_version=2, client_id="A")  # after reloading, A undoes knowingly
    mask, _ = hs.mask("s", "cam", 0)
    assert (mask == 1).any() and not (mask == 2).any()


def test_overlapping_strokes_later_wins(hs):
    hs.add_stroke("s", "cam", 0, SHAPE, "brush", 1, 5, [[20, 20]])
    hs.add_stroke("s", "cam", 0, SHAPE, "brush", 3, 5, [[22, 20]])
    mask, _ = hs.mask("s", "cam", 0)
    assert mask[20, 22] == 3 and mask[20, 16] == 1


def test_import_mask_is_undoable_and_checked(hs):
    hs.add_stroke("s", "cam", 0, SHAPE, "brush", 2, 3, [[5, 5]])
    imp = np.zeros(SHAPE, np.uint8)
    imp[30:40, 30:50] = 3
    v = hs.import_mask("s", "cam", 0, imp)
    assert np.array_equal(hs.mask("s", "cam", 0)[0], imp)
    hs.add_stroke("s", "cam", 0, SHAPE, "brush", 1, 2, [[60, 5]])
    hs.undo("s", "cam", 0, base_version=v + 1)
    assert np.array_equal(hs.mask("s", "cam", 0)[0], imp)  # rebuilt from the import
    hs.undo("s", "cam", 0, base_version=v + 2)
    assert (hs.mask("s", "cam", 0)[0] == 2).any()  # the import undone: back to the brush stroke
    with pytest.raises(ConflictError):
        hs.import_mask("s", "cam", 0, imp, base_version=0)
    with pytest.raises(LabelError, match="mask: expected the image's 64 x 48"):
        hs.import_mask("s", "cam", 0, np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="mask: expected classes"):
        hs.import_mask("s", "cam", 0, np.full(SHAPE, 7, np.uint8))


def test_iou_per_class_hand_computed():
    p = np.zeros((4, 4), np.uint8)
    t = np.zeros((4, 4), np.uint8)
    p[0, :2] = 1  # 2 foot
    t[0, 1:3] = 1  # 2 foot, 1 shared -> 1/3
    p[1, 0] = 3
    t[1, 0] = 2  # both vs hand: both IoU 0, hand IoU 0, hand_usable 1/1
    iou = iou_per_class(p, t)
    assert iou["foot"] == pytest.approx(1 / 3) and iou["both"] == 0 and iou["hand"] == 0
    assert iou["hand_usable"] == 1.0 and iou["foot_usable"] == pytest.approx(1 / 4)
    assert iou_per_class(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))["foot"] is None


def test_png_round_trips_grey_and_colour(tmp_path):
    m = np.random.default_rng(1).integers(0, 4, SHAPE).astype(np.uint8)
    write_class_png(tmp_path / "g.png", m)
    write_class_png(tmp_path / "c.png", m, color=True)
    assert np.array_equal(read_class_png(tmp_path / "g.png"), m)
    assert np.array_equal(read_class_png(tmp_path / "c.png", shape=SHAPE), m)
    assert tuple(class_map_to_rgb(np.array([[1, 2, 3]]))[0, 0]) == (0, 0, 255)
    from PIL import Image

    bad = class_map_to_rgb(m)
    bad[3, 4] = (10, 20, 30)
    Image.fromarray(bad).save(tmp_path / "bad.png")
    with pytest.raises(ValueError, match=r"bad.png: expected only black, blue.*row 3, col 4"):
        read_class_png(tmp_path / "bad.png")
    Image.fromarray(np.full(SHAPE, 9, np.uint8)).save(tmp_path / "nine.png")
    with pytest.raises(ValueError, match="nine.png: expected grey class values"):
        read_class_png(tmp_path / "nine.png")
    with pytest.raises(ValueError, match="expected a 10 x 10 mask"):
        read_class_png(tmp_path / "g.png", shape=(10, 10))


def test_coco_rle_decodes_exactly_with_pycocotools():
    from pycocotools import mask as mask_utils

    rng = np.random.default_rng(4)
    masks = []
    for _ in range(2):
        m = np.zeros((120, 160), np.uint8)
        for _ in range(12):
            x, y, r = rng.integers(0, 160), rng.integers(0, 120), rng.integers(2, 12)
            yy, xx = np.ogrid[:120, :160]
            m[(xx - x) ** 2 + (yy - y) ** 2 <= r * r] = rng.integers(1, 4)
        masks.append(m)
    coco = json.loads(json.dumps(masks_to_coco([{"camera": "c", "image": i, "mask": m} for i, m in enumerate(masks)])))
    assert [c["name"] for c in coco["categories"]] == ["foot", "hand", "both"]
    for ann in coco["annotations"]:
        assert isinstance(ann["segmentation"]["counts"], str) and ann["iscrowd"] == 0
        rle = dict(ann["segmentation"], counts=ann["segmentation"]["counts"].encode())
        assert ann["area"] == float(mask_utils.area(rle)) > 0
    back = coco_to_masks(coco)
    for i, m in enumerate(masks):
        assert np.array_equal(back[i + 1], m)
    # per class, the union of the decoded annotations is exactly the class's pixels
    for cat in (1, 2, 3):
        rles = [dict(a["segmentation"], counts=a["segmentation"]["counts"].encode()) for a in coco["annotations"]
                if a["image_id"] == 1 and a["category_id"] == cat]
        union = np.zeros((120, 160), bool)
        for r in rles:
            union |= mask_utils.decode(r).astype(bool)
        assert np.array_equal(union, masks[0] == cat)
