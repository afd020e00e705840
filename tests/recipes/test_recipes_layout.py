"""The import rules: the library never imports envs/ or recipes/, envs/ never imports recipes/, and no
recipe stage imports another stage (stages share only config, rundir, demos, rollouts, training, models,
steering_setup)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STAGES = ("collect_demos", "train_progress", "filter", "train_policy", "evaluate", "warmup", "steer", "report")


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


@pytest.mark.parametrize("folder, forbidden", [("torchrl_grrl", ("bytemini", "recipes", "benchmarks")),
                                               ("envs/bytemini", ("recipes", "benchmarks"))])
def test_imports_run_one_way(folder, forbidden):
    for path in (ROOT / folder).rglob("*.py"):
        bad = sorted(m for m in _imports(path) if m.split(".")[0] in forbidden)
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


@pytest.mark.parametrize("stage", STAGES)
def test_no_stage_imports_another(stage):
    imports = _imports(ROOT / "recipes" / "shoelace" / f"{stage}.py")
    bad = sorted(m for m in imports if any(m == f"recipes.shoelace.{s}" for s in STAGES if s != stage))
    assert not bad, f"recipes/shoelace/{stage}.py imports the stages {bad}"
