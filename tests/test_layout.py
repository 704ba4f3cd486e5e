"""The layout is the pipeline: each stage imports only the stages upstream of it.

Read from the source with `ast`, so that an import added anywhere (a function's body
included) that points back up the pipeline fails here, naming the file and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: The controller's stages in pipeline order; a stage may import itself and those before it.
STAGES = ("model", "config", "plan", "stream", "servo", "run", "report", "cli")
#: Where each part of the package lives in the repository.
SOURCES = {"orthoglide": ROOT / "controller", "orthoglide.drivers": ROOT / "drivers",
           "orthoglide.data": ROOT / "config"}


def module_name(path: Path) -> str:
    for package, folder in sorted(SOURCES.items(), key=lambda item: -len(item[0])):
        if folder in path.parents:
            parts = path.relative_to(folder).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            return ".".join((package,) + parts)
    raise AssertionError(path)


def imports(path: Path, text: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute module name) of every orthoglide import in a file (or in `text` as that file)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    tree = ast.parse(path.read_text() if text is None else text, str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[:len(package.split(".")) - node.level + 1]
            if node.module:
                found.append((node.lineno, ".".join(base + [node.module])))
            else:
                found += [(node.lineno, ".".join(base + [alias.name])) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, node.module))
    return [(line, module) for line, module in found if module.split(".")[0] == "orthoglide"]


def stage_of(module: str) -> str | None:
    """The controller stage a module belongs to; None for the package's own top level."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in STAGES else None


def upstream_violations(path: Path, text: str | None = None) -> list[str]:
    """Imports of a controller module that point downstream of its own stage."""
    own = stage_of(module_name(path))
    found = []
    for line, module in imports(path, text):
        if module.startswith(("orthoglide.drivers", "orthoglide.data")):
            continue                        # the drive layer and the shipped files are below every stage
        target = stage_of(module)
        if own is not None and (target is None or STAGES.index(target) > STAGES.index(own)):
            found.append(f"{path.relative_to(ROOT)}:{line}: stage '{own}' imports {module}, downstream of it")
    return found


def python_files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.py"))


@pytest.mark.parametrize("path", python_files(SOURCES["orthoglide"]), ids=lambda p: str(p.relative_to(ROOT)))
def test_controller_stages_import_only_upstream(path):
    assert upstream_violations(path) == []


@pytest.mark.parametrize("path", python_files(SOURCES["orthoglide.drivers"]) + python_files(SOURCES["orthoglide.data"]),
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_drive_layer_and_data_import_nothing_of_the_controller(path):
    for line, module in imports(path):
        assert module.startswith(("orthoglide.drivers", "orthoglide.data")), (
            f"{path.relative_to(ROOT)}:{line}: imports {module}")


def test_every_controller_folder_is_a_known_stage():
    folders = {p.name for p in SOURCES["orthoglide"].iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(STAGES)


@pytest.mark.parametrize("source", ["from orthoglide.servo.loop import ServoLoop\n",
                                    "def f():\n    from ..servo import loop\n",
                                    "import orthoglide.cli.main\n",
                                    "from orthoglide import run\n"])
def test_an_import_back_up_the_pipeline_is_caught(source):
    probe = SOURCES["orthoglide"] / "plan" / "probe.py"
    assert len(upstream_violations(probe, source)) == 1


def test_an_import_from_upstream_passes():
    probe = SOURCES["orthoglide"] / "plan" / "probe.py"
    assert upstream_violations(probe, "from ..model import kinematics\nfrom . import redundancy\n") == []
