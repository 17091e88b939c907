"""The evaluation report opens in a real headless browser (Debian's chromium) and shows its
figures and headline."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from browser import PNG_MAGIC, browser

from vpsim.core.settings import ConditionsSettings, SceneSettings
from vpsim.eval.report import pct, pct_pair
from vpsim.eval.stage import run_evaluation
from vpsim.scene.stage import build_scene, load_scene


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory) -> dict[str, Path]:
    """A box scene, a plan, a two-image flight (one image unregistered), a half-reconstructed
    recon and a failed one, both evaluated."""
    root = tmp_path_factory.mktemp("report")
    mesh_path = root / "box.ply"
    mesh_path.write_bytes(trimesh.creation.box([1.0, 1.0, 1.0]).export(file_type="ply"))
    build_scene(mesh_path, root / "scene", SceneSettings(patches=200, texture_size=256))
    scene = load_scene(root / "scene")
    counts = np.where(scene.patch_centroids[:, 1] < 0.2, 3, 1)
    viewpoints = [{"id": i, "position": [2.0 * np.cos(a), 2.0 * np.sin(a), 0.8],
                   "direction": [-np.cos(a), -np.sin(a), -0.2]}
                  for i, a in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False))]
    plan = {"schema": "vpsim.plan/1", "method": "sampling", "gamma": 2,
            "scene": {"name": "box", "mesh": "../scene/target.ply",
                      "patches": "../scene/patches.ply"},
            "patch_counts": counts.tolist(), "viewpoints": viewpoints}
    (root / "plan").mkdir()
    (root / "plan" / "plan.json").write_text(json.dumps(plan))

    flight = root / "flight"
    (flight / "images").mkdir(parents=True)
    captures = []
    for i in range(2):
        image = np.full((48, 64, 3), 40 + 100 * i, np.uint8)
        cv2.circle(image, (32, 24), 12, (0, 0, 255), -1)
        cv2.imwrite(str(flight / "images" / f"vp_{i:04d}.png"), image)
        position = np.array(viewpoints[i]["position"])
        captures.append({"viewpoint_id": i, "image": f"images/vp_{i:04d}.png",
                         "camera": {"gain": 1.2, "blur_px": 0.5 + 2.0 * i,
                                    "clipped_high": 0.02 * i},
                         "actual": {"position": position.tolist(),
                                    "cam_from_world": {"R": np.eye(3).tolist(),
                                                       "t": (-position).tolist()}}})
    (flight / "captures.json").write_text(json.dumps({
        "schema": "vpsim.captures/1", "captures": captures, "route": "route.json",
        "missed": [{"viewpoint_id": 4, "reason": "did not settle within the timeout"}],
        "skipped": [{"viewpoint_id": 5, "reason": "inside an obstacle"}],
        "settings": {"endurance_min": 28.0, "battery_reserve": 0.2},
        "conditions": {**ConditionsSettings(preset="harsh").resolved()},
        "summary": {"n_sorties": 2, "flight_time_s": 1500.0, "sorties": [
            {"n_viewpoints": 2, "n_captured": 2, "length_m": 7.5, "est_time_s": 800.0,
             "flight_time_s": 840.0, "battery_used": 0.5},
            {"n_viewpoints": 1, "n_captured": 0, "length_m": 4.8, "est_time_s": 600.0,
             "flight_time_s": 660.0, "battery_used": 0.39}]}}))
    legs = [[viewpoints[i]["position"], [0.0, 0.0, 1.6], viewpoints[i + 1]["position"]]
            for i in range(5)]
    (flight / "route.json").write_text(json.dumps({
        "takeoff": [-1.5, 0.0, 0.0], "legs": legs, "length_m": 12.3,
        "sorties": [{"n_viewpoints": 2}, {"n_viewpoints": 2}]}))

    points, _ = trimesh.sample.sample_surface(scene.target, 80_000, seed=1)
    points = points[(points[:, 0] < 0.1) & (points[:, 2] > 1e-6)]
    out: dict[str, Path] = {}
    for name, failure in (("ok", None), ("failed", "only 2 of 32 images registered")):
        recon = root / f"recon_{name}"
        recon.mkdir()
        if failure is None:
            (recon / "points.ply").write_bytes(trimesh.PointCloud(points).export(file_type="ply"))
        registered = ["vp_0000.png"] if failure is None else []
        (recon / "summary.json").write_text(json.dumps({
            "schema": "vpsim.recon/1", "flight": "../flight", "n_images": 2,
            "registered": len(registered), "registered_names": registered,
            "unregistered_names": [n for n in ("vp_0000.png", "vp_0001.png")
                                   if n not in registered],
            "missing_images": [], "failure": failure}))
        run_evaluation(root / "plan" / "plan.json", recon, root / f"eval_{name}", 0.02,
                       samples=20_000)
        out[name] = root / f"eval_{name}" / "report.html"
    return out


def data_images(dom: str) -> list[tuple[str, bytes]]:
    found = re.findall(r'<img[^>]*src="data:(image/[a-z]+);base64,([A-Za-z0-9+/=]+)"', dom)
    return [(mime, base64.b64decode(b64)) for mime, b64 in found]


def test_report_renders_in_a_browser(evaluation: dict[str, Path], tmp_path: Path) -> None:
    report = evaluation["ok"]
    shot = tmp_path / "report.png"
    browser(tmp_path / "profile", f"--screenshot={shot}", "--window-size=1280,4000",
            report.as_uri())
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (4000, 1280)
    assert image.std() > 20  # not a blank page
    assert image[:1500].std() > 20  # figures near the top, too

    dom = browser(tmp_path / "profile2", "--dump-dom", report.as_uri()).stdout
    images = data_images(dom)
    pngs = [data for mime, data in images if mime == "image/png"]
    assert len(pngs) >= 6  # three patch maps, histograms, curve, route
    assert all(data.startswith(PNG_MAGIC) for data in pngs)
    assert all(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR) is not None
               for d in pngs)
    jpegs = [data for mime, data in images if mime == "image/jpeg"]
    assert len(jpegs) == 3  # the unregistered image's thumbnail, two condition samples
    assert "vp_0001.png" in dom
    for alt in ("claimed views per patch", "realised share per patch",
                "claimed but not realised", "viewpoints and route",
                "precision completeness F-score vs tau"):
        assert f'alt="{alt}"' in dom
    text = re.sub(r"<[^>]+>", "", dom)
    assert re.search(r"The plan claims [\d.]+ % of the \d+ patches are seen by at least 2 "
                     r"viewpoints; the reconstruction realised [\d.]+ %", text)
    assert "claimed patches were not realised" in text
    assert "did not settle within the timeout" in text and "inside an obstacle" in text
    assert 'id="failure"' not in dom
    assert "<script" not in dom.lower() and "http://" not in dom and "https://" not in dom


def test_failed_reconstruction_is_reported_at_the_top(evaluation: dict[str, Path],
                                                      tmp_path: Path) -> None:
    report = evaluation["failed"]
    dom = browser(tmp_path / "profile", "--dump-dom", report.as_uri()).stdout
    failure = dom.find('id="failure"')
    assert 0 < failure < dom.find('id="headline"')
    assert "The reconstruction failed: only 2 of 32 images registered" in dom
    assert "realised 0.0 % of them" in dom
    assert len(data_images(dom)) >= 4
    shot = tmp_path / "failed.png"
    browser(tmp_path / "profile2", f"--screenshot={shot}", "--window-size=1280,1200",
            report.as_uri())
    image = cv2.imread(str(shot))
    top = image[:400].reshape(-1, 3).astype(int)
    red = (top[:, 2] > 150) & (top[:, 1] < 80) & (top[:, 0] < 80)  # BGR: strong red text/border
    assert red.sum() > 200


def test_percentages_never_round_a_shortfall_away() -> None:
    assert pct(0.9996) == "99.96 %"
    assert pct(1.0) == "100.0 %"
    assert pct(0.0004) == "0.04 %"
    assert pct(0.0) == "0.0 %"
    assert pct_pair(0.9612, 0.9608) == ("96.12 %", "96.08 %")


def test_surface_note_says_how_the_patches_were_made_and_what_was_dropped() -> None:
    from vpsim.eval.report import _surface_note

    proxy = {"path": "proxy", "distance_to_target_m": {"median": 0.026, "p90": 0.03, "max": 0.05},
             "hidden_faces": 4263, "hidden_area_m2": 3.135, "hidden_enclosed_faces": 4263,
             "hidden_below_ground_faces": 0, "target_faces": 9000}
    note = _surface_note(proxy, 2498)
    assert "2498 patches on a closed proxy" in note and "2.6 cm off the mesh" in note
    assert "4263 of 9000 faces" in note and "3.135 m" in note and "4263 enclosed" in note
    clean = _surface_note({"path": "direct", "hidden_faces": 0}, 2421)
    assert "2421 patches." in clean and "proxy" not in clean and "never" not in clean


def test_gsd_note_states_the_achieved_gsd_and_the_share_meeting_the_asked() -> None:
    from vpsim.eval.report import _gsd_note

    gsd = {"achieved_mm": {"median": 0.912, "p90": 1.43},
           "along_slope_mm": {"median": 1.1, "p90": 2.6}, "asked_mm": 1.5,
           "stand_off_m": 3.75, "share_meeting_asked": 0.953}
    note = _gsd_note(gsd)
    assert "median 0.912 mm/px, p90 1.43 mm/px" in note and "p90 2.6 mm/px" in note
    assert "Asked for 1.5 mm/px" in note and "95.3 %" in note
    assert "Asked" not in _gsd_note({**gsd, "asked_mm": None})
    assert _gsd_note(None) == "" and _gsd_note({"achieved_mm": {"median": None}}) == ""


def test_report_lists_the_sorties(evaluation: dict[str, Path]) -> None:
    html = evaluation["ok"].read_text()
    note = html[html.index('id="sorties"'):]
    assert note.startswith('id="sorties">Flown in 2 sorties (one battery: 28 min, 20 % kept '
                           'in reserve): 25.0 min in the air, path 12.3 m.</p>')
    table = note[:note.index("</table>")]
    rows = re.findall(r"<tr>(.*?)</tr>", table)[1:]
    cells = [re.findall(r"<td>(.*?)</td>", row) for row in rows]
    assert cells == [["1", "2", "2", "7.5 m", "13.3 min", "14.0 min", "50 %"],
                     ["2", "1", "0", "4.8 m", "10.0 min", "11.0 min", "39 %"]]


def test_report_states_the_conditions_with_two_sample_images(evaluation: dict[str, Path]) -> None:
    html = evaluation["ok"].read_text()
    note = html[html.index('id="conditions"'):].split("</p>")[0]
    assert "Conditions: harsh, capture mode stop: sun at azimuth 250°, elevation 12°" in note
    assert "shadows on" in note and "JPEG quality 85" in note and "ISO 800" in note
    assert "Motion blur median 1.50 px, max 2.50 px" in note
    assert "highlights clipped in 50 % of the images" in note
    samples = html[html.index('id="conditions"'):].split("</div>")[0]
    assert 'alt="sample vp_0000.png"' in samples and 'alt="sample vp_0001.png"' in samples
    assert "most motion blur" in samples


def test_an_unregistered_image_says_what_it_shows_and_the_likely_cause(
        evaluation: dict[str, Path]) -> None:
    """vp_0001 (2.5 px of motion blur recorded, 2 % clipped) is listed with its blur,
    clipped share and SIFT density and blamed on the blur."""
    html = evaluation["ok"].read_text()
    caption = html[html.index('alt="unregistered vp_0001.png"'):].split("</figcaption>")[0]
    assert "vp_0001.png: blur 2.5 px, clipped 2 %" in caption
    assert caption.endswith("SIFT keypoints/MP; likely motion blur")
