"""The package's layering (docs/ARCHITECTURE.md): no module under terrainstudio/ imports from a layer
above its own. Read from the source with ast, so a lazy import inside a function counts too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "terrainstudio"

# lowest first; a module may import its own layer and the ones below it
LAYERS = ["core", "robots", "physics", "sessions", "testing", "labels", "learn", "infer", "viz", "workspace",
          "server", "commands", "cli"]
RANK = {name: i for i, name in enumerate(LAYERS)}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "terrainstudio" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(ROOT.parent).with_suffix("")
    pkg = list(rel.parts[:-1]) if rel.name != "__init__" else list(rel.parts[:-1])
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)] if node.level > 1 else pkg
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
    return out


def _violations() -> list[str]:
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent)
        own = rel.parts[1].removesuffix(".py") if len(rel.parts) > 1 else None
        if own not in RANK:
            continue
        for line, mod in _imports(path):
            other = _layer(mod)
            if other in RANK and RANK[other] > RANK[own]:
                bad.append(f"{rel}:{line} ({own}) imports {mod} ({other})")
    return bad


def test_every_package_is_in_a_layer():
    pkgs = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert pkgs <= set(LAYERS), f"packages without a layer: {sorted(pkgs - set(LAYERS))}"


def test_no_module_imports_a_layer_above_its_own():
    bad = _violations()
    assert not bad, "imports from a layer above:\n" + "\n".join(bad)


@pytest.mark.parametrize("below", ["core", "robots", "physics", "sessions", "labels", "learn", "infer", "viz", "workspace"])
def test_nothing_below_server_imports_fastapi(below):
    hits = []
    for path in sorted((ROOT / below).rglob("*.py")):
        for line, mod in _imports(path):
            if mod.split(".")[0] in ("fastapi", "starlette", "uvicorn"):
                hits.append(f"{path.relative_to(ROOT.parent)}:{line} imports {mod}")
    assert not hits, "\n".join(hits)
