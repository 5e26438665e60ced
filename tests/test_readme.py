"""The README's Python example runs as written and does what it says."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 22
    namespace: dict = {}
    exec(compile(code, str(README), "exec"), namespace)
    result = namespace["nldpc"].evaluate(namespace["problem"], namespace["policy"], namespace["V"],
                                         namespace["x0"], steps=50)
    assert result.reach_rate > 0.95 and result.input_violations == 0
    assert "EvaluationResult" in capsys.readouterr().out
