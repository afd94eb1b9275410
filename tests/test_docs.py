"""docs/API.md: every Python example runs, in order, in a scratch folder."""
import os
import re
from pathlib import Path

import pytest

pytest.importorskip("ray")
DOC = Path(__file__).resolve().parents[1] / "docs" / "API.md"


def test_api_examples_run(anny, tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    scope = {}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"API.md example {i + 1}", "exec"), scope)
        except Exception as exc:  # name the failing example
            raise AssertionError(f"docs/API.md example {i + 1} failed: {type(exc).__name__}: {exc}") from exc
    assert scope["summary"]["failed"] == 1 and scope["tpose"].shape == (13718, 3)
