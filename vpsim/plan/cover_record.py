"""The "cover" block of plan.json: the solver, the requirement, the counts of each step
(greedy, local search, ILP) and the ILP's bounds."""

from __future__ import annotations

import numpy as np

from vpsim.plan.cover import TRIANGULATION_REQUIREMENT, VIEWS_REQUIREMENT, CoverProblem
from vpsim.plan.ilp import IlpResult
from vpsim.plan.local_search import ImproveStats


def cover_record(solver: str, problem: CoverProblem, greedy_count: int, final: np.ndarray,
                 improve: ImproveStats | None, ilp: IlpResult | None,
                 angle_deg: tuple[float, float] | None, times: dict[str, float]) -> dict:
    """The "cover" block of plan.json.

    ``count`` is the cover found (before any view-graph repair), ``greedy_count`` the greedy's
    on the same candidates. With the ILP: ``status`` ("optimal" / "time limit"), ``mip_gap``
    and ``dual_bound`` of the model HiGHS solved (``scope``: all candidates, or with the
    triangulation rule a pool of them), and ``lp_bound`` the LP relaxation of the plain
    multi-cover over all candidates, a lower bound on any cover of them (equal to the
    model's own LP relaxation without the rule). Without the ILP status is "heuristic".
    """
    ilp_json = ilp.to_json() if ilp is not None else None
    record: dict = {
        "solver": solver,
        "requirement": problem.requirement,
        "requirement_definition": (TRIANGULATION_REQUIREMENT if problem.paired
                                   else VIEWS_REQUIREMENT),
        "triangulation_angle_deg": list(angle_deg) if problem.paired and angle_deg else None,
        "count": int(len(final)),
        "greedy_count": int(greedy_count),
        "status": "heuristic",
        "mip_gap": None,
        "lp_bound": None,
        "dual_bound": None,
        "scope": None,
        "improve": improve.to_json() if improve is not None else None,
        "ilp": ilp_json,
        "times_s": {k: round(v, 4) for k, v in times.items()},
    }
    if ilp_json is not None:
        model = ilp_json["model"]
        record.update(status=ilp_json["status"], mip_gap=ilp_json["mip_gap"],
                      lp_bound=model.get("plain_lp_bound"), dual_bound=ilp_json["dual_bound"],
                      scope=model.get("scope"))
    return record
