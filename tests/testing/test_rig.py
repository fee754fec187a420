"""The test kit's ``Rig``: what building one leaves behind."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

from executive.testing import Rig
from executive.tree.diagnostics import TreeLoadError

TREE = """\
name: rig_probe
version: 1
root: {skill: hold, params: {arm: psm2}}
"""


def _rig_folders() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob("surgex-rig-*"))


@pytest.fixture(autouse=True)
def own_temporary_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Temporary folders go under this test's own: rigs that tests in other pytest-xdist
    workers build at the same moment would show up in the shared one."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))


def test_a_rig_built_from_text_leaves_no_temporary_tree_file() -> None:
    before = _rig_folders()
    rig = Rig.from_yaml(TREE)
    assert rig.built is not None
    assert _rig_folders() - before == set()


def test_a_rig_whose_text_does_not_load_leaves_nothing_and_names_the_position() -> None:
    before = _rig_folders()
    with pytest.raises(TreeLoadError, match=r"tree\.yaml:\d+:\d+"):
        Rig.from_yaml(TREE.replace("skill: hold", "skill: no_such_skill"))
    assert _rig_folders() - before == set()


def test_a_rig_given_a_directory_writes_its_tree_there(tmp_path: Path) -> None:
    Rig.from_yaml(TREE, directory=tmp_path)
    assert (tmp_path / "tree.yaml").read_text() == TREE
