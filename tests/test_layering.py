"""The package layering is the data flow: sim -> geometry -> data -> render -> models -> train -> eval -> view.

Every module under src/mgpp is parsed with `ast` (nothing is imported or run). A module of one stage
may import modules of its own or an earlier stage, never of a later one (top-level or inside a
function, under TYPE_CHECKING too). The top-level helpers mgpp/{allocator,cache,cluster,errors,fileio,processes,seeding}.py sit below
every stage; the applications mgpp/{cli,quickstart}.py and mgpp/commands/ sit above them all. And nothing in src/ is a
test or bench fixture: no fixture-like names, and every module is reached from the package's entry
points (pyproject's scripts, the Makefile's `python -m mgpp....`) by imports inside src/mgpp, so a
module that only tests or bench/ import fails here.
"""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = SRC / "mgpp"

# geometry (voxel grid, bounds, action bins: math on sim's types) comes before data, whose samples use it
# view (the 3D viewer) reads everything before it: episodes, checkpoints, and eval's traces and live batches
STAGES = ("sim", "geometry", "data", "render", "models", "train", "eval", "view")
BASE = (
    "mgpp",
    "mgpp.allocator",
    "mgpp.cache",
    "mgpp.cluster",
    "mgpp.errors",
    "mgpp.fileio",
    "mgpp.processes",
    "mgpp.seeding",
)  # below every stage
APPS = ("mgpp.cli", "mgpp.commands", "mgpp.quickstart")  # above every stage (mgpp.commands with its modules)
FIXTURE_NAME = re.compile(r"(^|_)(conftest|fixtures?|scenes|tests?|bench(mark)?s?)(_|$)")


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_app(module: str) -> bool:
    return module in APPS or module.startswith("mgpp.commands.")


def _rank(module: str) -> int:
    if module in BASE:
        return -1
    if _is_app(module):
        return len(STAGES)
    stage = module.split(".")[1]
    assert stage in STAGES, f"{module}: in no stage; add it to STAGES, BASE or APPS in {__file__}"
    return STAGES.index(stage)


def _resolve(name: str) -> str | None:
    """The mgpp module an import of ``name`` loads last (``mgpp.a.b.func`` -> ``mgpp.a.b``)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    """mgpp modules ``module`` imports anywhere in its body, plus those it loads by computed name:
    ``importlib.import_module(f"pkg.{x}")`` counts as importing every ``pkg.<name>`` whose name is
    spelled in the module's string constants (the task registry's ``"lift_tray:LiftTray"``)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    prefixes: list[str] = []
    strings: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                base = ".".join(up[: len(up) - node.level + 1] + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import submodule`
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.JoinedStr)
            and node.args[0].values
            and isinstance(node.args[0].values[0], ast.Constant)
        ):
            prefixes.append(node.args[0].values[0].value)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            strings.add(node.value.split(":")[0])
    names.update(p + s for p in prefixes for s in strings)
    return {m for n in names if n.startswith("mgpp") and (m := _resolve(n)) and m != module}


IMPORTS = {m: _imports(m) for m in MODULES}


def _entry_points() -> set[str]:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"].get("scripts", {})
    found = {target.split(":")[0] for target in scripts.values()}
    found |= set(re.findall(r"-m (mgpp[\w.]*)", (ROOT / "Makefile").read_text()))
    return found


def test_stages_cover_the_package() -> None:
    for module in MODULES:
        _rank(module)
    assert {
        m.split(".")[1] for m in MODULES if m.count(".") >= 1 and m not in BASE and not _is_app(m)
    } == set(STAGES)


def test_no_module_imports_a_later_stage() -> None:
    bad = [
        f"{module} ({STAGES[_rank(module)] if 0 <= _rank(module) < len(STAGES) else 'base'}) imports "
        f"{target} ({STAGES[_rank(target)] if _rank(target) < len(STAGES) else 'app'})"
        for module, targets in IMPORTS.items()
        for target in sorted(targets)
        if _rank(target) > _rank(module)
    ]
    assert not bad, "imports against the data flow " + " -> ".join(STAGES) + ":\n" + "\n".join(bad)


def test_no_fixture_named_modules() -> None:
    bad = [m for m in MODULES if any(FIXTURE_NAME.search(part) for part in m.split("."))]
    assert not bad, f"test/bench fixtures shipped in src/: {bad}"


def test_every_module_is_reached_from_an_entry_point() -> None:
    entries = _entry_points()
    assert entries and all(e in MODULES for e in entries), entries
    reached, todo = set(), list(entries)
    while todo:
        m = todo.pop()
        if m in reached:
            continue
        reached.add(m)
        todo.extend(IMPORTS[m])
        todo.extend(m.rsplit(".", k)[0] for k in range(1, m.count(".") + 1))  # its packages run first
    orphans = sorted(set(MODULES) - reached)
    assert not orphans, (
        f"modules no entry point ({sorted(entries)}) reaches through src/mgpp: {orphans}; "
        "a module only tests or bench/ use belongs in tests/ or bench/"
    )
