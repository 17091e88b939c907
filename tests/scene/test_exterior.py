"""The visible outer surface (vpsim.scene.exterior): hidden faces and the closed proxy."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from mesh_builders import cavity_box, grid_box, overlapping_boxes, site_soup

from vpsim.scene import exterior
from vpsim.scene.exterior import ground_faces
from vpsim.scene.repair import repair


def _not_ground(mesh: trimesh.Trimesh) -> np.ndarray:
    return ~ground_faces(mesh, float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))))


def test_faces_inside_another_closed_box_are_hidden_exactly() -> None:
    mesh, expected = overlapping_boxes()
    hidden = exterior.hidden_faces(mesh, candidates=_not_ground(mesh))
    assert np.count_nonzero(hidden.hidden) == expected > 0
    centre = mesh.triangles_center[hidden.hidden]
    a = np.all((centre > [0, 0, 0]) & (centre < [2, 2, 2]), axis=1)
    b = np.all((centre > [1, -0.5, 0]) & (centre < [3, 2.5, 2.5]), axis=1)
    assert np.all(a | b), "only faces inside the other box are hidden"
    summary = hidden.summary(mesh.area_faces)
    assert summary["enclosed_faces"] == expected and summary["below_ground_faces"] == 0
    assert summary["area_m2"] == pytest.approx(expected * 0.125)  # 0.5 m squares, halved


def test_sealed_cavity_is_hidden() -> None:
    mesh, n_cavity = cavity_box()
    hidden = exterior.hidden_faces(mesh, candidates=_not_ground(mesh))
    assert np.count_nonzero(hidden.hidden) == n_cavity
    assert np.all(hidden.hidden[-n_cavity:])  # the cavity's faces come last


def test_courtyard_and_overhang_stay_visible() -> None:
    """A U-shaped block (a deep courtyard open to the sky) with a roof slab overhanging one
    side: the courtyard floor and walls and the slab's underside are all visible."""
    parts = [grid_box((0, 0, 0), (6, 2, 6), 1.0), grid_box((0, 4, 0), (6, 6, 6), 1.0),
             grid_box((0, 2, 0), (2, 4, 6), 1.0), grid_box((6, 0, 4), (9, 6, 4.5), 0.5)]
    mesh = repair(trimesh.util.concatenate(parts)).mesh
    hidden = exterior.hidden_faces(mesh, candidates=_not_ground(mesh))
    centre = mesh.triangles_center
    courtyard = np.all((centre > [1.99, 1.99, 0.0]) & (centre < [6.0, 4.01, 5.99]), axis=1)
    underside = (centre[:, 0] > 6.5) & np.isclose(centre[:, 2], 4.0) \
        & (mesh.face_normals[:, 2] < -0.9)
    assert courtyard.sum() > 10 and underside.sum() > 10
    assert not hidden.hidden[courtyard | underside].any()


def test_an_open_bottomed_shed_is_enclosed_by_the_ground() -> None:
    """Walls and a roof with no floor: the inside is closed off by the ground, so its inner
    faces are hidden while the outer ones are seen."""
    box = grid_box((0, 0, 0), (4, 4, 3), 1.0)
    shed = box.copy()
    shed.update_faces(~(shed.face_normals[:, 2] < -0.9))  # no floor
    inner = grid_box((0.2, 0.2, 0.0), (3.8, 3.8, 2.8), 0.4)
    inner.update_faces(~(inner.face_normals[:, 2] < -0.9))
    inner.invert()  # its faces look into the shed
    mesh = trimesh.util.concatenate([shed, inner])
    hidden = exterior.hidden_faces(mesh)
    n_outer = len(shed.faces)
    assert not hidden.hidden[:n_outer].any()
    assert hidden.hidden[n_outer:].all()


def test_faces_below_the_ground_are_hidden() -> None:
    box = grid_box((0, 0, -2), (2, 2, 2), 0.5)
    hidden = exterior.hidden_faces(box)
    below = np.all(box.triangles[:, :, 2] <= 0.0, axis=1)
    assert below.sum() > 0
    assert np.array_equal(hidden.below_ground, below)
    assert np.array_equal(hidden.hidden, below)  # the rest of the box is seen


