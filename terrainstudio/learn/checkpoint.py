"""Checkpoints: safetensors weights with a model card, an architecture registry, content hashes.

A checkpoint is a folder::

    model.safetensors   the network's state dict (safetensors: no pickles anywhere)
    card.json           the ModelCard (what the network is, what it was trained on, how well it did)
    README.md           a short markdown model card rendered from card.json
    loss_curve.png      the training / validation curves drawn from the history (when one is given)

``load_checkpoint`` rebuilds the network from the registered architecture named in the card and
loads the weights strictly; every mismatch between card, file and network is a ``ValueError``
that names the problem.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib
import json
import math
import os
import subprocess
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CARD_FILE = "card.json"
README_FILE = "README.md"
CURVE_FILE = "loss_curve.png"
MAX_CHECKPOINT_BYTES = 10 * 1024 * 1024  # shipped models are at most 10 MB (issue 13)

__all__ = [
    "FORMAT_VERSION",
    "MAX_CHECKPOINT_BYTES",
    "ModelCard",
    "architectures",
    "build_model",
    "check_checkpoint_size",
    "data_entry",
    "checkpoint_hash",
    "checkpoint_size_bytes",
    "file_sha256",
    "git_commit",
    "load_checkpoint",
    "read_card",
    "register_architecture",
    "render_card_markdown",
    "save_checkpoint",
    "session_content_hash",
    "write_card",
    "write_loss_curve",
]


# --------------------------------------------------------------------------------------------
# model card


@dataclass
class ModelCard:
    """What a checkpoint is; stored as ``card.json``, rendered as ``README.md``."""

    name: str
    task: str
    method: str
    robot: str
    architecture: dict
    input_channels: list[str]
    data: list[dict]
    config: dict
    git_commit: str | None
    metrics: dict
    train_time_s: float
    n_parameters: int
    weights_sha256: str
    created: str
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(_jsonable(self.to_dict()), indent=2, sort_keys=False, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelCard:
        """Build a card from a parsed ``card.json``; ``ValueError`` naming missing / unknown fields."""
        if not isinstance(d, Mapping):
            raise ValueError(f"model card must be a JSON object, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        required = {
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }
        missing = sorted(required - set(d))
        if missing:
            raise ValueError(f"model card is missing the field(s) {', '.join(missing)}")
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"model card has unknown field(s) {', '.join(unknown)}")
        version = d.get("format_version", FORMAT_VERSION)
        if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
            raise ValueError(
                f"model card format_version {version!r} is not supported (this version reads 1..{FORMAT_VERSION})"
            )
        arch = d["architecture"]
        if not isinstance(arch, Mapping) or not isinstance(arch.get("name"), str):
            raise ValueError('model card field architecture must be {"name": str, "kwargs": {...}}')
        if not isinstance(arch.get("kwargs", {}), Mapping):
            raise ValueError("model card field architecture.kwargs must be a JSON object")
        return cls(**{k: d[k] for k in d})


def _jsonable(x: Any) -> Any:
    """Plain JSON types (Paths to str, tuples to lists, numpy / torch scalars to Python)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, torch.Tensor) and x.numel() == 1:
        return _jsonable(x.item())
    if hasattr(x, "item") and callable(x.item) and getattr(x, "shape", None) == ():
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None  # strict JSON (browsers reject NaN): an undefined metric is null
    if x is None or isinstance(x, (str, int, float, bool)):
        return x
    return str(x)


# --------------------------------------------------------------------------------------------
# architecture registry

_REGISTRY: dict[str, Callable[..., nn.Module]] = {}


