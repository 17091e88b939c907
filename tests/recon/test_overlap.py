"""The pairs that can overlap (vpsim.recon.overlap): what an image sees of the known target
from its telemetry pose, occlusion included, and a real flight's matching checked against
them: every pair that exhaustive matching verifies is predicted, and fewer pairs are tried."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vpsim.cli import main
from vpsim.core.settings import ReconSettings
from vpsim.recon.flight import Flight, FlightImage, load_flight
from vpsim.recon.overlap import overlap_pairs, predicted_pairs, seen_patches
from vpsim.recon.sfm import verified_pairs
from vpsim.recon.stage import ReconstructionFailed, run_reconstruction

CAMERA = {"fx": 100.0, "fy": 100.0, "cx": 49.5, "cy": 49.5, "width": 100, "height": 100}


def _image(position, target=(0.0, 0.0, 0.0)) -> FlightImage:
    """A camera at ``position`` looking at ``target`` (world z up)."""
    position = np.asarray(position, float)
    forward = np.asarray(target, float) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return FlightImage("image.png", Path("image.png"), None, position, rotation,
                       -rotation @ position)


def _flight(images) -> Flight:
    return Flight(Path("captures.json"), Path("."), list(images), [], len(images), CAMERA,
                  None, 0.0, float("inf"))


def _grid(size: float, n: int, z: float = 0.0) -> trimesh.Trimesh:
    """A square of 2 n^2 triangles facing +z at height z."""
    mesh = trimesh.creation.box((size, size, 1e-3))
    return trimesh.remesh.subdivide_to_size(mesh.vertices + [0, 0, z], mesh.faces,
                                            size / n)


def test_an_image_sees_the_patches_in_its_view_that_face_it_and_are_not_hidden():
    ground = trimesh.Trimesh(*_grid(4.0, 16))
    above, below, aside = (_image([0, 0, 5]), _image([0, 0, -5]),
                           _image([0.0, 40.0, 5.0], target=(0.0, 41.0, 0.0)))
    seen = seen_patches(_flight([above, below, aside]), ground, margin=0.0)
    top = ground.face_normals[:, 2] > 0.9
    bottom = ground.face_normals[:, 2] < -0.9
    # from above: the whole top face (a 4 m square 5 m away, 80 of the 100 px at f = 100 px)
    assert seen[0, top].mean() > 0.9 and not seen[0, bottom].any()
    assert seen[1, bottom].mean() > 0.9 and not seen[1, top].any()
    assert not seen[2].any()  # looking away from the square
    # a plate between the camera and the square hides what is under it
    plate = trimesh.creation.box((1.0, 1.0, 0.01))
    plate.apply_translation([0, 0, 2.5])  # halfway: hides |x|, |y| < 1 m
    both = trimesh.util.concatenate([ground, plate])
    hidden = seen_patches(_flight([above]), both, margin=0.0)[0, :len(ground.faces)]
    centre = np.all(np.abs(ground.triangles_center[:, :2]) < 0.8, axis=1) & top
    assert not hidden[centre].any() and hidden[top & ~centre].mean() > 0.8


def test_pairs_share_a_seen_patch():
    seen = np.array([[1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 0, 1], [0, 0, 0, 1]], bool)
    assert overlap_pairs(seen) == [(0, 1), (2, 3)]
    assert overlap_pairs(seen, min_shared=2) == []


@pytest.fixture(scope="module")
def box_flight(box_plan, tmp_path_factory):
    out = tmp_path_factory.mktemp("overlap") / "flight"
    assert main(["-q", "fly", str(box_plan / "plan.json"), "-o", str(out), "--calm",
                 "--conditions", "ideal", "--image-scale", "0.25"]) == 0
    return out


def _verified_pairs(db_path: Path, names: list[str]) -> set[tuple[int, int]]:
    """Pairs (i < j, indices into ``names``) with a verified relation in the database."""
    index = {n: k for k, n in enumerate(names)}
    return {tuple(sorted(index[name] for name in pair)) for pair in verified_pairs(db_path)}


def test_a_flight_matches_only_the_pairs_that_can_overlap_and_loses_no_verified_one(
        box_flight, tmp_path):
    flight = load_flight(box_flight)
    names = [im.name for im in flight.images]
    n = len(names)
    predicted = predicted_pairs(flight)
    assert predicted is not None and 0 < len(predicted) < n * (n - 1) // 2
    exhaustive = tmp_path / "exhaustive"
    try:
        run_reconstruction(box_flight, exhaustive,
                           ReconSettings(matching="exhaustive", dense="off"))
    except ReconstructionFailed:
        pass  # matching is what is compared
    verified = _verified_pairs(exhaustive / "database.db", names)
    assert len(verified) >= n - 2  # (the views form two groups)
    assert verified <= set(predicted)
    overlap = tmp_path / "overlap"
    try:
        run_reconstruction(box_flight, overlap, ReconSettings(dense="off"))
    except ReconstructionFailed:
        pass
    summary = json.loads((overlap / "summary.json").read_text())
    assert summary["matching"]["method"] == "overlap"
    assert summary["matching"]["n_pairs"] == len(predicted)
    assert _verified_pairs(overlap / "database.db", names) == verified


def test_without_a_known_target_all_pairs_are_matched(box_flight, tmp_path):
    copy = tmp_path / "flight"
    copy.mkdir()
    for item in box_flight.iterdir():
        (copy / item.name).symlink_to(item)
    (copy / "captures.json").unlink()
    record = json.loads((box_flight / "captures.json").read_text())
    record["plan"] = None
    (copy / "captures.json").write_text(json.dumps(record))
    assert predicted_pairs(load_flight(copy)) is None
