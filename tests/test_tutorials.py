"""Every tutorial runs headless as a plain script (STYLE: tutorials must not need a notebook)."""
import os
import pathlib
import subprocess
import sys

import pytest

TUTORIALS = sorted((pathlib.Path(__file__).resolve().parents[1] / "tutorials").glob("[0-9][0-9]_*.py"))


def test_there_are_tutorials():
    assert TUTORIALS, "tutorials/ should hold numbered scripts such as 01_autodiff.py"


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.stem for p in TUTORIALS])
def test_tutorial_runs_headless(path, tmp_path):
    env = dict(os.environ, MINIHIL_TUTORIAL_OUT=str(tmp_path), MINIHIL_QUICK="1")
    env.pop("DISPLAY", None)
    result = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, f"{path.name} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
