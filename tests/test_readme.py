"""The README's skill and its test run as written: documentation that cannot rot."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_skill_example_passes_its_own_tests() -> None:
    skill_block, test_block = python_blocks()[:2]
    namespace: dict[str, Any] = {"__name__": "readme_example"}
    exec(compile(skill_block, "README.md:skill", "exec", dont_inherit=True), namespace)
    exec(compile(test_block, "README.md:test", "exec", dont_inherit=True), namespace)
    tests = [name for name in namespace if name.startswith("test_")]
    assert len(tests) == 2
    for name in tests:
        namespace[name]()


def test_the_readme_test_example_is_at_most_30_lines() -> None:
    assert len(python_blocks()[1].strip().splitlines()) <= 30
