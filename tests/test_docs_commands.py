"""The documentation against the code: relative links resolve, and every command shown is one the project
has, with flags and config keys that exist. Nothing is run; docs/development.md says what is checked:

  * links of README.md and docs/*.md: the file exists, and a `#anchor` is a heading of it (GitHub's slugs);
  * commands of their `bash` blocks and inline code, and of the configs' docstrings. `--config FILE[:ARG]`
    is loaded by ml_collections' own flag parser with every `--config.KEY=VALUE` (an unknown key, or a
    value its field cannot take, fails; a placeholder value such as N or DIR needs only the key); a main's
    `--flags` must be its parser's (argparse parsers are captured by calling the main up to `parse_args`,
    absl flags read from its `DEFINE_*` calls, bench/ and experiments/ scripts read from their source);
    pytest paths and pip extras exist. Any other kind of command is an error, so none passes unchecked;
  * the names `python` blocks import from `pointvla_jax` exist (read from the source, nothing imported).
Paths given as arguments (DIR, EXPORT, /tmp/...) are not checked.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import re
import shlex
import sys
import tomllib
import unicodedata
from functools import cache
from pathlib import Path
from unittest import mock

import pytest

pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")  # ml_collections' loader
REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
CONFIG_FILES = sorted(p for p in (REPO / "configs").glob("*.py") if p.name != "__init__.py")
BASE_CONFIG = "configs/pointvla.py"  # every config has its keys (the reference config checks that)
# Words that stand for a value in a command: N, DIR, EXPORT_DIR, {workdir}, $export, ...
PLACEHOLDER = re.compile(r"^([A-Z][A-Z0-9_]*|\{\w+\}|\$\w+|\.\.\.|\(\.\.\.\))$")
SHELL_TOOLS = {"curl", ".", "source", "cd"}  # commands of the shell or the system the docs may show
SHELL_KEYWORDS = {"for", "done", "do", "then", "fi"}
PYTHON_COMMAND = r"(train|eval)\.py|bench/|experiments/|-m (pointvla_jax|pytest)"  # inline code that is a command


def read_doc(path: Path) -> tuple[list[tuple[str, str, int]], str]:
    """A page's fenced blocks as (language, text, first line), and its text outside them."""
    blocks, prose, current, lang, start = [], [], None, "", 0
    for number, line in enumerate(path.read_text().split("\n"), 1):
        if line.strip().startswith("```"):
            if current is None:
                current, lang, start = [], line.strip()[3:].strip(), number + 1
            else:
                blocks.append((lang, "\n".join(current), start))
                current = None
            continue
        (prose if current is None else current).append(line)
    assert current is None, f"{path}: a fenced block is not closed"
    return blocks, "\n".join(prose)


def github_slug(heading: str) -> str:
    text = heading.strip().lower()
    text = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    slugs, counts = set(), {}
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*$", read_doc(path)[1], re.M):
        slug = github_slug(heading)
        counts[slug] = counts.get(slug, 0) + 1
        slugs.add(slug if counts[slug] == 1 else f"{slug}-{counts[slug] - 1}")  # GitHub numbers repeats
    return slugs


def link_problems(path: Path, directory: Path | None = None) -> list[str]:
    """Relative links of one page (resolved from `directory`, default the page's) whose file or #anchor does
    not exist."""
    prose = re.sub(r"`[^`]*`", "", read_doc(path)[1])
    problems = []
    for target in re.findall(r"\[[^\]]*\]\(([^)\s]+)\)", prose):
        if re.match(r"^[a-z]+:", target):  # http(s):, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        resolved = ((directory or path.parent) / file_part).resolve() if file_part else path
        if not resolved.exists():
            problems.append(f"{target}: no file {resolved.relative_to(REPO) if REPO in resolved.parents else resolved}")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            problems.append(f"{target}: no heading #{anchor} in {resolved.relative_to(REPO)}")
    return problems


