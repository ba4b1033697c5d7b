"""The suite's two tiers (docs/development.md#test-tiers): `-m "not e2e"` leaves out the end-to-end tests and still
imports every module of the package.

Read from the sources, nothing imported or run: a test file's not-e2e part is its module-level imports, its tests
without the `e2e` mark, and the fixtures and helper functions those reach by name (conftest.py's included); from
there, modules are followed through all their imports, the lazy ones inside functions included (the package defers
its heavy imports; a reached function may run them). What a test starts as a subprocess does not count: a test
that starts a Python program is e2e by definition (tests/conftest.py fails it without the mark).
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TESTS = REPO / "tests"
PACKAGE = "pointvla_jax"


def module_files() -> dict[str, Path]:
    """Every importable module of the package, the configs and the tests' helpers, by dotted name."""
    files = {}
    for root in (REPO / PACKAGE, REPO / "configs"):
        for path in sorted(root.rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    for path in sorted(TESTS.glob("*.py")):  # tests/ is on sys.path (rootdir conftest): helpers import by bare name
        files.setdefault(path.stem, path)
    return files


MODULES = module_files()


def imported_names(node: ast.AST, module: str, is_package: bool) -> set[str]:
    """Modules an import statement loads: each dotted prefix, and `from M import x` where M.x is a module."""
    if isinstance(node, ast.Import):
        targets = [alias.name for alias in node.names]
        froms = []
    else:
        if node.level:
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module
        targets = [target]
        froms = [f"{target}.{alias.name}" for alias in node.names]
    loaded = set()
    for target in targets:
        parts = target.split(".")
        loaded.update(".".join(parts[: i + 1]) for i in range(len(parts)))
    loaded.update(name for name in froms if name in MODULES)
    return {name for name in loaded if name in MODULES}


def statement_imports(statements: list[ast.stmt], module: str, is_package: bool) -> set[str]:
    """Imports that run when these statements run: into if/try/with/class bodies, not into functions."""
    loaded = set()
    pending = list(statements)
    while pending:
        node = pending.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            loaded |= imported_names(node, module, is_package)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            continue
        else:
            pending.extend(child for child in ast.iter_child_nodes(node)
                           if isinstance(child, ast.stmt | ast.excepthandler))
    return loaded


def body_imports(function: ast.FunctionDef, module: str) -> set[str]:
    """Every import anywhere in a function (its nested functions and decorators included), and every string that
    names a module (importlib.import_module("configs.tiny"), a parametrized module name)."""
    loaded = {name for node in ast.walk(function) if isinstance(node, ast.Import | ast.ImportFrom)
              for name in imported_names(node, module, False)}
    named = {node.value for node in ast.walk(function) if isinstance(node, ast.Constant) and node.value in MODULES}
    return loaded | {".".join(name.split(".")[: i + 1]) for name in named for i in range(name.count(".") + 1)}


@cache
def parsed(name: str) -> ast.Module:
    return ast.parse(MODULES[name].read_text(), str(MODULES[name]))


def is_e2e_mark(node: ast.expr) -> bool:
    """`pytest.mark.e2e`, called or not; in a list or tuple, any of its items."""
    if isinstance(node, ast.List | ast.Tuple):
        return any(is_e2e_mark(item) for item in node.elts)
    if isinstance(node, ast.Call):
        node = node.func
    return isinstance(node, ast.Attribute) and node.attr == "e2e"


def module_is_e2e(tree: ast.Module) -> bool:
    return any(isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "pytestmark" for t in node.targets)
               and is_e2e_mark(node.value) for node in tree.body)


def functions(tree: ast.Module) -> dict[str, ast.FunctionDef]:
    """Top-level functions and methods of test classes, by name."""
    found = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            found[node.name] = node
        elif isinstance(node, ast.ClassDef):
            found.update({item.name: item for item in node.body if isinstance(item, ast.FunctionDef)})
    return found


def reached_functions(tree: ast.Module, extra: dict[str, ast.FunctionDef]) -> list[ast.FunctionDef]:
    """The not-e2e tests of a file and every function (fixture or helper) they reach by an argument or a name."""
    local = functions(tree)
    known = {**extra, **local}
    if module_is_e2e(tree):
        return []
    pending = [f for name, f in local.items() if name.startswith("test")
               and not any(is_e2e_mark(decorator) for decorator in f.decorator_list)]
    reached, seen = [], set()
    while pending:
        function = pending.pop()
        if id(function) in seen:
            continue
        seen.add(id(function))
        reached.append(function)
        names = {arg.arg for arg in function.args.args}
        names |= {node.id for node in ast.walk(function) if isinstance(node, ast.Name)}
        names |= {node.value for node in ast.walk(function)  # request.getfixturevalue("x"), usefixtures("x")
                  if isinstance(node, ast.Constant) and isinstance(node.value, str)}
        pending.extend(known[name] for name in names if name in known and not name.startswith("test"))
    return reached


