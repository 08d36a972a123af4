"""The regression net works: a tampered stored number makes nbval fail."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # runs nbval on stored notebooks

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _tamper_first_number(nb: dict) -> bool:
    """Change one digit of the first printed number in a stored stream output."""
    for cell in nb["cells"]:
        for out in cell.get("outputs", []):
            if out.get("output_type") != "stream" or out.get("name") != "stdout":
                continue
            text = "".join(out["text"])
            m = re.search(r"\d", text)
            if m:
                digit = str((int(m.group()) + 1) % 10)
                out["text"] = [text[:m.start()] + digit + text[m.end():]]
                return True
    return False


def _run_nbval(path: Path, cwd: Path) -> int:
    cmd = [sys.executable, "-m", "pytest", "--nbval", "--nbval-current-env", "-q", "-p", "no:cacheprovider",
           "--nbval-sanitize-with", str(NOTEBOOKS / "sanitize.cfg"), str(path)]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600).returncode


def test_tampered_output_fails_nbval(tmp_path):
    candidates = sorted(NOTEBOOKS.glob("*.ipynb"), key=lambda p: p.stat().st_size)
    if not candidates:
        pytest.fail("no stored notebooks in notebooks/: the regression net has nothing to compare")
    for src in candidates:
        nb = json.loads(src.read_text())
        if _tamper_first_number(nb):
            break
    else:
        pytest.fail("no notebook prints a number, so nbval compares nothing numeric")
    tampered = tmp_path / f"tampered_{src.name}"
    tampered.write_text(json.dumps(nb))
    assert _run_nbval(tampered, tmp_path) != 0, "nbval accepted a changed stored number"
