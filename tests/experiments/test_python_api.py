"""The README's Python API example runs as written and reads a real plan."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_python_api_example_runs():
    text = README.read_text()
    section = text[text.index("## Python API"):text.index("## Design")]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    out = io.StringIO()
    env: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), env)
    assert env["summary"]["success"] is True
    assert env["summary"]["path_length"] > 0
    r = env["result"]
    assert r.path_x.shape[1] == 2 and r.path_t[-1] > 0
    first = out.getvalue().splitlines()[0].split()
    assert first[0] == "True" and int(first[1]) == env["summary"]["tree_nodes"]