def test_large_faces_partly_covered_are_kept() -> None:
    """A big wall of two triangles standing in a closed block up to three quarters of its
    height: only its top strip is seen, and with samples at the patch spacing it is kept."""
    wall = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [10, 0, 4], [0, 0, 4]],
                           [[0, 1, 2], [0, 2, 3]], process=False)
    block = trimesh.creation.box(bounds=[[-1, -1, 0], [11, 1, 3]])
    mesh = trimesh.util.concatenate([wall, block])
    coarse = exterior.hidden_faces(mesh, candidates=np.arange(len(mesh.faces)) < 2)
    fine = exterior.hidden_faces(mesh, candidates=np.arange(len(mesh.faces)) < 2, spacing_m=0.5)
    assert coarse.hidden[0], "four points on the lower-right triangle all lie in the block"
    assert not fine.hidden[:2].any()


def test_hidden_faces_are_deterministic() -> None:
    mesh, _ = overlapping_boxes()
    a = exterior.hidden_faces(mesh, seed=3)
    b = exterior.hidden_faces(mesh, seed=3)
    assert np.array_equal(a.hidden, b.hidden)


def test_proxy_is_closed_outside_the_target_and_at_its_offset() -> None:
    mesh, _ = overlapping_boxes()
    proxy = exterior.outer_proxy(mesh, offset_m=0.2, spacing_m=0.1)
    closed = proxy.mesh()
    assert closed.is_watertight and closed.volume > 0
    assert proxy.offset_m == pytest.approx(0.2)
    # every point of the target lies inside the proxy
    samples = exterior.surface_samples(mesh, 0.2)
    samples = samples[samples[:, 2] > 0.05]
    assert closed.contains(samples).all()
    # off the ground, the proxy lies at the offset from the surface
    cap = exterior.ground_cap(closed.vertices, closed.faces, 0.05 * proxy.spacing_m)
    points = closed.triangles_center[~cap]
    _, distance, _ = trimesh.proximity.closest_point(mesh, points)
    assert np.median(distance) == pytest.approx(0.2, abs=0.03)
    assert distance.max() < 0.2 + proxy.spacing_m
    assert cap.any() and np.all(closed.triangles[cap][:, :, 2] < 0.01)


def test_proxy_closes_gaps_narrower_than_twice_the_offset() -> None:
    """Two blocks 0.3 m apart: a proxy at 0.2 m joins them (one part), at 0.1 m it does not."""
    a = trimesh.creation.box(bounds=[[0, 0, 0], [2, 2, 2]])
    b = trimesh.creation.box(bounds=[[2.3, 0, 0], [4.3, 2, 2]])
    mesh = trimesh.util.concatenate([a, b])
    joined = exterior.outer_proxy(mesh, offset_m=0.2, spacing_m=0.05).mesh()
    apart = exterior.outer_proxy(mesh, offset_m=0.1, spacing_m=0.05).mesh()
    assert len(joined.split(only_watertight=False)) == 1
    assert len(apart.split(only_watertight=False)) == 2


def test_the_closed_part_shortcut_settles_only_what_rays_would(monkeypatch: pytest.MonkeyPatch
                                                               ) -> None:
    """On a soup of overlapping boxes and loose panels, settling the points inside closed parts
    by ray parity hides exactly the faces the full escape test hides."""
    mesh = repair(site_soup(n_boxes=300, n_triangles=300, size=40.0)).mesh
    candidates = _not_ground(mesh)
    monkeypatch.setattr(exterior, "SOLID_CHECK_ABOVE", 0)
    shortcut = exterior.hidden_faces(mesh, candidates=candidates, spacing_m=2.0)
    monkeypatch.setattr(exterior, "SOLID_CHECK_ABOVE", 10**9)
    full = exterior.hidden_faces(mesh, candidates=candidates, spacing_m=2.0)
    assert full.hidden.sum() > 500
    assert np.array_equal(shortcut.hidden, full.hidden)


def test_parts_are_labelled_and_closed_ones_found() -> None:
    box = trimesh.creation.box()
    sheet = trimesh.Trimesh([[3, 0, 0], [4, 0, 0], [3, 1, 0]], [[0, 1, 2]])
    labels, closed = exterior.parts(trimesh.util.concatenate([box, sheet]))
    assert len(closed) == 2 and closed[labels[0]] and not closed[labels[-1]]
    assert np.all(labels[:12] == labels[0]) and labels[-1] != labels[0]