def split_commands(text: str) -> list[list[str]]:
    """A bash block → its simple commands as token lists: continuation lines joined, comments dropped, split
    at `;`, `&`, `&&`, `||` and `|`."""
    commands = [[]]
    for line in re.sub(r"\\\n", " ", text).split("\n"):
        for token in shlex.split(line, comments=True):
            if token.endswith(";") and len(token) > 1:
                commands[-1].append(token[:-1])
            if token in (";", "&", "&&", "||", "|") or token.endswith(";"):
                commands.append([])
            else:
                commands[-1].append(token)
        commands.append([])
    return [c for c in commands if c]


def strip_brackets(token: str) -> str:
    """`[--flag` → `--flag`, `VALUE]` → `VALUE` (the docs' optional-argument notation)."""
    return token.strip("[]")


def strip_env(tokens: list[str]) -> list[str]:
    """Drops the `VAR=value` prefixes of a command."""
    while tokens and re.match(r"^[A-Za-z_][A-Za-z0-9_]*=", tokens[0]):
        tokens = tokens[1:]
    return tokens


@cache
def project_scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


@cache
def project_extras() -> set[str]:
    return set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"])


def module_file(module: str) -> Path | None:
    """The source of a module of this repository (a package's __init__.py), or None."""
    base = REPO.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


@cache
def parse_source(path: Path) -> ast.Module:
    return ast.parse(path.read_text())


def main_entry(module: str) -> tuple[str, str]:
    """What `python -m MODULE` runs: (module, function) from its `if __name__ == "__main__":` block."""
    path = module_file(module)
    if path is not None and path.name == "__init__.py":
        module, path = f"{module}.__main__", module_file(f"{module}.__main__")
    if path is None:
        raise LookupError(f"no module {module}")
    tree = parse_source(path)
    imported = {alias.asname or alias.name: (node.module, alias.name)
                for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) for alias in node.names}
    for node in tree.body:
        if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test):
            for call in ast.walk(node):
                if isinstance(call, ast.Call) and isinstance(call.func, ast.Name):
                    name = call.func.id
                    return imported.get(name, (module, name))
    raise LookupError(f"{module} has no `if __name__ == \"__main__\":` block")


@dataclasses.dataclass
class Flags:
    options: set[str]  # every --flag (and -f) the parser takes
    subcommands: dict[str, Flags] | None = None  # argparse subparsers
    config_flags: tuple[str, ...] = ()  # absl config-file flags (their --NAME.KEY overrides are config keys)


def absl_flags(path: Path) -> Flags:
    """The flags an absl main defines, from its module's DEFINE_* calls."""
    names, config = {"help", "helpfull"}, []
    for node in ast.walk(parse_source(path)):
        if isinstance(node, ast.Call):
            func = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if func.startswith("DEFINE_") and node.args and isinstance(node.args[0], ast.Constant):
                name = node.args[0].value
                names.add(name)
                if func in ("DEFINE_bool", "DEFINE_boolean"):
                    names.add(f"no{name}")
                if func == "DEFINE_config_file":
                    config.append(name)
    return Flags({f"--{n}" for n in names}, config_flags=tuple(config))


def argparse_flags(parser: argparse.ArgumentParser) -> Flags:
    options, subcommands = set(), None
    for action in parser._actions:
        options.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            subcommands = {name: argparse_flags(sub) for name, sub in action.choices.items()}
    return Flags(options, subcommands)


class _Captured(Exception):
    """Raised by the patched parse_args, with the parser that was about to parse."""


def captured_parser(module: str, function: str) -> argparse.ArgumentParser:
    """Calls the main up to its parse_args and returns the parser it built (nothing after it runs)."""

    def capture(parser, *args, **kwargs):
        raise _Captured(parser)

    main = getattr(importlib.import_module(module), function)
    with mock.patch.object(argparse.ArgumentParser, "parse_args", capture), \
            mock.patch.object(argparse.ArgumentParser, "parse_known_args", capture), \
            mock.patch.object(sys, "argv", [module]):
        try:
            main([]) if inspect.signature(main).parameters else main()
        except _Captured as captured:
            return captured.args[0]
    raise LookupError(f"{module}.{function} returned without building an argparse parser")


