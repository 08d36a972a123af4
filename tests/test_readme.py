"""The README's test command is the one CI runs."""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    readme = ROOT.joinpath("README.md").read_text().splitlines()
    at = readme.index("<!-- test-command -->")
    command = readme[at + 2].strip()
    assert command.startswith("TQDM_DISABLE=1 python -m pytest tests notebooks --nbval")
    ci = ROOT.joinpath(".ci/run").read_text()
    assert "<!-- test-command -->" in ci and "pip install --quiet -r environment.txt" in ci
