"""The user docs (README and docs/) as written: the Quickstart is what CI runs, every command-line example
parses with its parser, the README's Python snippets run, every relative link resolves, and no path of
one machine appears."""

import ast
import importlib
import pathlib
import re
import shlex
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "README.md"]
"""The pages a user reads."""


def fenced_blocks(language: str, text: str = README) -> list[str]:
    """The fenced code blocks of ``language`` in ``text`` (the README by default)."""
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.S)


def shell_commands() -> list[str]:
    """Every command of the user docs' bash blocks, comments stripped and continuation lines joined."""
    commands = []
    blocks = [block for page in DOCS for block in fenced_blocks("bash", page.read_text())]
    for block in blocks:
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


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def test_docs_links_resolve_and_name_no_machine_path():
    checked = 0
    for page in DOCS:
        text = page.read_text()
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", prose):
            if re.match(r"[a-z]+://|mailto:", target):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            assert file.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"
            if anchor and file.suffix == ".md":
                headings = [_slug(h) for h in re.findall(r"^#+ (.*)$", file.read_text(), flags=re.M)]
                assert anchor in headings, f"{page.relative_to(ROOT)} links to {target}: no such heading"
            checked += 1
        machine_paths = re.findall(r"(?<![\w.~])/(?:work|home|root|tmp|mnt|opt)/\S*", text)
        assert not machine_paths, f"{page.relative_to(ROOT)} names paths of one machine: {machine_paths}"
    assert checked >= 20
    assert len(README.splitlines()) <= 250, "the README stays short: details go to docs/"


def test_the_papers_gpu_command_trains_at_the_tasks_budget():
    """Every documented run of the example at the paper's preset trains its task's budget (1 policy step =
    2 env steps)."""
    from sb3_mwm.envs import METAWORLD_BUDGETS

    sys.path.insert(0, str(ROOT / "examples"))
    import train_metaworld

    found = 0
    for page in DOCS:
        for command in re.findall(r"python examples/train_metaworld\.py[^`\n]*", page.read_text()):
            words = shlex.split(command)[2:]
            if "--preset" not in words or words[words.index("--preset") + 1] != "metaworld":
                continue
            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(sys, "argv", ["train_metaworld.py", *words])
                args = train_metaworld.parse_args()
            assert args.steps == METAWORLD_BUDGETS[args.task] // 2, f"{command}: not {args.task}'s budget"
            found += 1
    assert found >= 1


def test_readme_python_snippets_run(tmp_path, monkeypatch):
    """Each README snippet runs as written, on short episodes, with the tiny preset's sizes and learning cut
    to a few random steps: built, trained, saved, loaded, evaluated and stepped recurrently."""
    import gymnasium

    from sb3_mwm.common.algorithm import DreamerAlgorithm

    make, learn, init = gymnasium.make, DreamerAlgorithm.learn, DreamerAlgorithm.__init__

    def short_episodes(env_id, *args, **kwargs):
        if str(env_id).startswith("MetaWorld"):
            kwargs = {"episode_length": 20, "fast_render": True, **kwargs}
        return make(env_id, *args, **kwargs)

    def few_steps(self, total_timesteps, *args, **kwargs):
        return learn(self, min(total_timesteps, 30), *args, **kwargs)

    def tiny(self, *args, **kwargs):
        init(self, *args, **{"preset": "tiny", **kwargs})

    monkeypatch.setattr(DreamerAlgorithm, "__init__", tiny)
    monkeypatch.setattr(gymnasium, "make", short_episodes)
    monkeypatch.setattr(DreamerAlgorithm, "learn", few_steps)
    monkeypatch.chdir(tmp_path)
    snippets = fenced_blocks("python")
    assert len(snippets) >= 2
    for snippet in snippets:
        namespace = {}
        exec(compile(snippet, "README.md", "exec"), namespace)
    assert (tmp_path / "mwm_push.zip").exists() and (tmp_path / "mwm_drawer_close.zip").exists()
    assert namespace["action"].shape == (4,) and namespace["state"] is not None