def script_flags(path: Path) -> Flags:
    """A script's flags from its source (its imports are not loaded: torch, transformers, ...)."""
    if "DEFINE_" in path.read_text():
        return absl_flags(path)
    options, subcommands = set(), {}
    for node in ast.walk(parse_source(path)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            strings = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            if node.func.attr == "add_argument":
                options.update(s for s in strings if s.startswith("-"))
            elif node.func.attr == "add_parser" and strings:
                subcommands[strings[0]] = Flags(set())
    return Flags(options | {"-h", "--help"}, subcommands or None)


@cache
def entry_flags(entry: str) -> Flags | dict:
    """The flags of a main `module:function`; a dispatcher of subcommands (a COMMANDS table) gives the table."""
    module, function = entry.split(":")
    path = module_file(module)
    if path is None:
        raise LookupError(f"no module {module}")
    source = path.read_text()
    if "app.run(" in source:
        return absl_flags(path)
    commands = getattr(importlib.import_module(module), "COMMANDS", None)
    if isinstance(commands, dict) and "add_argument" not in source:
        return commands
    return argparse_flags(captured_parser(module, function))


class Checker:
    """Checks commands and records what each check verified, so that a test can tell it did something."""

    def __init__(self):
        self.problems: list[str] = []
        self.checked: list[str] = []

    def fail(self, where: str, message: str) -> None:
        self.problems.append(f"{where}: {message}")

    def command(self, tokens: list[str], where: str) -> None:
        tokens = strip_env(tokens)
        if not tokens:
            return
        head, args = tokens[0], tokens[1:]
        if head in SHELL_KEYWORDS:
            if head == "do" and args:
                self.command(args, where)
            return
        if head in SHELL_TOOLS:
            return
        if head in ("pip", "pip3"):
            return self.pip(args, where)
        if head.startswith("pointvla-"):
            entry = project_scripts().get(head)
            if entry is None:
                return self.fail(where, f"{head}: not a command of [project.scripts] ({sorted(project_scripts())})")
            return self.main(entry, args, head, where)
        if head in ("python", "python3"):
            return self.python(args, where)
        if head in ("train.py", "eval.py"):  # the prose's short form of `python train.py`
            return self.python(tokens, where)
        if (REPO / head).is_file() and head.startswith("."):  # .ci/run
            self.checked.append(head)
            return
        self.fail(where, f"unknown command {head!r} (teach tests/test_docs_commands.py to check it)")

    def pip(self, args: list[str], where: str) -> None:
        for match in filter(None, (re.match(r"^\.\[([\w,-]+)\]$", arg) for arg in args)):
            unknown = set(match.group(1).split(",")) - project_extras()
            if unknown:
                self.fail(where, f"pip install: no extras {sorted(unknown)} in pyproject.toml")
            self.checked.append(f"pip {match.group(0)}")

    def python(self, args: list[str], where: str) -> None:
        if not args:
            return self.fail(where, "python without arguments")
        if args[0] == "-m":
            module, rest = args[1], args[2:]
            if module == "pytest":
                return self.pytest(rest, where)
            if module in ("ruff", "venv", "pip"):
                return
            if not module.startswith("pointvla_jax"):
                return self.fail(where, f"python -m {module}: not a module of this project")
            try:
                entry = ":".join(main_entry(module))
            except LookupError as error:
                return self.fail(where, f"python -m {module}: {error}")
            return self.main(entry, rest, f"python -m {module}", where)
        script, rest = args[0], args[1:]
        if script in ("train.py", "eval.py"):
            return self.main(f"pointvla_jax.cli.{script[:-3]}:run", rest, f"python {script}", where)
        path = REPO / script
        if not path.is_file():
            return self.fail(where, f"python {script}: no such script")
        self.check_flags(script_flags(path), rest, f"python {script}", where)

    def pytest(self, args: list[str], where: str) -> None:
        for before, arg in zip(["", *args], args):
            if not arg.startswith("-") and before not in ("-m", "-k", "-n"):  # a path (-m / -k / -n take a value)
                if not (REPO / arg.split("::")[0]).exists():
                    self.fail(where, f"pytest: no path {arg}")
                self.checked.append(f"pytest {arg}")

    def main(self, entry: str, args: list[str], name: str, where: str) -> None:
        try:
            flags = entry_flags(entry)
        except (LookupError, ImportError) as error:
            return self.fail(where, f"{name}: {error}")
        if isinstance(flags, dict):  # a dispatcher: the first argument names the module whose main runs
            command = strip_brackets(args[0]) if args else ""
            if PLACEHOLDER.match(command):  # `pointvla-data COMMAND --help`
                return
            if command not in flags:
                return self.fail(where, f"{name}: no subcommand {command!r}; it has {sorted(flags)}")
            return self.main(f"{flags[command]}:main", args[1:], f"{name} {command}", where)
        self.check_flags(flags, args, name, where)

    def check_flags(self, flags: Flags, args: list[str], name: str, where: str) -> None:
        if flags.subcommands is not None:
            positional = [strip_brackets(a) for a in args if not a.startswith(("-", "["))]
            if not positional or positional[0] not in flags.subcommands:
                return self.fail(where, f"{name}: expected a subcommand of {sorted(flags.subcommands)}")
            args = list(args)
            args.remove(positional[0])
            flags = Flags(flags.options | flags.subcommands[positional[0]].options, None, flags.config_flags)
            name = f"{name} {positional[0]}"
        config_file, overrides, index = None, [], 0
        while index < len(args):
            token = strip_brackets(args[index])
            index += 1
            if token == "--":  # bench/startup.py -- COMMAND: the rest is a command of its own
                self.command(args[index:], where)
                break
            if not token.startswith("-") or re.match(r"^-\d", token) or token in ("-", "..."):
                continue
            flag, has_value, value = token.partition("=")
            config_flag = next((c for c in flags.config_flags if flag.startswith(f"--{c}.")), None)
            if config_flag:
                overrides.append(token[len("--") + len(config_flag) + 1:])
                continue
            if flag not in flags.options:
                self.fail(where, f"{name}: no flag {flag} (it has {sorted(flags.options)})")
                continue
            self.checked.append(f"{name} {flag}")
            if flag[2:] in flags.config_flags:
                config_file = value if has_value else strip_brackets(args[index]) if index < len(args) else None
        if config_file is not None or overrides:
            self.config(config_file, overrides, name, where)

    def keys(self, config, keys: list[str], where: str) -> list[str]:
        """The keys (dotted) that `config` has; each other one is a problem. Placeholder keys are skipped."""
        found = []
        for key in keys:
            if any(PLACEHOLDER.match(part) for part in key.split(".")):  # --config.KEY=VALUE
                continue
            problem = key_problem(config, key)
            if problem:
                self.fail(where, f"--config.{key}: {problem}")
            else:
                self.checked.append(f"config key {key}")
                found.append(key)
        return found

    def config(self, config_file: str | None, overrides: list[str], name: str, where: str) -> None:
        """Loads `config_file` (FILE[:ARG]) and applies the overrides (KEY=VALUE) as train.py would."""
        file_part, _, arg = (config_file or BASE_CONFIG).partition(":")
        if not (REPO / file_part).is_file():
            if re.match(r"^(configs/)?[A-Z][A-Z0-9_]*(\.py)?$", file_part):  # configs/X.py, FILE: any config
                file_part, arg = BASE_CONFIG, ""
            else:
                return self.fail(where, f"{name}: no config file {file_part}")
        base, error = load_config(file_part, arg, ())
        if error and arg:  # configs/sim_2d.py:OPTIONS: a placeholder option
            kept = ",".join(item for item in arg.split(",") if not PLACEHOLDER.match(item))
            if kept != arg:
                base, error = load_config(file_part, kept, ())
                arg = kept
        if error:
            return self.fail(where, f"{name}: --config {file_part}:{arg}: {error}")
        self.checked.append(f"config {file_part}:{arg}")
        concrete, present = [], set(self.keys(base, [o.partition("=")[0] for o in overrides], f"{where}: {name}"))
        for override in overrides:
            key, has_value, value = override.partition("=")
            if key not in present or not has_value:
                continue
            for alternative in value.split("|") if "|" in value and not value.startswith(("(", "{", "[")) else [value]:
                _, error = load_config(file_part, arg, (f"{key}={alternative}",))
                if error and not PLACEHOLDER.match(alternative):
                    self.fail(where, f"{name}: --config.{key}={alternative}: {error}")
                elif not error:
                    concrete.append(f"{key}={alternative}")
        if concrete:  # all together, as one command line gives them
            firsts = list({c.partition("=")[0]: c for c in reversed(concrete)}.values())
            _, error = load_config(file_part, arg, tuple(firsts))
            if error:
                self.fail(where, f"{name}: the overrides together: {error}")

    def doc(self, path: Path) -> None:
        (blocks, prose), name = read_doc(path), path.name if REPO not in path.parents else path.relative_to(REPO)
        for lang, text, line in blocks:
            if lang == "bash":
                for tokens in split_commands(text):
                    self.command(tokens, f"{name}:{line}")
            elif lang != "python" and re.match(r"^\s*(python3? |pointvla-|pip )", text):
                self.fail(f"{name}:{line}", f"a block of commands labelled {lang!r}: label it bash, so it is checked")
        for span in re.findall(r"`([^`]+)`", prose):
            self.inline(span.replace("\n", " "), f"{name} `{span[:60]}`")

    def inline(self, span: str, where: str) -> None:
        """Inline code: a command (python train.py ..., pointvla-* ..., make_demos ...), a command's name, or
        bare --config.KEY overrides (checked against the base config's keys)."""
        try:
            tokens = shlex.split(span)
        except ValueError:
            return
        rest = strip_env(tokens)
        if not rest:
            return
        head, second = rest[0], " ".join(rest[1:3])
        if head in ("python", "python3") and len(rest) == 3 and rest[1] == "-m":  # a module named, no arguments
            if not rest[2].endswith(("…", "...")) and not PLACEHOLDER.match(rest[2]) and module_file(rest[2]) is None:
                self.fail(where, f"python -m {rest[2]}: no module {rest[2]}")
        elif (head in ("python", "python3") and re.match(PYTHON_COMMAND, second)) or (
                head in ("train.py", "eval.py") and second):
            self.command(tokens, where)
        elif re.match(r"^pointvla-[a-z-]+$", head):
            if second:
                self.command(tokens, where)
            elif head not in project_scripts():  # the name alone
                self.fail(where, f"{head}: not a command of [project.scripts]")
        elif head == "make_demos" and second:
            self.command(["python", "-m", "pointvla_jax.sim.make_demos", *rest[1:]], where)
        else:  # bare overrides, e.g. `--config.processor.max_length=1024 --config.processor.length_buckets=...`
            flags = [strip_brackets(t) for t in tokens if t.startswith(("-", "[-"))]
            if flags and all(f.startswith("--config.") for f in flags):
                keys = [f[len("--config."):].partition("=")[0] for f in flags]
                self.keys(load_config(BASE_CONFIG, "", ())[0], keys, where)

    def config_docstring(self, path: Path) -> None:
        """The commands of a config's docstring, and every --config.KEY it names, against the file itself."""
        docstring = ast.get_docstring(parse_source(path)) or ""
        relative = path.relative_to(REPO).as_posix()
        for number, line in enumerate(docstring.split("\n"), 1):
            if re.match(r"^\s*(python|pointvla-)", line):
                for tokens in split_commands(line.strip()):
                    self.command(tokens, f"{relative} docstring line {number}")
        base, error = load_config(relative, "", ())
        if error:
            return self.fail(relative, error)
        self.keys(base, [k.rstrip(".") for k in re.findall(r"--config\.([\w.]+)", docstring)], f"{relative} docstring")


@cache
def load_config(config_file: str, arg: str, overrides: tuple[str, ...]):
    """(config, None) or (None, the error) of `--config FILE[:ARG] --config.KEY=VALUE ...`, parsed by
    ml_collections' config flag as train.py's flags parse it."""
    from absl import flags
    from ml_collections import config_flags

    spec = f"{REPO / config_file}:{arg}" if arg else str(REPO / config_file)
    argv = ["check", f"--config={spec}", *(f"--config.{o}" for o in overrides)]
    values = flags.FlagValues()
    config_flags.DEFINE_config_file("config", None, "", flag_values=values, lock_config=True, sys_argv=argv)
    try:
        values(argv)
        config = values.config
        config.get("workdir")  # a file that failed to load raises here
        return config, None
    except Exception as error:  # noqa: BLE001 - any failure is the docs' problem, reported by name
        return None, f"{type(error).__name__}: {str(error).strip().splitlines()[-1]}"


def key_problem(config, key: str) -> str | None:
    """None when `key` (dotted) is a key of `config`, else what is wrong."""
    node = config
    for depth, part in enumerate(key.split(".")):
        keys = list(node.keys()) if hasattr(node, "keys") else []
        if part not in keys:
            where = ".".join(key.split(".")[:depth]) or "the config"
            return f"{where} has no key {part!r} (it has {sorted(keys)})"
        node = node[part]
    return None


def import_problems(path: Path) -> tuple[list[str], int]:
    """Names imported from pointvla_jax in the page's python blocks that the module does not define."""
    problems, count = [], 0
    for lang, text, line in read_doc(path)[0]:
        if lang != "python":
            continue
        imports = re.findall(r"^\s*from (pointvla_jax[\w.]*) import \(([\w\s,]+)\)", text, re.M)
        imports += re.findall(r"^\s*from (pointvla_jax[\w.]*) import ([\w ,]+)$", text, re.M)
        for module, names in imports:
            source = module_file(module)
            if source is None:
                problems.append(f"{path.name}:{line}: no module {module}")
                continue
            defined = top_level_names(source)
            for name in (n.strip() for n in names.replace("\n", " ").split(",")):
                if not name:
                    continue
                count += 1
                if name not in defined and module_file(f"{module}.{name}") is None:
                    problems.append(f"{path.name}:{line}: {module} has no {name}")
    return problems, count


def top_level_names(path: Path) -> set[str]:
    names = set()
    for node in parse_source(path).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, ast.Assign):
            names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: p.name)
