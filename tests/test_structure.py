"""The package's layout: one job a module, no import circles, provenance that sees untracked code."""

import ast
import pathlib
import subprocess

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "sb3_mwm"


def imported_modules(path: pathlib.Path) -> set[str]:
    """Every module ``path`` imports, at its top or inside functions."""
    modules = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            modules.add(node.module)
        elif isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
    return modules


def test_library_modules_do_not_import_the_command_line_or_rl_zoo3():
    hub = imported_modules(PACKAGE / "hub.py")
    assert not any(m.startswith(("rl_zoo3", "sb3_mwm.zoo")) for m in hub), "hub must not know the zoo"
    for module in (
        "diagnostics.py",
        "probe.py",
        "loading.py",
        *(f"benchmarking/{p.name}" for p in (PACKAGE / "benchmarking").glob("*.py")),
    ):
        assert "sb3_mwm.cli" not in imported_modules(PACKAGE / module), f"{module} imports the command line"


def test_benchmarking_is_a_package_of_small_modules():
    modules = sorted((PACKAGE / "benchmarking").glob("*.py"))
    assert len(modules) >= 9
    for module in modules:
        assert len(module.read_text().splitlines()) <= 400, f"{module.name} does more than one job"


def test_git_state_counts_untracked_files_in_the_package_and_benchmarks(monkeypatch):
    from sb3_mwm.benchmarking import records

    outputs = {"rev-parse": "abc123\n", "status": "", "ls-files": ""}

    def run(command, **kwargs):
        return subprocess.CompletedProcess(command, 0, stdout=outputs[command[1]], stderr="")

    monkeypatch.setattr(records.subprocess, "run", run)
    assert records.git_state() == ("abc123", False)
    outputs["ls-files"] = "benchmarks/new_probe.py\n"
    assert records.git_state() == ("abc123", True)
    outputs["ls-files"], outputs["status"] = "", " M sb3_mwm/probe.py\n"
    assert records.git_state() == ("abc123", True)
    # Results, written or removed, change nothing that runs.
    outputs["status"] = " D benchmarks/results/representation_probe/records/a.json\n"
    outputs["ls-files"] = "benchmarks/results/representation_probe/records/b.json\n"
    assert records.git_state() == ("abc123", False)
    outputs["status"] = "R  benchmarks/results/old.py -> benchmarks/new.py\n"
    assert records.git_state() == ("abc123", True)


def test_git_state_reads_this_checkout():
    from sb3_mwm.benchmarking.records import git_state

    commit, dirty = git_state()
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    if head.returncode != 0:
        return  # not a git checkout (an installed copy)
    assert commit == head.stdout.strip() and isinstance(dirty, bool)


def test_one_registry_maps_algorithm_names_to_classes():
    """Only ``sb3_mwm.ALGORITHMS`` maps ``"mwm"`` and ``"dreamerv2"`` to classes; everything else looks there."""
    found = []
    for path in [*PACKAGE.rglob("*.py"), *(ROOT / "benchmarks").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Dict):
                continue
            keys = {k.value for k in node.keys if isinstance(k, ast.Constant)}
            values = [v.elts[0] if isinstance(v, ast.Tuple) and v.elts else v for v in node.values]
            if {"mwm", "dreamerv2"} <= keys and any(isinstance(v, ast.Name) and v.id[0].isupper() for v in values):
                found.append(str(path.relative_to(ROOT)))
    assert found == ["sb3_mwm/__init__.py"]


def test_param_count_prints_every_registered_algorithm(capsys):
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import param_count

    from sb3_mwm import ALGORITHMS

    param_count.main(["--preset", "tiny"])
    out = capsys.readouterr().out
    assert all(f"{name} (tiny preset, 4-d actions)" in out for name in ALGORITHMS)
