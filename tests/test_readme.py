"""The README's Quickstart and CI stay in step."""

import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    test_command = next(line for line in reversed(ci_lines) if "pytest" in line)
    quickstart = (ROOT / "README.md").read_text().split("## Quickstart")[1].split("\n## ")[0]
    commands = [line for line in quickstart.splitlines() if line.startswith("sudo apt-get")]
    assert len(commands) == 2, "the Quickstart is exactly two commands"
    assert commands[1].endswith(test_command)
    assert "examples/train_metaworld.py" in commands[0]
    for package in ("libegl1", "libegl-mesa0", "libgl1", "libgl1-mesa-dri"):
        assert package in commands[0] and package in (ROOT / ".ci" / "run").read_text()