def test_relative_links_resolve(path):
    assert not link_problems(path), "\n".join(link_problems(path))


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: p.name)
def test_every_command_of_the_page_exists_with_its_flags_and_config_keys(path):
    checker = Checker()
    checker.doc(path)
    assert not checker.problems, "\n".join(checker.problems)
    has_commands = any(lang == "bash" for lang, _, _ in read_doc(path)[0])
    assert checker.checked or not has_commands, f"{path.name}: bash blocks, but nothing was checked"


@pytest.mark.parametrize("path", CONFIG_FILES, ids=lambda p: p.name)
def test_config_docstring_commands_and_keys(path):
    checker = Checker()
    checker.config_docstring(path)
    assert not checker.problems, "\n".join(checker.problems)
    assert any(c.startswith("config ") for c in checker.checked), f"{path.name}: no command or key checked"


@pytest.mark.parametrize("path", DOC_FILES, ids=lambda p: p.name)
def test_python_blocks_import_names_that_exist(path):
    problems, _ = import_problems(path)
    assert not problems, "\n".join(problems)


def test_the_docs_check_many_commands_of_every_kind():
    """Not vacuous: the pages hold commands of each kind, and each kind was verified."""
    checker = Checker()
    for path in DOC_FILES:
        checker.doc(path)
    checked = " ".join(checker.checked)
    for kind in ("python train.py --config", "python eval.py --config", "config key model.",
                 "python -m pointvla_jax.serve --checkpoint", "python -m pointvla_jax.convert scaledp --out",
                 "python -m pointvla_jax.cli.skip_blocks --metric", "python bench/", "pointvla-data convert-hdf5",
                 "pytest tests", "pip .[test]"):
        assert kind in checked, f"no command of the kind {kind!r} was checked"
    assert len(checker.checked) > 300
    assert sum(import_problems(p)[1] for p in DOC_FILES) > 30


