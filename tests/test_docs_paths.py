"""Every path and module the README and docs/ name exists: a file or folder of the repository
(``controller/loop/safety.py``, ``deploy/``), or one of our modules with the name after it
(``controller.loop.safety``, ``calibration.zeroing.zero_tendons``, ``python -m tdcr.doctor``)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP = ("firmware_bridge", "controller", "calibration", "simulator", "tdcr", "benchmarks", "tests",
       "docs", "deploy")
DOCS = sorted([ROOT / "README.md", *(ROOT / "docs").glob("*.md")])
#: a backquoted word: a path under one of our folders, or a dotted name starting with a package
PATH = re.compile(r"`((?:{})/[\w./-]*)".format("|".join(TOP)))
DOTTED = re.compile(r"`(?:python -m )?((?:{})(?:\.\w+)+)".format("|".join(TOP[:6])))


def _names_in(path: Path) -> set[str]:
    """Top-level names a module defines or imports (functions, classes, assignments)."""
    names: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names.update(t.id for t in targets if isinstance(t, ast.Name))
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def _module_file(parts: list[str]) -> Path | None:
    base = ROOT.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


#: rig-file keys (``calibration.pretension_mm`` is the [calibration] section's, not a module's)
RIG_KEYS = set(re.findall(r"(?m)^    (\w+): ", (ROOT / "controller" / "rig_config.py").read_text()))


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    if len(parts) == 2 and (parts[1] in RIG_KEYS or parts[1] in ("json", "toml", "NAME")):
        return True  # a rig-file key, a file name, a placeholder
    for k in range(len(parts), 0, -1):
        f = _module_file(parts[:k])
        if f is not None:
            rest = parts[k:]
            if not rest:
                return True
            if rest[0] in _names_in(f):
                return True
            # a class's method or attribute: look for it in the module's text
            name = re.escape(rest[-1])
            return bool(re.search(rf"\b(def|class)\s+{name}\b|\b{name}\s*[:=]", f.read_text()))
    return False


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_path_and_module_named_exists(doc):
    text = doc.read_text()
    missing = []
    for m in PATH.finditer(text):
        p = m.group(1).rstrip(".").split(":")[0]
        if "*" in p or "<" in p or "NAME" in p:
            continue
        if not (ROOT / p).exists():
            missing.append(p)
    for m in DOTTED.finditer(text):
        if not _resolves(m.group(1).rstrip(".")):
            missing.append(m.group(1))
    assert not missing, f"{doc.name} names what does not exist: {sorted(set(missing))}"


def test_the_check_sees_a_missing_path():
    assert _resolves("controller.loop.safety") and _resolves("tdcr.cli.main")
    assert not _resolves("controller.loop_timing") and not _resolves("controller.run")
    assert PATH.search("see `controller/loop.py`").group(1) == "controller/loop.py"
    assert not (ROOT / "controller/loop.py").exists()
