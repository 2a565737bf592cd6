"""The README's examples that are meant to run (a ``<!-- example: NAME -->`` line before the block) run as a
user who pastes them would: in a fresh process, in an empty directory. The extension recipes have their own
tests (`test_recipes.py`)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def examples() -> dict[str, str]:
    found = re.findall(r"<!-- example: ([\w-]+) -->\s*```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    return dict(found)


def test_the_readme_marks_its_runnable_examples():
    assert "python-api" in examples()


@pytest.mark.parametrize("name", sorted(examples()))
@pytest.mark.slow
def test_a_readme_example_runs_as_written(name: str, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-c", examples()[name]], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False
    )
    assert result.returncode == 0, f"{name}:\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