def register_architecture(name: str, factory: Callable[..., nn.Module] | None = None):
    """Register ``factory(**kwargs) -> nn.Module`` under ``name``; usable as a decorator.

    Re-registering the same factory is a no-op; another factory under a taken name is an error.
    The factory's module is recorded in checkpoints (``architecture["module"]``) so that
    ``load_checkpoint`` in a fresh process imports it (only modules of ``terrainstudio``).
    """

    def _register(f: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        old = _REGISTRY.get(name)
        if old is not None and old is not f and _qualname(old) != _qualname(f):
            raise ValueError(f"architecture {name!r} is already registered by {_qualname(old)}")
        _REGISTRY[name] = f
        return f

    if factory is None:
        return _register
    return _register(factory)


def _qualname(f: Callable) -> str:
    return f"{getattr(f, '__module__', '?')}.{getattr(f, '__qualname__', repr(f))}"


def architectures() -> dict[str, str]:
    """Registered architecture names -> ``module.factory``."""
    return {k: _qualname(v) for k, v in sorted(_REGISTRY.items())}


def architecture_module(name: str) -> str | None:
    """The module that registered ``name`` (None for unknown names and for ``__main__``)."""
    f = _REGISTRY.get(name)
    module = getattr(f, "__module__", None) if f is not None else None
    return None if module == "__main__" else module


def build_model(architecture: Mapping[str, Any]) -> nn.Module:
    """The registered network ``architecture["name"](**architecture["kwargs"])``."""
    name = architecture.get("name")
    if name not in _REGISTRY:
        module = architecture.get("module")
        if isinstance(module, str) and (module == "terrainstudio" or module.startswith("terrainstudio.")):
            try:
                importlib.import_module(module)
            except ImportError as e:
                raise ValueError(f"architecture {name!r}: its module {module} cannot be imported ({e})") from e
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise ValueError(f"unknown architecture {name!r} (registered: {known})")
    kwargs = dict(architecture.get("kwargs") or {})
    try:
        model = _REGISTRY[name](**kwargs)
    except TypeError as e:
        raise ValueError(f"architecture {name!r} does not accept the kwargs {kwargs}: {e}") from e
    if not isinstance(model, nn.Module):
        raise ValueError(f"architecture {name!r} returned {type(model).__name__}, not a torch.nn.Module")
    return model


# --------------------------------------------------------------------------------------------
# hashes and provenance


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


_SESSION_HASH_CACHE: dict[tuple, str] = {}


def session_content_hash(path: str | Path) -> str:
    """Stable 16-hex-digit content hash of a session folder.

    Covers ``manifest.json`` (bytes), the relative path and size of every file, and the bytes of
    every array file (``.npy``); ``derived/`` (computed results) is left out and image files count
    by path and size only, which keeps it fast. The result is cached per (path, sizes, mtimes).
    """
    root = Path(path)
    manifest = root / "manifest.json"
    if not manifest.is_file():
        raise ValueError(f"{root} is not a session folder (no manifest.json)")
    files = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel == "derived" or rel.startswith("derived/") or not p.is_file():
            continue
        st = p.stat()
        files.append((rel, st.st_size, st.st_mtime_ns))
    key = (str(root.resolve()), tuple(files))
    if key in _SESSION_HASH_CACHE:
        return _SESSION_HASH_CACHE[key]
    h = hashlib.sha256(b"terrainstudio-session-v1\0")
    for rel, size, _ in files:
        h.update(f"{rel}\0{size}\0".encode())
        if rel == "manifest.json" or rel.endswith(".npy"):
            h.update(file_sha256(root / rel).encode())
    digest = h.hexdigest()[:16]
    _SESSION_HASH_CACHE[key] = digest
    return digest


def data_entry(path: str | Path, split: str = "train") -> dict:
    """A model card ``data`` entry for a session folder: name, path, content hash, split."""
    p = Path(path)
    return {"name": p.name, "path": str(p), "hash": session_content_hash(p), "split": split}


def checkpoint_hash(path: str | Path) -> str:
    """Short (12 hex digits) sha256 of a checkpoint's weights file: the infer method version."""
    p = Path(path)
    weights = p / WEIGHTS_FILE if p.is_dir() else p
    if not weights.is_file():
        raise ValueError(f"checkpoint {p}: {WEIGHTS_FILE} not found")
    return file_sha256(weights)[:12]


def git_commit(path: str | Path | None = None) -> str | None:
    """HEAD commit of the git checkout holding ``path`` (default: this package); None if none."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    if where.is_file():
        where = where.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(where), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    if out.returncode != 0 or len(commit) != 40:
        return None
    return commit


def checkpoint_size_bytes(path: str | Path) -> int:
    """Bytes of a checkpoint folder, without the resume state in ``last/``."""
    root = Path(path)
    return sum(
        p.stat().st_size
        for p in root.rglob("*")
        if p.is_file() and p.relative_to(root).parts[0] not in ("last",)
    )


def check_checkpoint_size(path: str | Path, max_bytes: int = MAX_CHECKPOINT_BYTES) -> int:
    """``ValueError`` when a checkpoint (without ``last/``) exceeds ``max_bytes``; returns its size."""
    size = checkpoint_size_bytes(path)
    if size > max_bytes:
        raise ValueError(
            f"checkpoint {path} is {size / 1e6:.2f} MB, over the limit of {max_bytes / 1e6:.2f} MB"
        )
    return size


# --------------------------------------------------------------------------------------------
# save / load


def state_to_cpu(model_or_state: nn.Module | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A detached, contiguous CPU copy of a state dict (unwraps DDP / DataParallel)."""
    if isinstance(model_or_state, nn.Module):
        model = getattr(model_or_state, "module", model_or_state)
        state = model.state_dict()
    else:
        state = model_or_state
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def serialize_weights(state: Mapping[str, torch.Tensor]) -> bytes:
    from safetensors.torch import save

    return save(dict(state), metadata={"format": "pt", "terrainstudio_format": str(FORMAT_VERSION)})


def save_checkpoint(
    out_dir: str | Path,
    model_or_state: nn.Module | Mapping[str, torch.Tensor],
    card: ModelCard,
    history: list[dict] | None = None,
) -> Path:
    """Write weights, card (with ``weights_sha256`` / ``n_parameters`` filled in), README and curve.

    The card object is updated in place. Returns the folder.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = state_to_cpu(model_or_state)
    data = serialize_weights(state)
    card.weights_sha256 = hashlib.sha256(data).hexdigest()
    if isinstance(model_or_state, nn.Module):
        card.n_parameters = sum(p.numel() for p in getattr(model_or_state, "module", model_or_state).parameters())
    elif not card.n_parameters:
        card.n_parameters = sum(v.numel() for v in state.values() if v.is_floating_point())
    if not card.created:
        card.created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    _atomic_write(out / WEIGHTS_FILE, data)
    curve = None
    if history:
        curve = write_loss_curve(out / CURVE_FILE, history, select_metric=card.config.get("select_metric"))
    _atomic_write(out / CARD_FILE, card.to_json().encode())
    _atomic_write(out / README_FILE, render_card_markdown(card, curve is not None).encode())
    return out


def write_card(out_dir: str | Path, card: ModelCard) -> Path:
    """Rewrite ``card.json`` and ``README.md`` of a checkpoint (e.g. to add evaluation metrics).

    The weights stay as they are; their sha256 must still be the card's.
    """
    out = Path(out_dir)
    weights = out / WEIGHTS_FILE
    if not weights.is_file() or file_sha256(weights) != card.weights_sha256:
        raise ValueError(f"checkpoint {out}: the card's weights_sha256 is not that of {WEIGHTS_FILE}")
    _atomic_write(out / CARD_FILE, card.to_json().encode())
    _atomic_write(out / README_FILE, render_card_markdown(card, (out / CURVE_FILE).is_file()).encode())
    return out


def read_card(path: str | Path) -> ModelCard:
    """The validated ``card.json`` of a checkpoint folder."""
    root = Path(path)
    card_path = root / CARD_FILE
    if not card_path.is_file():
        raise ValueError(f"checkpoint {root}: {CARD_FILE} not found")
    try:
        raw = json.loads(card_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"checkpoint {root}: {CARD_FILE} is not valid JSON ({e})") from e
    try:
        return ModelCard.from_dict(raw)
    except ValueError as e:
        raise ValueError(f"checkpoint {root}: {e}") from e


def load_checkpoint(
    path: str | Path,
    *,
    task: str | None = None,
    robot: str | None = None,
    map_location: str | torch.device = "cpu",
) -> tuple[nn.Module, ModelCard]:
    """Rebuild the network named by the card, load the weights strictly, return ``(model, card)``.

    ``path`` is the checkpoint folder (or its ``model.safetensors`` / ``card.json``). The model is
    returned in eval mode on ``map_location``. ``ValueError`` on: a missing folder or file, an
    invalid card, another task or robot than asked for, a weights file whose sha256 is not the
    card's, a corrupted safetensors file, an unknown architecture, tensor names missing from or
    extra to the network, and tensor shapes that differ from the network's.
    """
    root = Path(path)
    if root.is_file() and root.name in (WEIGHTS_FILE, CARD_FILE):
        root = root.parent
    if not root.is_dir():
        raise ValueError(f"checkpoint folder {root} not found")
    card = read_card(root)
    if task is not None and card.task != task:
        raise ValueError(f"checkpoint {root} is a {card.task!r} model, not {task!r}")
    if robot is not None and card.robot != robot:
        raise ValueError(f"checkpoint {root} was trained for robot {card.robot!r}, not {robot!r}")
    weights = root / WEIGHTS_FILE
    if not weights.is_file():
        raise ValueError(f"checkpoint {root}: {WEIGHTS_FILE} not found")
    data = weights.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    if sha != card.weights_sha256:
        raise ValueError(
            f"checkpoint {root}: sha256 of {WEIGHTS_FILE} is {sha[:12]}..., the card says "
            f"{str(card.weights_sha256)[:12]}... (file changed or corrupted)"
        )
    from safetensors.torch import load as st_load

    try:
        state = st_load(data)
    except Exception as e:  # safetensors raises its own SafetensorError (and others on garbage)
        raise ValueError(f"checkpoint {root}: {WEIGHTS_FILE} is not a valid safetensors file ({e})") from e
    model = build_model(card.architecture)
    check_state_matches(model, state, where=f"checkpoint {root}")
    model.load_state_dict(state, strict=True)
    model.to(map_location)
    model.eval()
    return model, card


def check_state_matches(model: nn.Module, state: Mapping[str, torch.Tensor], where: str = "state") -> None:
    """``ValueError`` listing tensor names missing / extra and shape mismatches against ``model``."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    problems = []
    if missing:
        problems.append(f"tensors missing from the weights: {_few(missing)}")
    if extra:
        problems.append(f"tensors the network does not have: {_few(extra)}")
    shapes = [
        f"{k} {tuple(state[k].shape)} vs network {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if shapes:
        problems.append(f"shape mismatch: {_few(shapes)}")
    if problems:
        raise ValueError(f"{where} does not fit its architecture: " + "; ".join(problems))


def _few(items: list[str], n: int = 6) -> str:
    s = ", ".join(items[:n])
    return s + (f" (+{len(items) - n} more)" if len(items) > n else "")


# --------------------------------------------------------------------------------------------
# README and loss curve


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def render_card_markdown(card: ModelCard, with_curve: bool = False) -> str:
    """A short markdown model card."""
    lines = [
        f"# {card.name}",
        "",
        f"{card.task} model, method `{card.method}`, robot `{card.robot}`, "
        f"architecture `{card.architecture.get('name')}` ({card.n_parameters:,} parameters).",
        "",
        "| field | value |",
        "|---|---|",
        f"| input channels | {', '.join(card.input_channels) or '-'} |",
        f"| architecture kwargs | `{json.dumps(card.architecture.get('kwargs', {}), sort_keys=True)}` |",
        f"| training time | {card.train_time_s:.1f} s |",
        f"| git commit | {card.git_commit or 'not a git checkout'} |",
        f"| weights sha256 | `{card.weights_sha256[:16]}` |",
        f"| created | {card.created} |",
        "",
        "## Metrics (selected checkpoint, validation set)",
        "",
    ]
    scalars = {k: v for k, v in card.metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    if scalars:
        lines += ["| metric | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in scalars.items()]
    else:
        lines.append("none recorded")
    lines += ["", "## Data", ""]
    if card.data:
        lines += ["| session | split | content hash |", "|---|---|---|"]
        lines += [f"| {d.get('name', d.get('path', '?'))} | {d.get('split', '-')} | `{d.get('hash', '-')}` |" for d in card.data]
    else:
        lines.append("none recorded")
    cfg = {k: v for k, v in card.config.items() if not isinstance(v, (dict, list))}
    lines += ["", "## Config", "", "`" + json.dumps(_jsonable(cfg), sort_keys=True) + "`", ""]
    if with_curve:
        lines += ["## Loss curve", "", f"![loss curve]({CURVE_FILE})", ""]
    return "\n".join(lines)


_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189)]


def write_loss_curve(
    path: str | Path, history: list[dict], select_metric: str | None = None, size: tuple[int, int] = (640, 400)
) -> Path | None:
    """Draw train loss and validation metric(s) per epoch into a PNG (Pillow); None if nothing to draw."""
    from PIL import Image, ImageDraw, ImageFont

    epochs = [r for r in history if r.get("kind", "epoch") == "epoch"]
    keys = ["train_loss"] + [k for k in ("val_loss", select_metric) if k and k != "train_loss"]
    keys = list(dict.fromkeys(keys))
    series = {}
    for k in keys:
        pts = [
            (float(r.get("epoch_float", r["epoch"])), float(r[k]))
            for r in epochs
            if isinstance(r.get(k), (int, float)) and math.isfinite(r[k])
        ]
        if pts:
            series[k] = pts
    if not series:
        return None
    ys = [y for pts in series.values() for _, y in pts]
    xs = [x for pts in series.values() for x, _ in pts]
    log = min(ys) > 0 and max(ys) / min(ys) > 20
    ty = (lambda y: math.log10(y)) if log else (lambda y: y)
    y0, y1 = min(map(ty, ys)), max(map(ty, ys))
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    x0, x1 = min(xs), max(xs)
    if x1 - x0 < 1e-12:
        x0, x1 = x0 - 0.5, x1 + 0.5
    w, h = size
    left, right, top, bottom = 70, 20, 20, 45
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()

    def px(x: float, y: float) -> tuple[float, float]:
        return (
            left + (x - x0) / (x1 - x0) * (w - left - right),
            h - bottom - (ty(y) - y0) / (y1 - y0) * (h - top - bottom),
        )

    draw.rectangle([left, top, w - right, h - bottom], outline="black")
    for i in range(5):
        fy = y0 + (y1 - y0) * i / 4
        yy = h - bottom - (fy - y0) / (y1 - y0) * (h - top - bottom)
        draw.line([left - 4, yy, left, yy], fill="black")
        draw.text((4, yy - 6), f"{10 ** fy if log else fy:.3g}", fill="black", font=font)
        fx = x0 + (x1 - x0) * i / 4
        xx = left + (fx - x0) / (x1 - x0) * (w - left - right)
        draw.line([xx, h - bottom, xx, h - bottom + 4], fill="black")
        draw.text((xx - 8, h - bottom + 8), f"{fx:.3g}", fill="black", font=font)
    draw.text((w // 2 - 20, h - 16), "epoch" + ("   (log y)" if log else ""), fill="black", font=font)
    for i, (k, pts) in enumerate(series.items()):
        colour = _COLOURS[i % len(_COLOURS)]
        xy = [px(x, y) for x, y in pts]
        if len(xy) > 1:
            draw.line(xy, fill=colour, width=2)
        for x, y in xy:
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
        draw.line([w - right - 150, top + 12 + 14 * i, w - right - 130, top + 12 + 14 * i], fill=colour, width=2)
        draw.text((w - right - 125, top + 6 + 14 * i), k, fill="black", font=font)
    out = Path(path)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}.png")
    img.save(tmp, format="PNG")
    os.replace(tmp, out)
    return out
