"""Imports point one way (README, architecture):

    estimator  ←  krang_hw.sim  ←  krang_hw.app  ←  replay, krang_hw.cli
    krang_hw (bus layer)        ←  krang_hw.app

The estimator knows nothing of the bus, the simulated world or replay; the bus layer knows
nothing of the estimator, the simulated world, zenoh, MCAP or the joining layer. Checked on
every import statement of every module, lazy ones inside functions included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "krang_hw":
        if len(parts) > 1 and parts[1] in ("sim", "app", "cli"):
            return f"krang_hw.{parts[1]}"
        return "bus"
    return parts[0]


# what each layer may import, of the project's own and of the I/O libraries that define a layer
ALLOWED = {
    "estimator": {"estimator"},
    "bus": {"bus"},
    "krang_hw.sim": {"estimator", "krang_hw.sim"},
    "krang_hw.app": {"estimator", "bus", "krang_hw.sim", "krang_hw.app"},
    "replay": {"estimator", "bus", "krang_hw.sim", "krang_hw.app", "replay"},
    "krang_hw.cli": {"estimator", "bus", "krang_hw.sim", "krang_hw.app", "replay"},
}
PROJECT = {"estimator", "krang_hw", "replay"}
IO_LIBS = {"zenoh", "mcap", "can"}
IO_ALLOWED = {"estimator": set(), "krang_hw.sim": set(), "bus": {"can"}}


def _modules() -> list[Path]:
    return sorted(p for pkg in PROJECT for p in (ROOT / pkg).rglob("*.py"))


def _imports(path: Path) -> set[str]:
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_one_way(path: Path) -> None:
    own = _layer(".".join(path.relative_to(ROOT).with_suffix("").parts))
    bad = []
    for mod in _imports(path):
        top = mod.split(".")[0]
        if top in PROJECT and _layer(mod) not in ALLOWED[own]:
            bad.append(mod)
        if top in IO_LIBS and own in IO_ALLOWED and top not in IO_ALLOWED[own]:
            bad.append(mod)
    assert not bad, f"{path.relative_to(ROOT)} ({own}) imports {sorted(bad)}"


def test_the_rule_sees_a_violation(tmp_path: Path) -> None:
    bad = tmp_path / "x.py"
    bad.write_text("def f():\n    from krang_hw.protocol import KrangProtocol\n")
    assert "krang_hw.protocol" in _imports(bad)
    assert _layer("krang_hw.protocol") not in ALLOWED["estimator"]
