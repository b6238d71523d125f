"""The Python API's examples in docs/api.md run as written (the blocks marked ``<!-- doctest -->``,
in order, in one namespace, in a fresh directory)."""

from __future__ import annotations

import pathlib
import re

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "api.md"


def doctest_blocks(text: str) -> list[str]:
    return re.findall(r"<!-- doctest -->\s*\n```python\n(.*?)\n```", text, flags=re.S)


def test_api_doc_examples_run(tmp_path, monkeypatch):
    blocks = doctest_blocks(DOC.read_text())
    assert len(blocks) >= 3, "docs/api.md lost its runnable examples"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for i, block in enumerate(blocks):
        exec(compile(block, f"docs/api.md (doctest block {i + 1})", "exec"), namespace)
    assert (tmp_path / "runs" / "point-sac" / "eval.csv").exists()
    assert (tmp_path / "policy.npz").exists()