# The checker itself: each mistake a page could make is caught.


@pytest.mark.parametrize("command, expected", [
    ("python train.py --config configs/tiny.py --config.num_stepz=3", "no key 'num_stepz'"),
    ("python train.py --config configs/tiny.py --config.model.expert.inject_blockz=(1,)", "no key 'inject_blockz'"),
    ("python train.py --config configs/tiny.py --config.num_steps=many", "num_steps=many"),
    ("pointvla-eval --config configs/tiny.py --config.eval.sim.max_stepz=50", "no key 'max_stepz'"),
    ("python train.py --config configs/tiny.py --confg.num_steps=3", "no flag --confg.num_steps"),
    ("python train.py --config configs/tinyy.py", "no config file configs/tinyy.py"),
    ("python train.py --config configs/sim_2d.py:three_camera", "unknown options"),
    ("python -m pointvla_jax.serve --checkpoint EXPORT --prot 8000", "no flag --prot"),
    ("pointvla-serve --checkpoint EXPORT --port 8000 --default-prompt hi", "no flag --default-prompt"),
    ("python -m pointvla_jax.convert scaledp --checkpoint DIR --out OUT --inject_blocks 1", "no flag --inject_blocks"),
    ("python -m pointvla_jax.convert scaledpp --checkpoint DIR --out OUT", "expected a subcommand"),
    ("python -m pointvla_jax.cli.skip_blocks --config configs/sim_2d.py --metrc sim", "no flag --metrc"),
    ("python -m pointvla_jax.cli.skip_blocks --config configs/sim_2d.py --config.eval.sim.taskz=x", "no key"),
    ("pointvla-data convert-hdf5 --inptu DIR --output DIR", "no flag --inptu"),
    ("pointvla-data convert-hfd5 --input DIR --output DIR", "no subcommand 'convert-hfd5'"),
    ("pointvla-trian --config configs/tiny.py", "not a command of [project.scripts]"),
    ("python -m pointvla_jax.sim.make_demo --output DIR", "no module pointvla_jax.sim.make_demo"),
    ("python bench/expert.py --size ScaleDP_L", "no flag --size"),
    ("python bench/exprt.py", "no such script"),
    ("python bench/startup.py --repeats 3 -- python train.py --config configs/tiny.py --config.num_stepz=1",
     "no key 'num_stepz'"),
    ("python -m pytest tests/test_no_such_file.py", "no path"),
    ('pip install -e ".[tset]"', "no extras"),
    ("make -j2", "unknown command 'make'"),
])
def test_the_checker_catches_a_wrong_command(command, expected):
    checker = Checker()
    for tokens in split_commands(command):
        checker.command(tokens, "test")
    assert any(expected in problem for problem in checker.problems), checker.problems


