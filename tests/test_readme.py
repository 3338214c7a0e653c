"""The README's API example runs and says what it claims."""

import contextlib
import io
import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_api_example_recovers_the_pose():
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(README), "exec"), {})
    printed = [np.array(line.strip("[]").split(), float) for line in out.getvalue().splitlines()]
    assert len(printed) == 2
    for position in printed:
        np.testing.assert_allclose(position, [1500, 1500, 2000], atol=1e-3)
