"""Fixtures shared by several test files."""

import pytest
import trimesh

from vpsim.cli import main


@pytest.fixture(scope="session")
def box_plan(tmp_path_factory):
    """A small plan of a 0.8 x 0.6 x 1.0 m box (~10 viewpoints): the folder holding plan.json.
    Read-only for the tests that share it."""
    work = tmp_path_factory.mktemp("box")
    box = trimesh.creation.box((0.8, 0.6, 1.0))
    (work / "box.obj").write_text(box.export(file_type="obj"))
    assert main(["-q", "plan", str(work / "box.obj"), "-o", str(work / "plan"), "--patches",
                 "200", "--candidates", "120", "--iterations", "1", "--fod", "1,4"]) == 0
    return work / "plan"
