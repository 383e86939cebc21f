"""The README's examples and the package docstring run and say what they claim."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

import numpy as np

import fg_refine

README = Path(__file__).resolve().parents[1] / "README.md"


def test_package_doctest():
    result = doctest.testmod(fg_refine, verbose=False)
    assert result.attempted > 0 and result.failed == 0


def test_readme_python_examples_run(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2
    scope: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), scope)  # noqa: S102
    state = scope["state"]
    # two neighbours along +x and +y pull the fix towards them
    assert state.position[0] > 10.0 and state.position[1] > 5.0 and state.converged
    assert np.all(np.diag(state.covariance) <= [4.0, 4.0, 9.0])
    assert scope["step"].mode == "loss"
    assert "loss" in capsys.readouterr().out
