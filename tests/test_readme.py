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


def _safety_rows() -> list[str]:
    section = README.read_text().split("## Safety", 1)[1].split("\n## ", 1)[0]
    return [line for line in section.splitlines() if re.match(r"\| \d+ \|", line)]


def test_the_safety_table_names_every_design_requirement_and_tests_that_exist() -> None:
    rows = _safety_rows()
    assert [int(row.split("|")[1]) for row in rows] == list(range(1, 15))  # DESIGN §8.1-8.14
    root = README.parent
    for row in rows:
        cited = re.findall(r"`(tests/[\w/]+\.py)(?:::(\w+))?`", row)
        assert cited, row
        # "`::name`" continues the file cited before it in the same cell
        names = re.findall(r"`(?:tests/[\w/]+\.py)?::(\w+)`", row)
        files = [root / path for path, _ in cited]
        for path in files:
            assert path.is_file(), (row[:40], path)
        sources = "".join(path.read_text() for path in files)
        for name in names:
            assert re.search(rf"^def {name}\(", sources, flags=re.M), (row[:40], name)
