"""Export and import of hold masks: PNG class maps and COCO JSON with pycocotools RLE.

COCO layout: one ``images`` entry per painted camera image (``file_name`` =
``<camera>/<image index:06d>.png``, plus ``session``, ``camera``, ``image_index``, ``frame``,
``tilt``), categories ``1 foot``, ``2 hand``, ``3 both`` (ids = class-map values), and one
annotation per 8-connected component of each class with a *compressed* RLE made by
``pycocotools.mask.encode`` (``counts`` a UTF-8 string), ``area`` and ``bbox`` from
``pycocotools.mask.area`` / ``toBbox``, ``iscrowd = 0``. The classes of the map are disjoint, so
decoding every annotation and painting its category id (:func:`coco_to_masks`) gives back the
class map exactly.

PNG layout: ``<out>/<camera>/<image index:06d>.png``, 8-bit grey values 0..3 (lossless), and
with ``color=True`` a colour preview ``..._color.png`` (foot blue, hand green, both red).
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np

from .holds import CLASS_COLORS, check_class_map, read_class_png, write_class_png
from .patches import CLASS_NAMES

__all__ = ["masks_to_coco", "coco_to_masks", "export_session_holds", "import_png_masks", "mask_file_name"]

CATEGORIES = [
    {"id": k, "name": CLASS_NAMES[k], "supercategory": "hold", "color": "#%02x%02x%02x" % CLASS_COLORS[k]}
    for k in (1, 2, 3)
]
_PNG_NAME = re.compile(r"^(?P<camera>[^/\\]+?)[/\\_](?P<image>\d+)\.png$")


def mask_file_name(camera: str, image: int) -> str:
    return f"{camera}/{int(image):06d}.png"


def masks_to_coco(items: list[dict], info: dict | None = None) -> dict:
    """COCO dict from ``items = [{"camera", "image", "mask": (H, W) class map, **extra}]``."""
    import cv2
    from pycocotools import mask as mask_utils

    images, annotations = [], []
    for img_id, it in enumerate(items, start=1):
        mask = check_class_map(f"mask of {it.get('camera')}/{it.get('image')}", it["mask"])
        H, W = mask.shape
        entry = {"id": img_id, "file_name": mask_file_name(it["camera"], it["image"]), "width": W, "height": H,
                 "camera": it["camera"], "image_index": int(it["image"])}
        entry.update({k: v for k, v in it.items() if k not in ("mask", "camera", "image")})
        images.append(entry)
        for cat in (1, 2, 3):
            binary = (mask == cat).astype(np.uint8)
            if not binary.any():
                continue
            n, comp = cv2.connectedComponents(binary, connectivity=8)
            for c in range(1, n):  # one annotation per component (holds as instances)
                rle = mask_utils.encode(np.asfortranarray((comp == c).astype(np.uint8)))
                area = float(mask_utils.area(rle))
                bbox = [float(v) for v in mask_utils.toBbox(rle)]
                rle["counts"] = rle["counts"].decode("ascii")
                annotations.append({
                    "id": len(annotations) + 1, "image_id": img_id, "category_id": cat, "segmentation": rle,
                    "area": area, "bbox": bbox, "iscrowd": 0,
                })
    return {
        "info": {"description": "TerrainStudio hold masks (doc 004: foot blue, hand green, both red)", **(info or {})},
        "images": images, "annotations": annotations, "categories": CATEGORIES,
    }


def coco_to_masks(coco: dict) -> dict[int, np.ndarray]:
    """Decode a COCO dict (from :func:`masks_to_coco` or any tool using these categories) with
    pycocotools into ``{image id: (H, W) uint8 class map}``."""
    from pycocotools import mask as mask_utils

    for key in ("images", "annotations"):
        if key not in coco:
            raise ValueError(f"coco: expected a COCO dict with {key!r}, found keys {sorted(coco)}")
    out = {int(im["id"]): np.zeros((int(im["height"]), int(im["width"])), dtype=np.uint8) for im in coco["images"]}
    for ann in coco["annotations"]:
        img = out.get(int(ann["image_id"]))
        if img is None:
            raise ValueError(f"coco annotation {ann.get('id')}: image_id {ann['image_id']} is not in images")
        cat = int(ann["category_id"])
        if cat not in (1, 2, 3):
            raise ValueError(f"coco annotation {ann.get('id')}: expected category 1 foot, 2 hand or 3 both, found {cat}")
        seg = ann["segmentation"]
        H, W = img.shape
        if isinstance(seg, list):  # polygons
            rle = mask_utils.merge(mask_utils.frPyObjects(seg, H, W))
        elif isinstance(seg.get("counts"), list):  # uncompressed RLE
            rle = mask_utils.frPyObjects(seg, H, W)
        else:
            rle = {"size": seg["size"], "counts": seg["counts"].encode("ascii") if isinstance(seg["counts"], str) else seg["counts"]}
        with warnings.catch_warnings():  # pycocotools' __array__ copy-keyword notice under numpy 2
            warnings.simplefilter("ignore", DeprecationWarning)
            img[mask_utils.decode(rle).astype(bool)] = cat
    return out


def export_session_holds(hold_store, session_id: str, out_dir: Path, reader=None, color: bool = False,
                         coco_name: str = "holds_coco.json") -> dict:
    """Write every painted mask of a session as PNG (``<out>/<camera>/<idx>.png``) and the COCO JSON
    ``<out>/<coco_name>``. Returns ``{"pngs": [...], "coco": path, "n_images", "n_annotations"}``."""
    out_dir = Path(out_dir)
    rows = hold_store.painted_images(session_id)
    if not rows:
        raise ValueError(f"session {session_id!r}: expected painted hold masks to export, found none")
    items, pngs = [], []
    for row in rows:
        mask, version = hold_store.mask(session_id, row["camera"], row["image"])
        p = out_dir / mask_file_name(row["camera"], row["image"])
        p.parent.mkdir(parents=True, exist_ok=True)
        write_class_png(p, mask)
        pngs.append(str(p))
        if color:
            write_class_png(p.with_name(p.stem + "_color.png"), mask, color=True)
        extra = {"session": session_id, "version": version}
        if reader is not None:
            frames = reader.camera_frames(row["camera"])
            if row["image"] < len(frames):
                extra["frame"] = int(frames[row["image"]])
            tilt = reader.camera_tilt(row["camera"])
            if tilt is not None and row["image"] < len(tilt):
                extra["tilt"] = float(tilt[row["image"]])
        items.append({"camera": row["camera"], "image": row["image"], "mask": mask, **extra})
    coco = masks_to_coco(items, info={"session": session_id})
    coco_path = out_dir / coco_name
    coco_path.write_text(json.dumps(coco))
    return {"pngs": pngs, "coco": str(coco_path), "n_images": len(items), "n_annotations": len(coco["annotations"])}


def import_png_masks(hold_store, session_id: str, reader, paths: list[Path], camera: str | None = None,
                     client_id: str = "import") -> list[dict]:
    """Import PNG masks as undoable ``import`` strokes. A file is matched to its image by its path:
    ``<camera>/<index>.png`` or ``<camera>_<index>.png`` (``camera`` given: just ``<index>.png``).
    Folders are searched for ``*.png`` (colour previews ``*_color.png`` are skipped)."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(q for q in p.rglob("*.png") if not q.name.endswith("_color.png"))
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"{p}: expected a PNG file or a folder of PNG masks, found nothing")
    if not files:
        raise ValueError(f"paths: expected PNG masks, found none in {[str(p) for p in paths]}")
    cams = list(reader.cameras)
    done = []
    for f in files:
        if camera is not None:
            cam, m = camera, f.stem
        else:
            rel = f"{f.parent.name}/{f.name}"
            mt = _PNG_NAME.match(rel) if f.parent.name in cams else _PNG_NAME.match(f.name)
            if mt is None:
                raise ValueError(f"{f}: expected a name <camera>/<index>.png or <camera>_<index>.png, found {f.name!r}")
            cam, m = mt["camera"], mt["image"]
        if not str(m).isdigit():
            raise ValueError(f"{f}: expected the image index as the file name, found {f.stem!r}")
        m = int(m)
        if cam not in cams:
            raise ValueError(f"{f}: expected a camera of the session {cams}, found {cam!r}")
        n = len(reader.camera_frames(cam))
        if not 0 <= m < n:
            raise ValueError(f"{f}: expected an image index in 0..{n - 1} of camera {cam!r}, found {m}")
        info = reader.camera(cam)
        mask = read_class_png(f, shape=(int(info.height), int(info.width)))
        version = hold_store.import_mask(session_id, cam, m, mask, client_id=client_id)
        done.append({"file": str(f), "camera": cam, "image": m, "version": version})
    return done
