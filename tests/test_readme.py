"""The README's adapter loop runs as written."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(heading: str) -> str:
    """The first python code block after ``heading`` in the README."""
    text = README.read_text()
    start = text.index(heading)
    return re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)


@pytest.mark.slow
def test_the_readme_adapter_loop_drives(capsys):
    names: dict = {}
    exec(compile(_block("## Drive it in your own simulator"), "README.md", "exec"), names)
    ego, cars = names["ego"], names["cars"]
    # 3 s from 25 m/s behind a car at 20 m/s 60 m ahead: progress, no contact,
    # and the ego in a lane (within 0.5 m of a centre)
    assert ego[0] > 50.0
    reach = np.array([5.0, 2.0])
    assert not np.any(np.all(np.abs(cars - ego[:2]) < reach, axis=1))
    assert np.min(np.abs(ego[1] - np.array([-4.0, 0.0, 4.0]))) < 0.5
    assert "compiled in" in capsys.readouterr().out
    # the scores of the trace, checked against it
    scores = names["scores"]
    assert scores["progress"] == pytest.approx(ego[0], abs=1e-6)
    assert not scores["collision"] and scores["lane_offset"] < 0.5
