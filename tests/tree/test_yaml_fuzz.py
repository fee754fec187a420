"""YAML fuzzing of the tree loader (issue 6 §7).

Every valid tree of ``trees/`` and ``tests/tree/data/valid`` is mutated, seeded, at least 500
times in all: wrong types, unknown keys, missing fields, bad units, include cycles, huge and
negative numbers, broken indentation, binary garbage, truncation. Each mutation must either
still load, or be rejected with a :class:`TreeLoadError` whose every diagnostic has a
``file:line`` position — no other exception, no traceback in the message — and no skill may be
built while a tree is loaded (a rejected tree builds nothing; loading never instantiates).
"""

from __future__ import annotations

import random
import re
import shutil
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from executive.builder import build_tree
from executive.skill import Skill
from executive.tree.loader import TreeLoadError, load_tree

ROOT = Path(__file__).resolve().parents[2]
SOURCES = {"trees": ROOT / "trees", "valid": ROOT / "tests" / "tree" / "data" / "valid"}
MUTATIONS_PER_FILE = 70  # 8 files → 560 mutations
SEED = 6007

Mutator = Callable[[random.Random, str, str], str]
_NUMBER = re.compile(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?(?![\w.])")
_UNIT = re.compile(r"(?<=\d) ?(mm/s|deg/s|mm|cm|ms|s|deg|Hz)\b")
_VALUE = re.compile(r"^(\s*-?\s*[\w$]+:\s)(\S.*)$")


def _lines(text: str) -> list[str]:
    return text.split("\n")


def _pick(rng: random.Random, lines: list[str], pattern: re.Pattern[str] | None = None) -> int:
    candidates = [i for i, line in enumerate(lines)
                  if line.strip() and not line.lstrip().startswith("#")
                  and (pattern is None or pattern.search(line))]
    return rng.choice(candidates) if candidates else 0


def wrong_type(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines, _VALUE)
    match = _VALUE.match(lines[i])
    if match:
        value = rng.choice(["[1, 2]", "{a: 1}", "true", "null", "'text'", "-", "[]", "{}"])
        lines[i] = match.group(1) + value
    return "\n".join(lines)


def unknown_key(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines, re.compile(r":"))
    indent = len(lines[i]) - len(lines[i].lstrip(" -"))
    key = rng.choice(["bogus", "speeed", "childs", "param", "energy_", "retries"])
    lines.insert(i + 1, " " * indent + f"{key}: 1")
    return "\n".join(lines)


def missing_field(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    del lines[_pick(rng, lines)]
    return "\n".join(lines)


def bad_unit(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines, _UNIT)
    replacement = rng.choice([" furlongs", " kg", "", " mm/s/s", " s s", " Hz", " deg"])
    lines[i] = _UNIT.sub(replacement, lines[i], count=1)
    return "\n".join(lines)


def include_cycle(rng: random.Random, text: str, name: str) -> str:
    partner = rng.choice(["dissect_round.yaml", "grasp_and_pull.yaml", name])
    entry = f"  loop: {name}" if rng.random() < 0.5 else f"  loop: {partner}"
    if re.search(r"^include:", text, re.M):
        return re.sub(r"^include:\n", "include:\n" + entry + "\n", text, count=1, flags=re.M)
    return re.sub(r"^root:", "include:\n" + entry + "\nroot:", text, count=1, flags=re.M)


def extreme_number(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines, _NUMBER)
    value = rng.choice(["1e308", "1e400", "-5", "-0.001", "99999999999999999999999", "0",
                        ".nan", ".inf", "-.inf", "1e-320", "2147483648"])
    lines[i] = _NUMBER.sub(value, lines[i], count=1)
    return "\n".join(lines)


def broken_indentation(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines)
    lines[i] = rng.choice([" ", "  ", "\t", "   "]) + lines[i] if rng.random() < 0.6 \
        else lines[i].lstrip()
    return "\n".join(lines)


def binary_garbage(rng: random.Random, text: str, name: str) -> str:
    raw = text.encode()
    at = rng.randrange(len(raw) + 1)
    junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    return (raw[:at] + junk + raw[at:]).decode("latin-1")


def truncation(rng: random.Random, text: str, name: str) -> str:
    return text[: rng.randrange(len(text) + 1)]


def duplicate_key(rng: random.Random, text: str, name: str) -> str:
    lines = _lines(text)
    i = _pick(rng, lines, re.compile(r"^\s*\w+:"))
    lines.insert(i + 1, lines[i])
    return "\n".join(lines)


MUTATORS: dict[str, Mutator] = {
    "wrong_type": wrong_type, "unknown_key": unknown_key, "missing_field": missing_field,
    "bad_unit": bad_unit, "include_cycle": include_cycle, "extreme_number": extreme_number,
    "broken_indentation": broken_indentation, "binary_garbage": binary_garbage,
    "truncation": truncation, "duplicate_key": duplicate_key,
}


def targets() -> list[tuple[str, str]]:
    return [(group, path.name) for group, folder in SOURCES.items()
            for path in sorted(folder.glob("*.yaml"))]


@pytest.fixture
def no_skill_is_built(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Records every skill constructed while the fixture is active."""
    built: list[str] = []
    original = Skill.__init__

    def spy(self: Skill[Any], name: str, *args: Any, **kwargs: Any) -> None:
        built.append(name)
        original(self, name, *args, **kwargs)

    monkeypatch.setattr(Skill, "__init__", spy)
    return built


def test_every_mutation_of_a_valid_tree_loads_or_is_rejected_with_positions(
        tmp_path: Path, no_skill_is_built: list[str]) -> None:
    rng = random.Random(SEED)
    outcomes: Counter[str] = Counter()
    failures: list[str] = []
    for group, name in targets():
        folder = tmp_path / group
        if not folder.exists():
            shutil.copytree(SOURCES[group], folder)
        path = folder / name
        original = path.read_bytes()
        for n in range(MUTATIONS_PER_FILE):
            kind = rng.choice(sorted(MUTATORS))
            mutated = MUTATORS[kind](rng, original.decode(), name)
            path.write_bytes(mutated.encode("latin-1" if kind == "binary_garbage" else "utf-8",
                                            errors="surrogateescape"))
            where = f"{group}/{name} #{n} {kind}"
            try:
                loaded = load_tree(path)
            except TreeLoadError as error:
                outcomes["rejected"] += 1
                if not error.diagnostics:
                    failures.append(f"{where}: TreeLoadError without diagnostics")
                for d in error.diagnostics:
                    if not d.file or d.line < 1 or d.column < 1:
                        failures.append(f"{where}: diagnostic without a position: {d}")
                if "Traceback" in str(error):
                    failures.append(f"{where}: a traceback in the message")
            except Exception as exc:  # the point of the test: no other exception escapes
                failures.append(f"{where}: {type(exc).__name__}: {exc}")
            else:
                outcomes["valid"] += 1
                for d in loaded.warnings:
                    if not d.file or d.line < 1:
                        failures.append(f"{where}: warning without a position: {d}")
            if no_skill_is_built:
                failures.append(f"{where}: loading built skills {no_skill_is_built}")
                no_skill_is_built.clear()
            outcomes[kind] += 1
        path.write_bytes(original)
    assert not failures, "\n".join(failures[:20])
    assert outcomes["rejected"] + outcomes["valid"] >= 500
    assert outcomes["rejected"] >= 250  # the mutations do break trees, most of the time
    assert all(outcomes[kind] >= 20 for kind in MUTATORS), outcomes
    # the spy can see a build: building a valid tree does construct skills
    build_tree(load_tree(SOURCES["trees"] / "cholecystectomy_dissection.yaml"))
    assert no_skill_is_built
