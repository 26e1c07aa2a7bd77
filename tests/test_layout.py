"""Import rules of the layout (docs/design.md): dyn_test reads kin_train through its public
contract only, and training code never imports MuJoCo or dm_control."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path, top_level_only: bool = False) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = []
    for node in nodes:
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


def test_dyn_test_imports_kin_train_only_through_its_api():
    bad = {}
    for path in sorted((ROOT / "dyn_test").glob("*.py")):
        used = [m for m in _imports(path) if m == "kin_train" or m.startswith("kin_train.")]
        wrong = [m for m in used if m != "kin_train.api"]
        if wrong:
            bad[path.name] = wrong
    assert not bad, f"dyn_test modules import kin_train internals: {bad}"


def test_training_code_never_imports_mujoco_at_module_level():
    """A baseline that wraps a MuJoCo-based solver imports it where it is used."""
    bad = {}
    for path in sorted((ROOT / "kin_train").rglob("*.py")):
        used = [m for m in _imports(path, top_level_only=True)
                if m.split(".")[0] in ("mujoco", "dm_control", "mink")]
        if used:
            bad[str(path.relative_to(ROOT))] = used
    assert not bad, bad


def test_the_rules_see_a_violation(tmp_path):
    """The checker is not blind: an internal import and a module-level mujoco import count."""
    f = tmp_path / "x.py"
    f.write_text("import mujoco\nfrom kin_train.env import ReachEnv\n")
    assert "kin_train.env" in _imports(f) and "mujoco" in _imports(f, top_level_only=True)