def test_the_checker_passes_a_right_command_and_records_what_it_checked():
    checker = Checker()
    command = ("XLA_FLAGS=--xla_force_host_platform_device_count=8 python train.py --config configs/sim_pointvla.py:"
               "/tmp/x,control --config.num_steps=N --config.model.expert.inject_blocks=\"(1,)\" "
               "--config.eval.mode=sim|offline [--config.KEY=VALUE ...]")
    for tokens in split_commands(command):
        checker.command(tokens, "test")
    assert not checker.problems
    assert {"config key num_steps", "config key model.expert.inject_blocks", "config key eval.mode"} <= set(
        checker.checked)


def test_the_link_check_catches_a_missing_file_and_anchor(tmp_path):
    page = tmp_path / "probe.md"  # links resolved as if the page were in docs/
    page.write_text("# Probe\n\n[a](models.md#no-such-heading) [b](no_such_page.md) [c](#probe) [d](models.md)\n")
    problems = link_problems(page, REPO / "docs")
    assert len(problems) == 2 and "no heading #no-such-heading" in problems[0] and "no file" in problems[1]


def test_the_import_check_catches_a_misspelt_name(tmp_path):
    page = tmp_path / "probe.md"
    page.write_text("```python\nfrom pointvla_jax.policy import Policy, Polcy\n"
                    "from pointvla_jax.nothing import x\n```\n")
    problems, count = import_problems(page)
    assert count == 2 and len(problems) == 2
    assert "has no Polcy" in problems[0] and "no module pointvla_jax.nothing" in problems[1]


def test_a_command_block_must_be_labelled_bash(tmp_path):
    page = tmp_path / "probe.md"
    page.write_text("```sh\npython train.py --config configs/tiny.py\n```\n")
    checker = Checker()
    checker.doc(page)
    assert any("label it bash" in problem for problem in checker.problems), checker.problems
