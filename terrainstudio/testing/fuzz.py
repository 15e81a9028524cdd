"""Probes of issue 14, kept as reusable generators: a corpus of bad sessions and bad requests.

* :func:`build_bad_sessions` copies one good session into a data folder, then adds one broken copy
  per way a session folder can be bad (links leaving the session or the data folder, a manifest
  nested 100,000 levels deep, PNGs with a valid header and a broken body, robot names that are
  paths, NaN / 2^63 / non-JSON manifests, truncated and pickled arrays, ...). Each must be listed
  as invalid with its reason while the good session stays served.
* :func:`request_cases` walks an OpenAPI document and yields, for every operation, requests with
  bad path / query values and bad bodies (NaN / Infinity literals, 2^63, null / lists / objects
  where numbers are expected, deep nesting, binary junk). Every one must get a 4xx, never a 500.

Run as a script to build the corpus for manual probing::

    python -m terrainstudio.testing.fuzz OUT_DIR [GOOD_SESSION]
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import Iterator

__all__ = ["build_bad_sessions", "mutate_manifests", "request_cases", "BAD_SESSIONS", "bad_values"]

#: name of each broken copy -> what is wrong with it
BAD_SESSIONS = dict(line.split(": ", 1) for line in """
link_data_outside: a data-folder entry that is a symlink to a session outside the data folder
link_array: frames/pose.npy is a symlink to a file outside the session
link_image: an RGB image is a symlink to a file outside the session
link_manifest: manifest.json is a symlink to a file outside the session
link_folder: cameras/<c>/depth is a symlink to a folder outside the session
deep_manifest: the manifest nests 100,000 levels deep
depth_body: a depth PNG with a valid header and an undecodable body
rgb_body: an RGB PNG with a valid header and a truncated body
robot_relative_path: robot.name is a path leaving the session
robot_absolute_path: robot.name is an absolute path
manifest_nan: counts.frames is NaN
manifest_bigint: counts.frames is 2^63
manifest_not_json: manifest.json is not JSON
manifest_empty: manifest.json is empty
manifest_list: manifest.json is a list
manifest_binary: manifest.json is not UTF-8
npy_truncated: frames/pose.npy is truncated
npy_pickle: frames/pose.npy is an object (pickle) array
npy_huge_shape: the files registry lists a shape of 2^62 rows
frames_is_file: frames/ is a file
image_wrong_size: an RGB image of the wrong size
""".strip().splitlines())


def _png_with_broken_body(src: Path, dst: Path, truncate: bool) -> None:
    data = bytearray(src.read_bytes())
    idat = data.find(b"IDAT")
    if truncate:
        data = data[: idat + 12]  # the header and the start of the first data chunk only
    else:
        for i in range(idat + 8, min(len(data) - 16, idat + 200)):  # garble the compressed pixels
            data[i] ^= 0x5A
    dst.write_bytes(bytes(data))


def build_bad_sessions(data_dir, good: Path, outside=None) -> dict[str, str]:
    """Fill ``data_dir`` with the good session ``good`` (as ``good``) and one broken copy per entry
    of :data:`BAD_SESSIONS`; link targets go to ``outside`` (a folder outside ``data_dir``, default
    ``<data_dir>-outside``). Returns :data:`BAD_SESSIONS`."""
    import numpy as np

    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    outside = Path(outside) if outside is not None else data_dir.parent / (data_dir.name + "-outside")
    outside.mkdir(parents=True, exist_ok=True)
    good = Path(good)
    shutil.copytree(good, data_dir / "good")

    def copy(name: str) -> Path:
        d = data_dir / name
        shutil.copytree(good, d)
        return d

    def manifest(d: Path) -> dict:
        return json.loads((d / "manifest.json").read_text())

    def write_manifest(d: Path, m) -> None:
        (d / "manifest.json").write_text(json.dumps(m))

    cam = sorted(os.listdir(good / "cameras"))[0]
    rgb0 = Path("cameras") / cam / "rgb" / "000000.png"
    depth0 = Path("cameras") / cam / "depth" / "000000.png"

    shutil.copytree(good, outside / "session")
    os.symlink(outside / "session", data_dir / "link_data_outside")

    d = copy("link_array")
    shutil.copy(d / "frames/pose.npy", outside / "pose.npy")
    (d / "frames/pose.npy").unlink()
    os.symlink(outside / "pose.npy", d / "frames/pose.npy")

    d = copy("link_image")
    shutil.copy(d / rgb0, outside / "rgb.png")
    (d / rgb0).unlink()
    os.symlink(outside / "rgb.png", d / rgb0)

    d = copy("link_manifest")
    shutil.copy(d / "manifest.json", outside / "manifest.json")
    (d / "manifest.json").unlink()
    os.symlink(outside / "manifest.json", d / "manifest.json")

    d = copy("link_folder")
    shutil.copytree(d / depth0.parent, outside / "depth")
    shutil.rmtree(d / depth0.parent)
    os.symlink(outside / "depth", d / depth0.parent)

    d = copy("deep_manifest")
    text = (d / "manifest.json").read_text()
    (d / "manifest.json").write_text(text[:-1] + ', "deep": ' + "[" * 100_000 + "]" * 100_000 + "}")

    d = copy("depth_body")
    _png_with_broken_body(good / depth0, d / depth0, truncate=False)
    d = copy("rgb_body")
    _png_with_broken_body(good / rgb0, d / rgb0, truncate=True)

    for name, robot in (("robot_relative_path", "../../../../etc/robot.yaml"), ("robot_absolute_path", "/etc/hosts")):
        d = copy(name)
        m = manifest(d)
        m["robot"]["name"] = robot
        write_manifest(d, m)

    d = copy("manifest_nan")
    (d / "manifest.json").write_text((d / "manifest.json").read_text().replace('"frames": 30', '"frames": NaN', 1))
    d = copy("manifest_bigint")
    m = manifest(d)
    m["counts"]["frames"] = 2**63
    write_manifest(d, m)
    d = copy("manifest_not_json")
    (d / "manifest.json").write_text("{this is not json")
    d = copy("manifest_empty")
    (d / "manifest.json").write_text("")
    d = copy("manifest_list")
    (d / "manifest.json").write_text("[1, 2, 3]")
    d = copy("manifest_binary")
    (d / "manifest.json").write_bytes(b"\xff\xfe\x00garbage\x80")

    d = copy("npy_truncated")
    raw = (d / "frames/pose.npy").read_bytes()
    (d / "frames/pose.npy").write_bytes(raw[: len(raw) // 2])
    d = copy("npy_pickle")
    np.save(d / "frames/pose.npy", np.array([{"a": 1}] * 30, dtype=object), allow_pickle=True)
    d = copy("npy_huge_shape")
    m = manifest(d)
    m["files"]["frames/pose.npy"]["shape"] = [2**62, 6]
    write_manifest(d, m)
    d = copy("frames_is_file")
    shutil.rmtree(d / "frames")
    (d / "frames").write_text("not a folder")

    d = copy("image_wrong_size")
    from PIL import Image

    Image.new("RGB", (7, 5)).save(d / rgb0)
    return dict(BAD_SESSIONS)


# ------------------------------------------------------------------------------ requests
def bad_values() -> list:
    """Values that a typed parameter or body field must refuse (or take) without a 500."""
    return [None, [], {}, [1, 2], {"a": 1}, "", "x" * 600, -1, 2**63, -(2**63) - 1, 10**30, 1.5, True,
            "NaN", "1e400", "../../etc/passwd", "a/../b", "%00", "\u202e\u0000", 0]


_RAW_BODIES = [
    b'{"x": NaN}', b'{"x": Infinity, "y": -Infinity}', b"NaN", b"[" * 50_000 + b"]" * 50_000,
    b'{"a": ' * 5000 + b"1" + b"}" * 5000, b"\xff\xfe\x00\x01", b"", b"null", b"[]", b"0",
    b'{"base_version": 9223372036854775808}', b'{"base_version": 1e400}',
]


def _fill(schema: dict, doc: dict, value, depth: int = 0):
    """A body like ``schema`` with every leaf set to ``value`` (refs resolved, depth bounded)."""
    if depth > 6:
        return value
    if "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = doc.get("components", {}).get("schemas", {}).get(name, {})
    for key in ("anyOf", "oneOf", "allOf"):
        if key in schema and schema[key]:
            return _fill(schema[key][0], doc, value, depth + 1)
    if schema.get("type") == "object" or "properties" in schema:
        return {k: _fill(v, doc, value, depth + 1) for k, v in (schema.get("properties") or {}).items()}
    if schema.get("type") == "array":
        return [_fill(schema.get("items") or {}, doc, value, depth + 1)]
    return value


def request_cases(doc: dict, path_values: dict[str, list[str]], good_values: dict[str, str]) -> Iterator[dict]:
    """Requests ``{method, url, params, content, headers}`` for every operation of OpenAPI ``doc``.

    ``path_values``: bad values per path parameter name (plus ``"*"`` for any); ``good_values``: a
    valid value per path parameter name (so a bad query or body reaches the route's own checks).
    """
    for path, ops in doc.get("paths", {}).items():
        for method, op in ops.items():
            params = op.get("parameters") or []
            names = [p["name"] for p in params if p.get("in") == "path"]
            good_path = path
            for n in names:
                good_path = good_path.replace("{" + n + "}", good_values.get(n, "x"))
            # bad path parameters
            for n in names:
                for v in path_values.get(n, []) + path_values.get("*", []):
                    yield {"method": method.upper(), "url": good_path.replace(good_values.get(n, "x"), v, 1), "params": {},
                           "content": None, "headers": {}}
            # bad query parameters
            for p in params:
                if p.get("in") != "query":
                    continue
                for v in bad_values():
                    q = v if isinstance(v, (str, int, float)) and not isinstance(v, bool) else json.dumps(v)
                    yield {"method": method.upper(), "url": good_path, "params": {p["name"]: str(q)}, "content": None, "headers": {}}
            body = op.get("requestBody")
            if not body:
                continue
            types = list((body.get("content") or {}).keys())
            ctype = types[0] if types else "application/json"
            if ctype == "application/json":
                schema = body["content"][ctype].get("schema") or {}
                for v in bad_values():
                    yield {"method": method.upper(), "url": good_path, "params": {"base_version": "0"},
                           "content": json.dumps(_fill(schema, doc, v)).encode(), "headers": {"content-type": ctype}}
            for raw in _RAW_BODIES + [b"session,t_start,class_id\nx,99999999999999999999999,1\n",
                                      b"t_start,class_id\n9223372036854775808,1\n", b"\x89PNG\r\n\x1a\n" + b"\x00" * 40]:
                yield {"method": method.upper(), "url": good_path, "params": {"base_version": "0"}, "content": raw,
                       "headers": {"content-type": ctype}}


if __name__ == "__main__":  # pragma: no cover - manual probing
    out = Path(sys.argv[1])
    if len(sys.argv) > 2:
        src = Path(sys.argv[2])
    else:
        from terrainstudio.testing.synthetic import make_synthetic_session

        src = make_synthetic_session(out.parent / (out.name + "-src"), "run", n_frames=30, n_keyframes=2,
                                     grid_shape=(64, 64), n_images=2, image_size=(32, 24), lidar_points=64)
    for name, why in build_bad_sessions(out, src).items():
        print(f"{name}: {why}")


# ------------------------------------------------------------------------------ random manifests
def _leaf_paths(obj, prefix=()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _leaf_paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            out += _leaf_paths(v, prefix + (i,))
    return out


def mutate_manifests(data_dir, good: Path, n: int = 200, seed: int = 0) -> list[str]:
    """``n`` copies of ``good`` (array and image files hard-linked, so they cost no space) whose
    manifests have one to three random fields replaced by a bad value or removed. Returns the
    names (``mut_000`` ...)."""
    import random

    rng = random.Random(seed)
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    base = json.loads((Path(good) / "manifest.json").read_text())
    paths = _leaf_paths(base)
    deep: list = [0]
    for _ in range(20):
        deep = [deep]
    values = [None, [], {}, "", "x", -1, 0, 1, 2**63, -(2**63) - 1, 1e308, float("nan"), float("inf"), True, 0.5,
              deep, "../../etc", [1, 2, 3], {"a": None}, "a" * 10_000]
    names = []
    for i in range(n):
        m = json.loads(json.dumps(base))
        for _ in range(rng.randint(1, 3)):
            path = rng.choice(paths)
            parent = m
            try:
                for k in path[:-1]:
                    parent = parent[k]
                if isinstance(parent, dict) and rng.random() < 0.2:
                    parent.pop(path[-1], None)
                else:
                    parent[path[-1]] = rng.choice(values)
            except (KeyError, IndexError, TypeError):
                continue
        name = f"mut_{i:03d}"
        shutil.copytree(good, data_dir / name, copy_function=os.link)
        (data_dir / name / "manifest.json").unlink()
        (data_dir / name / "manifest.json").write_text(json.dumps(m))
        names.append(name)
    return names