def not_e2e_reached_modules() -> set[str]:
    conftest_functions = functions(parsed("conftest"))
    roots = statement_imports(parsed("conftest").body, "conftest", False)
    for path in sorted(TESTS.glob("test_*.py")):
        tree = parsed(path.stem)
        reached = reached_functions(tree, conftest_functions)
        if not any(function.name.startswith("test") for function in reached):
            continue
        roots |= statement_imports(tree.body, path.stem, False)
        for function in reached:
            roots |= body_imports(function, path.stem if function.name in functions(tree) else "conftest")
    loaded, pending = set(), list(roots)
    while pending:
        name = pending.pop()
        if name in loaded:
            continue
        loaded.add(name)
        tree = parsed(name)
        is_package = MODULES[name].name == "__init__.py"
        pending.extend(statement_imports(tree.body, name, is_package))
        # and the lazy imports of its functions (the package defers heavy ones: a reached function may run them)
        pending.extend(m for node in ast.walk(tree) if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
                       for m in body_imports(node, name))
    return loaded


def test_not_e2e_tier_imports_every_module_of_the_package():
    library = {name for name in MODULES if name == PACKAGE or name.startswith(PACKAGE + ".")}
    missing = sorted(library - not_e2e_reached_modules())
    assert not missing, (f"no test outside the e2e tier imports {missing}: add a fast test for each "
                         "(docs/development.md#test-tiers)")


def test_the_e2e_marker_is_registered_and_markers_are_strict():
    options = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert any(marker.split(":")[0].strip() == "e2e" for marker in options["markers"])
    addopts = options["addopts"]
    assert "--strict-markers" in (addopts.split() if isinstance(addopts, str) else addopts)


def test_a_test_without_the_mark_may_not_start_a_python_program(tmp_path):
    with pytest.raises(pytest.fail.Exception, match="starts a Python program .*: mark it @pytest.mark.e2e"):
        subprocess.run([sys.executable, "-c", "pass"])
    with pytest.raises(pytest.fail.Exception, match="mark it @pytest.mark.e2e"):
        subprocess.run("exec python3 -c pass", shell=True)
    script = tmp_path / "console-script"  # as pip writes one (pointvla-train)
    script.write_text(f"#!{sys.executable}\nprint('hi')\n")
    script.chmod(0o755)
    with pytest.raises(pytest.fail.Exception, match="mark it @pytest.mark.e2e"):
        subprocess.run([script, "--help"])
    assert subprocess.run(["true"]).returncode == 0  # other programs may run


@pytest.mark.e2e
def test_a_test_with_the_mark_may():
    assert subprocess.run([sys.executable, "-c", "pass"]).returncode == 0


def test_the_reach_follows_marks_fixtures_and_module_imports():
    """The reading itself, on a made-up test file: what only an e2e test or its fixture imports is not reached."""
    source = (
        "import pytest\n"
        "from pointvla_jax.core import errors\n"
        "@pytest.fixture\n"
        "def trained():\n"
        "    from pointvla_jax.cli import train\n"
        "@pytest.fixture\n"
        "def points():\n"
        "    from pointvla_jax.core import points\n"
        "def helper():\n"
        "    from pointvla_jax.core import losses\n"
        "@pytest.mark.e2e\n"
        "def test_run(trained):\n"
        "    from pointvla_jax.sim import env\n"
        "def test_fast(points):\n"
        "    helper()\n")
    tree = ast.parse(source)
    reached = reached_functions(tree, {})
    assert sorted(f.name for f in reached) == ["helper", "points", "test_fast"]
    imports = set().union(*(body_imports(f, "test_x") for f in reached))
    assert imports == {PACKAGE, f"{PACKAGE}.core", f"{PACKAGE}.core.points", f"{PACKAGE}.core.losses"}
    assert f"{PACKAGE}.core.errors" in statement_imports(tree.body, "test_x", False)
    marked = ast.parse("import pytest\npytestmark = [pytest.mark.e2e]\ndef test_a():\n    import pointvla_jax\n")
    assert reached_functions(marked, {}) == []
