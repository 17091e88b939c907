"""The plan stage: candidate viewpoints -> visibility matrix -> set multi-cover -> iterate.

Three ways to generate candidates share one visibility model and one cover (Section IV-A):
``sampling`` (the paper's method: Algorithm 1 positions, Eq. 3-4 directions, iterated as in
Section III-D), ``offset`` (one viewpoint along each patch normal, looking back at it) and
``sphere`` (viewpoints on a sphere enclosing the target, looking at its centre).

Beyond the paper (:meth:`Planner.final_cover`; vpsim.plan.pairs, local_search, ilp and viewgraph):
with gamma >= 2 a view counts for a patch only paired with another at a usable triangulation
angle (``triangulation_angle_deg``); the final greedy cover is improved by local search
(``improve``) and optionally replaced by an exact ILP (``solver = "ilp"``, run once at the
final selection); views are then added until the view graph is connected
(``view_graph_min_shared``). plan.json records it all under details.cover and view_graph.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh

from vpsim.core import artifacts
from vpsim.core.camera import Intrinsics, poses
from vpsim.core.records import PlanRecord, PlanScene, Viewpoint
from vpsim.core.settings import CameraSettings, PlanSettings
from vpsim.core.timing import StepTimes
from vpsim.plan import viewgraph
from vpsim.plan.cover import (
    COVERABLE_DEFINITION,
    TRIANGULATION_REQUIREMENT,
    VIEWS_REQUIREMENT,
    CoverProblem,
    CoverResult,
    patch_counts,
)
from vpsim.plan.cover_record import cover_record
from vpsim.plan.directions import potential_directions
from vpsim.plan.flyable import FlightSpace, safety_margin
from vpsim.plan.greedy import greedy_cover
from vpsim.plan.gsd import achieved_gsd, focal_px, gsd_record, stand_off_settings
from vpsim.plan.ilp import ilp_multicover
from vpsim.plan.local_search import improve_cover
from vpsim.plan.pairs import PairRule
from vpsim.plan.sampling import (
    SamplingSpace,
    feasible,
    sample_in_view_cones,
    sample_positions,
    sampling_space,
)
from vpsim.plan.visibility import Constraints, PatchArrays, VisibilityModel, may_see
from vpsim.scene.remesh import decimate

log = logging.getLogger(__name__)

PLAN_ALGORITHM_VERSION = 6  # bump when the planner's output for the same inputs changes
SOLID_PROXY_FACES = 8_000


@dataclass
class Candidates:
    """Candidate viewpoints: positions (M, 3) m, unit directions (M, 3), iteration (M,)."""

    positions: np.ndarray
    directions: np.ndarray
    iteration: np.ndarray

    @classmethod
    def empty(cls) -> Candidates:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64))

    def extend(self, positions: np.ndarray, directions: np.ndarray, iteration: int) -> None:
        self.positions = np.vstack([self.positions, positions])
        self.directions = np.vstack([self.directions, directions])
        self.iteration = np.concatenate(
            [self.iteration, np.full(len(positions), iteration, dtype=np.int64)])

    def __len__(self) -> int:
        return len(self.positions)


@dataclass
class PlanResult:
    """Everything the planner decided, before it is written to disk."""

    candidates: Candidates
    visibility: sp.csr_matrix
    cover: CoverResult
    times: StepTimes  # the planner's steps (wall and CPU s; "total" set by plan())
    history: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    details: dict = field(default_factory=dict)
    view_graph: dict | None = None  # plan.json's "view_graph" (None: computed when written)


def plan_constraints(settings: PlanSettings) -> Constraints:
    """The sensor constraints of plan settings (FOD in m, the viewing-angle limit in rad)."""
    return Constraints(settings.fod_min_m, settings.fod_max_m,
                       float(np.radians(settings.max_incidence_deg)))


class Planner:
    """Plans viewpoints for one target; holds what all methods share (ray caster, patches)."""

    def __init__(self, target: trimesh.Trimesh, patches: PatchArrays, intrinsics: Intrinsics,
                 settings: PlanSettings) -> None:
        """``target`` is the true surface (m, Z up): it bounds the solid and occludes;
        ``patches`` approximate it and are the units to cover. A desired GSD in ``settings``
        lowers their FOD max to its stand-off (:func:`vpsim.plan.gsd.stand_off_settings`)."""
        settings = stand_off_settings(settings, intrinsics)
        self.target = target
        # the solid's inside and distance queries run on a copy with coincident vertices
        # merged (a closed surface split at texture seams, or a triangle soup, is closed), and
        # decimated when huge
        self.solid = trimesh.Trimesh(target.vertices, target.faces)
        if len(self.solid.faces) > SOLID_PROXY_FACES:
            vertices, faces = decimate(self.solid.vertices, self.solid.faces, SOLID_PROXY_FACES)
            self.solid = trimesh.Trimesh(vertices, faces, process=False)
        self.patches = patches
        self.intrinsics = intrinsics
        self.settings = settings
        self.constraints = plan_constraints(settings)
        self.model = VisibilityModel(target, patches, intrinsics, self.constraints)
        self.times = StepTimes(("candidates", "flyability", "visibility", "cover"))
        self._space: SamplingSpace | None = None
        self._flight: FlightSpace | None = None
        self._problem: tuple[sp.csr_matrix, np.ndarray | None, CoverProblem] | None = None

    @property
    def space(self) -> SamplingSpace:
        """The feasible space (Algorithm 1, lines 1-3), shared by all methods' feasibility."""
        if self._space is None:
            s = self.settings
            self._space = sampling_space(self.solid, s.fod_min_m, s.fod_max_m,
                                         s.min_altitude_m, s.voxel_m)
        return self._space

    # -- shared steps -------------------------------------------------------------------
    def visibility(self, positions: np.ndarray, directions: np.ndarray) -> sp.csr_matrix:
        with self.times.step("visibility"):
            return self.model.matrix(positions, directions)

    def problem(self, matrix: sp.csr_matrix, positions: np.ndarray | None) -> CoverProblem:
        """The cover problem of ``matrix`` (M, N) for candidates at ``positions`` (M, 3), with
        the triangulation rule when the settings ask for one (None positions: without). The
        last one made is kept: the final cover reuses the last iteration's."""
        if (self._problem is not None and self._problem[0] is matrix
                and self._problem[1] is positions):
            return self._problem[2]
        angle = self.settings.triangulation_angle_deg
        rule = None
        if angle is not None and positions is not None:
            rule = PairRule.from_geometry(matrix, positions, self.patches.centroids, angle)
        problem = CoverProblem(matrix, self.settings.gamma, rule)
        self._problem = (matrix, positions, problem)
        return problem

    def cover(self, matrix: sp.csr_matrix, positions: np.ndarray | None = None) -> CoverResult:
        """The greedy cover (Algorithm 3; with the triangulation rule when ``positions`` (M, 3)
        are given and the settings have one)."""
        with self.times.step("cover"):
            return greedy_cover(self.problem(matrix, positions))

    def final_cover(self, matrix: sp.csr_matrix, positions: np.ndarray,
                    greedy: CoverResult | None = None
                    ) -> tuple[CoverResult, dict, dict | None, list[str]]:
        """The final selection: greedy (``greedy`` if already made on this matrix), then the
        improvement, then the ILP (``solver = "ilp"``), then the view-graph repair (gamma >= 2).

        The ILP runs here only, once, on all candidates: the sampling iterations attract
        patches by how many *candidates* see them, so their covers are only logged and the
        greedy is enough there. Returns the cover, plan.json's "cover" record (its times_s:
        ``iterations`` the iterations' greedy covers with their problems, then each step
        here), its "view_graph" block and warnings.
        """
        with self.times.step("cover"):
            return self._final_selection(matrix, positions, greedy)

    def _final_selection(self, matrix: sp.csr_matrix, positions: np.ndarray,
                         greedy: CoverResult | None
                         ) -> tuple[CoverResult, dict, dict | None, list[str]]:
        s = self.settings
        iterations = self.times.wall_s["cover"]
        steps = StepTimes()
        with steps.step("problem"):
            problem = self.problem(matrix, positions)
        if greedy is None:
            with steps.step("greedy"):
                greedy = greedy_cover(problem)
        rows = greedy.selected
        improve = None
        if s.improve and len(rows):
            with steps.step("improve"):
                rows, improve = improve_cover(problem, rows, s.improve_rounds,
                                              s.improve_time_limit_s, s.seed)
            log.info("improvement: %d -> %d viewpoints (%s)", improve.before, improve.after,
                     improve.stopped)
        ilp = None
        if s.solver == "ilp":
            with steps.step("ilp"):
                ilp = ilp_multicover(problem, rows, s.ilp_time_limit_s, s.seed,
                                     s.ilp_pool_size,
                                     prefer=improve.visited if improve is not None else None)
            log.info("ILP: %d viewpoints (%s, gap %s, LP bound %s)", ilp.count, ilp.status,
                     ilp.mip_gap, ilp.lp_bound)
            rows = ilp.selected
        record = cover_record(s.solver, problem, len(greedy.selected), rows, improve, ilp,
                              s.triangulation_angle_deg, {"iterations": iterations,
                                                          **steps.wall_s})
        warnings: list[str] = []
        graph_record = None
        if s.view_graph_min_shared is not None:
            repair = s.gamma >= 2
            with steps.step("view_graph"):
                graph = (viewgraph.connect_views(problem, rows, s.view_graph_min_shared)
                         if repair else
                         viewgraph.view_graph(problem, rows, s.view_graph_min_shared))
            if not repair:
                graph.note = "not repaired: gamma = 1 (inspection, no reconstruction)"
            rows = graph.rows
            graph_record = graph.to_json(s.triangulation_angle_deg, repair,
                                         steps.wall_s["view_graph"])
            if graph.added:
                log.info("view graph: added %d viewpoints to connect it", len(graph.added))
            if repair and not graph.connected:
                warnings.append(f"the view graph is not connected: {graph.note}")
            record["times_s"]["view_graph"] = round(steps.wall_s["view_graph"], 4)
        record["count_final"] = int(len(rows))
        return problem.result(rows), record, graph_record, warnings

    def flyable(self, positions: np.ndarray, directions: np.ndarray, extent: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """The candidates (M, 3) a flight reaches, moved or dropped
        (:meth:`vpsim.plan.flyable.FlightSpace.keep`); the airspace is made at the first call,
        over the box of ``extent`` (K, 3) m, which must hold every candidate of the plan."""
        with self.times.step("flyability"):
            if self._flight is None:
                self._flight = FlightSpace.around(self.target, extent, self.settings)
            return self._flight.keep(positions, directions)

    # -- methods --------------------------------------------------------------------------
    def run(self) -> PlanResult:
        method = {"sampling": self.sampling, "offset": self.offset, "sphere": self.sphere}
        return method[self.settings.method]()

    def sampling(self) -> PlanResult:
        """The paper's iterative two-step method (Fig. 2, Algorithms 1-3, Section III-D)."""
        s = self.settings
        rng = np.random.default_rng(s.seed)
        with self.times.step("candidates"):
            space = self.space
        extent = space.origin + space.pitch * np.array([space.voxels.min(axis=0),
                                                        space.voxels.max(axis=0) + 1])
        radius = s.attraction_radius_m or s.fod_max_m
        threshold = s.undercovered_below or 2 * s.gamma
        candidates = Candidates.empty()
        matrix = sp.csr_matrix((0, len(self.patches)), dtype=bool)
        history: list[dict] = []
        result = self.cover(matrix, candidates.positions)
        for iteration in range(s.iterations):
            if iteration == 0:
                attract = np.arange(len(self.patches))
            else:
                attract = np.flatnonzero(patch_counts(matrix) < threshold)
                if len(attract) == 0:
                    log.info("iteration %d: every patch is seen by >= %d candidates; stopping",
                             iteration + 1, threshold)
                    break
            with self.times.step("candidates"):
                positions = self._positions(space, attract if iteration else None, rng)
                directions = potential_directions(positions, self.patches.centroids[attract],
                                                  radius, s.direction_noise, rng)
            positions, directions = self.flyable(positions, directions, extent)
            candidates.extend(positions, directions, iteration)
            matrix = sp.vstack([matrix, self.visibility(positions, directions)], format="csr")
            result = self.cover(matrix, candidates.positions)
            history.append({"iteration": iteration + 1, "attracting_patches": len(attract),
                            "n_candidates": len(candidates),
                            "n_selected": len(result.selected),
                            "coverable": float(result.coverable.mean()),
                            "coverage": result.coverage})
            log.info("iteration %d: %d candidates, %d viewpoints, coverage %.4f",
                     iteration + 1, len(candidates), len(result.selected), result.coverage)
        extra = {"sampling_space_m3": space.volume_m3, "voxel_m": space.pitch}
        return self._result(candidates, matrix, result, history, extra)

    def _positions(self, space: SamplingSpace, attract: np.ndarray | None,
                   rng: np.random.Generator) -> np.ndarray:
        """Candidate positions of one iteration. The first samples the sampling space
        uniformly (Algorithm 1). Later ones (Section III-D) target the attracting patches:
        ``"space"`` uniformly where some attracting patch may be seen from (the paper's
        reading), ``"cones"`` (default) spread evenly over the attracting patches' view cones,
        so a patch seen from only a sliver of the space still gets candidates."""
        s = self.settings
        count = s.candidates_per_iteration
        if attract is None:
            return sample_positions(space, self.solid, count, rng)
        patches = self.patches.subset(attract)
        if s.later_positions == "space":
            accept = partial(may_see, patches=patches, constraints=self.constraints)
            return sample_positions(space, self.solid, count, rng, accept=accept)
        return sample_in_view_cones(space, self.solid, patches.centroids, patches.normals,
                                    self.constraints.max_incidence_rad, count, rng)

    def offset(self) -> PlanResult:
        """Offset baseline: a viewpoint along each patch normal at the offset distance."""
        s = self.settings
        with self.times.step("candidates"):
            distance = s.offset_distance_m or 0.5 * (s.fod_min_m + s.fod_max_m)
            positions = self.patches.centroids + distance * self.patches.normals
            directions = -self.patches.normals
            keep = feasible(self.solid, positions, s.fod_min_m, s.fod_max_m,
                            s.min_altitude_m, self.space)
        return self._single_round(positions[keep], directions[keep],
                                  {"offset_distance_m": distance,
                                   "infeasible_dropped": int((~keep).sum())})

    def sphere(self) -> PlanResult:
        """View-sphere baseline: Fibonacci-sphere viewpoints looking at the target's centre.

        The sphere is centred on the bounding box and encloses every vertex with a standoff of
        FOD min (radius R + FOD min, R the largest vertex distance from the centre), the
        tightest sphere from which no part of the target is too close to see.
        """
        s = self.settings
        with self.times.step("candidates"):
            centre = self.target.bounds.mean(axis=0)
            enclosing = float(np.linalg.norm(self.target.vertices - centre, axis=1).max())
            radius = s.sphere_radius_m or enclosing + s.fod_min_m
            count = s.sphere_count or len(self.patches)
            positions = centre + radius * fibonacci_sphere(count)
            keep = (positions[:, 2] >= s.min_altitude_m) & (positions[:, 2] > 0)
            positions = positions[keep]
            directions = centre - positions
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        return self._single_round(positions, directions,
                                  {"sphere_radius_m": radius, "sphere_centre": centre,
                                   "below_min_altitude_dropped": int((~keep).sum())})

    def _single_round(self, positions: np.ndarray, directions: np.ndarray,
                      extra: dict) -> PlanResult:
        positions, directions = self.flyable(positions, directions, positions)
        candidates = Candidates.empty()
        candidates.extend(positions, directions, 0)
        matrix = self.visibility(positions, directions)
        result = self.cover(matrix, candidates.positions)
        history = [{"iteration": 1, "n_candidates": len(candidates),
                    "n_selected": len(result.selected),
                    "coverable": float(result.coverable.mean()), "coverage": result.coverage}]
        return self._result(candidates, matrix, result, history, extra)

    def _result(self, candidates: Candidates, matrix: sp.csr_matrix, result: CoverResult,
                history: list[dict], extra: dict) -> PlanResult:
        result, record, graph, warnings = self.final_cover(matrix, candidates.positions, result)
        extra = {**extra, "cover": record}
        if self._flight is not None:
            extra["flyability"] = self._flight.record()
            warnings += self._flight.warnings()
        if matrix.nnz == 0:
            warnings.insert(0, "no candidate viewpoint sees any patch: the target cannot be "
                               "covered under these constraints (coverage 0)")
        elif result.coverage < 1.0:
            missing = int((result.counts < self.settings.gamma).sum())
            paired = " with a valid triangulation pair" if result.requirement != "views" else ""
            warnings.insert(0, f"{missing} of {len(self.patches)} patches are seen by fewer "
                               f"than gamma = {self.settings.gamma} candidate viewpoints"
                               f"{paired}")
        for text in warnings:
            log.warning(text)
        return PlanResult(candidates, matrix, result, self.times, history, warnings, extra,
                          graph)


def fibonacci_sphere(count: int) -> np.ndarray:
    """``count`` nearly uniform unit vectors (count, 3) on the sphere (golden-angle spiral)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# -- the stage: files in, files out ---------------------------------------------------------

def run_plan(scene_dir: Path, out_dir: Path, camera: CameraSettings,
             settings: PlanSettings) -> Path:
    """Plan viewpoints for the scene in ``scene_dir``; write plan.json, candidates.npz and
    visibility.npz into ``out_dir`` and return the path of plan.json.

    Skipped when plan.json already exists for the same scene, camera and settings.
    """
    from vpsim.scene.stage import load_scene

    camera.validate()
    settings.validate()
    scene = load_scene(Path(scene_dir))
    out_dir = Path(out_dir)
    plan_path = out_dir / "plan.json"
    input_hash = artifacts.settings_hash(scene.record.input_hash, dataclasses.asdict(camera),
                                         dataclasses.asdict(settings), PLAN_ALGORITHM_VERSION)
    if PlanRecord.current(plan_path, input_hash, "plan") is not None:
        return plan_path
    intrinsics = Intrinsics.from_settings(camera)
    patches = PatchArrays.from_corners(scene.patch_corners)
    planner = Planner(scene.target, patches, intrinsics, settings)
    result = planner.run()
    result.times.total()
    write_plan(out_dir, scene, intrinsics, settings, result, input_hash)
    return plan_path


def write_plan(out_dir: Path, scene, intrinsics: Intrinsics, settings: PlanSettings,
               result: PlanResult, input_hash: str) -> Path:
    """Write the plan's three artifacts (npz files first, plan.json last)."""
    out_dir = Path(out_dir)
    cands = result.candidates
    cover, graph = _reported_cover(scene, settings, result)
    selected = cover.selected
    asked = settings
    settings = stand_off_settings(settings, intrinsics)
    artifacts.write_npz(out_dir / "candidates.npz", positions=cands.positions,
                        directions=cands.directions, iteration=cands.iteration,
                        selected=np.isin(np.arange(len(cands)), selected))
    csr = result.visibility.tocsr()
    artifacts.write_npz(out_dir / "visibility.npz", format=np.array("csr"),
                        shape=np.array(csr.shape), indptr=csr.indptr, indices=csr.indices)
    rotations, translations = poses(cands.positions[selected], cands.directions[selected])
    per_view = np.diff(csr.indptr)
    viewpoints = [
        Viewpoint(id=k, candidate=int(row), iteration=int(cands.iteration[row]) + 1,
                  position=cands.positions[row], direction=cands.directions[row],
                  cam_from_world={"R": rotations[k], "t": translations[k]},
                  patches_seen=int(per_view[row]))
        for k, row in enumerate(selected)
    ]
    pairs = len(cands) * csr.shape[1]

    def rel(path: Path) -> str:
        return artifacts.relative_path(path, out_dir)

    timings = {k: round(v, 4) for k, v in result.times.wall_s.items()}
    plan = {
        "method": settings.method,
        "gamma": settings.gamma,
        "seed": settings.seed,
        "input_hash": input_hash,
        "scene": PlanScene(name=scene.record.name, scene_json=rel(scene.directory / "scene.json"),
                           mesh=rel(scene.path("target")), patches=rel(scene.path("patches")),
                           n_patches=int(csr.shape[1]), diagonal_m=scene.record.diagonal_m,
                           surface=scene.surface_summary),
        "camera": intrinsics.to_json(),
        "constraints": {"fod_min_m": settings.fod_min_m, "fod_max_m": settings.fod_max_m,
                        "max_incidence_deg": settings.max_incidence_deg,
                        "min_altitude_m": settings.min_altitude_m, "gsd_mm": settings.gsd_mm,
                        "safety_margin_m": safety_margin(settings)},
        "visibility_model": {
            "fov": "all three patch corners project inside the image",
            "fod": "Euclidean camera-to-centroid distance within [fod_min, fod_max]",
            "angle": "angle between patch normal and centroid-to-camera ray <= max_incidence",
            "occlusion": "camera-to-centroid segment unobstructed (Embree ray cast)",
        },
        "n_candidates": len(cands),
        "n_viewpoints": len(selected),
        "coverage": cover.coverage,
        "coverable": float(cover.coverable.mean()) if csr.shape[1] else 0.0,
        "coverable_definition": "patches seen by >= gamma of this plan's candidates"
        if cover.requirement == "views" else COVERABLE_DEFINITION,
        "requirement": {
            "kind": cover.requirement,
            "definition": VIEWS_REQUIREMENT if cover.requirement == "views"
            else TRIANGULATION_REQUIREMENT,
            "triangulation_angle_deg": list(settings.triangulation_angle_deg)
            if cover.requirement != "views" and settings.triangulation_angle_deg else None,
            "patch_counts": "selected viewpoints seeing the patch" if cover.requirement ==
            "views" else "paired selected viewpoints (the count the requirement is on)",
        },
        "patch_counts": cover.counts,
        "patch_views": cover.view_counts,
        "gsd": _gsd(scene, intrinsics, settings, cands, csr, selected),
        "iterations": result.history,
        "details": result.details,
        "view_graph": graph,
        "timings_s": timings,
        "cpu_s": {k: round(v, 4) for k, v in result.times.cpu_s.items()},
        "visibility_pairs": pairs,
        "visibility_pairs_per_s": pairs / result.times.wall_s["visibility"]
        if result.times.wall_s["visibility"] > 0 else None,
        "warnings": result.warnings,
        "settings": dataclasses.asdict(asked),
        "viewpoints": viewpoints,
        "outputs": artifacts.output_digests(out_dir, [out_dir / "candidates.npz",
                                                      out_dir / "visibility.npz"]),
    }
    return PlanRecord(**plan).write(out_dir / PlanRecord.FILE)


def _gsd(scene, intrinsics: Intrinsics, settings: PlanSettings, cands: Candidates,
         csr: sp.csr_matrix, selected: np.ndarray) -> dict:
    """plan.json's "gsd": the achieved GSD per patch of the selected viewpoints."""
    patches = PatchArrays.from_corners(scene.patch_corners)
    focal = focal_px(intrinsics)
    fronto, along = achieved_gsd(csr, selected, cands.positions, patches.centroids,
                                 patches.normals, focal)
    return gsd_record(fronto, along, focal, settings.gsd_mm, settings.fod_max_m)


def _reported_cover(scene, settings: PlanSettings, result: PlanResult
                    ) -> tuple[CoverResult, dict | None]:
    """The cover and view graph as plan.json reports them, under the settings' rule.

    The planner's own result already holds both. A result made elsewhere (an imported
    mission: plain counts, no graph) is scored here with the triangulation rule and its view
    graph computed (not repaired), so that every plan.json means the same by its counts.
    """
    cover = result.cover
    angle = settings.triangulation_angle_deg
    wants_pairs = angle is not None and settings.gamma >= 2
    rescore = wants_pairs != (cover.requirement == "triangulation")
    wants_graph = settings.view_graph_min_shared is not None and result.view_graph is None
    if not (rescore or wants_graph):
        return cover, result.view_graph
    start = time.perf_counter()
    csr = result.visibility.tocsr()
    rule = None
    if angle is not None and len(result.candidates) == csr.shape[0]:
        rule = PairRule.from_geometry(csr, result.candidates.positions, scene.patch_centroids,
                                      angle)
    problem = CoverProblem(csr, settings.gamma, rule)
    if rescore:
        cover = problem.result(cover.selected)
    graph = result.view_graph
    if wants_graph:
        assert settings.view_graph_min_shared is not None
        g = viewgraph.view_graph(problem, cover.selected, settings.view_graph_min_shared)
        g.note = "not repaired: this plan was not made by the planner"
        graph = g.to_json(angle, False, time.perf_counter() - start)
    return cover, graph


def load_visibility(path: Path) -> sp.csr_matrix:
    """Read visibility.npz back into a boolean CSR matrix (M, N)."""
    with np.load(path) as data:
        shape = tuple(int(v) for v in data["shape"])
        indices, indptr = data["indices"], data["indptr"]
    return sp.csr_matrix((np.ones(len(indices), dtype=bool), indices, indptr), shape=shape)
