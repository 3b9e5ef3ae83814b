"""The README's commands and snippets run as written: the Quickstart is what CI runs, every command-line
example parses with its parser, and every Python snippet imports names that exist."""

import ast
import importlib
import pathlib
import re
import shlex
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def fenced_blocks(language: str) -> list[str]:
    """The README's fenced code blocks of ``language``."""
    return re.findall(rf"```{language}\n(.*?)```", README, flags=re.S)


def shell_commands() -> list[str]:
    """Every command of the README's bash blocks, comments stripped and continuation lines joined."""
    commands = []
    for block in fenced_blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                commands.append(line)
    return commands


def test_ci_runs_the_readme_quickstart_and_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    ci_lines = [line.strip() for line in ci.splitlines()]
    test_command = next(line for line in reversed(ci_lines) if "pytest" in line)
    quickstart = README.split("## Quickstart")[1].split("\n## ")[0]
    commands = [line for line in quickstart.splitlines() if line.startswith("bash scripts/setup.sh")]
    assert len(commands) == 2, "the Quickstart is exactly two commands"
    assert "sudo" not in " ".join(commands), "the commands run as root without sudo"
    assert commands[1].endswith(test_command)
    assert commands[1].startswith("bash scripts/setup.sh test ") and "bash scripts/setup.sh test" in ci
    assert "examples/train_metaworld.py" in commands[0]
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    for package in ("libegl1", "libegl-mesa0", "libgl1", "libgl1-mesa-dri"):
        assert package in setup
    assert 'SUDO="sudo"' in setup and '"$(id -u)" -ne 0' in setup  # sudo only when not root


def test_readme_command_line_examples_parse():
    from sb3_mwm.cli import build_parser

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import metaworld50

    parsed = 0
    for command in shell_commands():
        words = shlex.split(command)
        if words[:1] == ["sb3-mwm"] or words[:3] == ["python", "-m", "sb3_mwm"]:
            build_parser().parse_args(words[1:] if words[0] == "sb3-mwm" else words[3:])
            parsed += 1
        elif words[:2] == ["python", "benchmarks/metaworld50.py"]:
            metaworld50.parse_args(words[2:])
            parsed += 1
    assert parsed >= 8


def _imported_names(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                yield node.module, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None


@pytest.mark.parametrize("index", range(len(fenced_blocks("python"))))
def test_readme_python_snippets_import_what_exists(index):
    tree = ast.parse(fenced_blocks("python")[index])  # a syntax error fails here
    for module, name in _imported_names(tree):
        imported = importlib.import_module(module)
        if name is not None:
            assert hasattr(imported, name), f"README imports {name} from {module}, which has no such name"
