"""``sweep.html``: one self-contained page (inline CSS, base64 PNG figures, as report.html)
over a sweep's runs: outcomes and cost, realised vs claimed coverage per run, completeness by
each axis, each target's per-patch realisation probability (4 views), views against realised
coverage with the Pareto front, and the best settings per planning method."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from matplotlib import colormaps
from matplotlib import colors as mcolors
from matplotlib.cm import ScalarMappable

from vpsim.core import artifacts
from vpsim.eval.report import CSS, escape, img_tag, new_figure, patch_views, pct, png_base64
from vpsim.sweep.results import PatchTable

MAX_RUN_ROWS = 300  # the table of runs shows at most this many (sweep.csv has all)
METRIC_NAMES = {"realised_coverage": "realised coverage", "plan_coverage": "planned coverage"}
METHOD_COLOURS = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02")


def pareto_front(views: np.ndarray, realised: np.ndarray) -> np.ndarray:
    """Indices of the runs no other run beats on both counts (fewer or as many views, and
    more or as much realised coverage, one strictly), by ascending views."""
    order = np.lexsort((-realised, views))
    front, best = [], -math.inf
    for i in order:
        if realised[i] > best:
            front.append(i)
            best = realised[i]
    return np.array(front, dtype=np.int64)


def best_settings(rows: list[dict[str, Any]], axes: list[str],
                  metric: str = "realised_coverage") -> list[dict[str, Any]]:
    """Per planning method, the grid point (axis values, seeds pooled) with the highest mean
    ``metric`` (ties: fewer views): its values, runs and means."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        if row.get(metric) is not None:
            groups[(row["plan.method"], *(repr(row.get(a)) for a in axes))].append(row)
    best: dict[str, dict[str, Any]] = {}
    for key, members in groups.items():
        entry = {"method": key[0], "values": {a: members[0].get(a) for a in axes},
                 "runs": len(members), "metric": metric}
        for name in (metric, "claimed_coverage", "completeness", "n_views"):
            values = [m[name] for m in members if m.get(name) is not None]
            entry[name] = float(np.mean(values)) if values else None
        current = best.get(key[0])
        if current is None or _rank(entry, metric) > _rank(current, metric):
            best[key[0]] = entry
    return list(best.values())


def _rank(entry: dict[str, Any], metric: str) -> tuple[float, float]:
    """Higher is better: the mean metric (to 1e-9: a mean's rounding is no lead), then fewer
    views."""
    return round(entry[metric], 9), -(entry["n_views"] or 0)


def write_sweep_report(path: Path, title: str, rows: list[dict[str, Any]], axes: list[str],
                       patches: list[tuple[PatchTable, np.ndarray | None]],
                       summary: dict[str, Any]) -> Path:
    """Write sweep.html: ``rows`` as sweep.csv has them, ``axes`` the grid's keys,
    ``patches`` each target's table with its patch corners (P, 3, 3) m (None: not drawn),
    ``summary`` the sweep's counts and times."""
    body = [f"<h1>{escape(title)}</h1>", _summary(summary)]
    evaluated = [r for r in rows if r["status"] in ("ok", "failed")
                 and r.get("realised_coverage") is not None]
    if evaluated:
        body += ["<h2>Realised against claimed coverage</h2>",
                 img_tag(_claim_figure(evaluated), "realised vs claimed per run")]
        if axes:
            body += ["<h2>Completeness by axis</h2>",
                     img_tag(_axes_figure(evaluated, axes), "completeness by each axis")]
    # a planner-only sweep (until = "plan") is judged by the plans' own coverage
    metric = "realised_coverage" if evaluated else "plan_coverage"
    planned = evaluated or [r for r in rows if r["status"] == "ok"
                            and r.get("plan_coverage") is not None]
    if planned:
        what = METRIC_NAMES[metric]
        body += [f"<h2>Views against {what}</h2><p class=note>The Pareto front: the runs no "
                 f"other run beats with as few views and as much {what}.</p>",
                 img_tag(_pareto_figure(planned, metric), f"views vs {what}")]
        body += ["<h2>Best settings per method</h2>",
                 _best_table(best_settings(planned, axes, metric), what)]
    for table, corners in patches:
        if corners is None or len(corners) != len(table.patch_ids):
            continue
        body += [f"<h2>Realisation probability per patch (target {escape(table.scene_key)}, "
                 f"{table.runs} runs)</h2>", img_tag(_probability_figure(table, corners),
                                                    "per-patch realisation probability")]
    body += ["<h2>Runs</h2>", _runs_table(rows, axes)]
    page = (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{escape(title)}"
            f"</title><style>{CSS}</style></head><body><main>{''.join(body)}</main></body>"
            "</html>\n")
    return artifacts.write_bytes(Path(path), page.encode("utf-8"))


def patch_corners(patches_ply: Path) -> np.ndarray | None:
    """(P, 3, 3) m: the corners of a scene's patches.ply (one triangle per patch), None when
    there is none."""
    try:
        mesh = trimesh.load(patches_ply, process=False, force="mesh")
    except (OSError, ValueError):
        return None
    return np.asarray(mesh.vertices)[np.asarray(mesh.faces)]


# -- parts -----------------------------------------------------------------------------------

def _summary(summary: dict[str, Any]) -> str:
    counts = summary["counts"]
    cells = [("runs", summary["runs"]), ("ok", counts.get("ok", 0)),
             ("failed (by itself)", counts.get("failed", 0)),
             ("refused or gave up", counts.get("error", 0)),
             ("not run", summary["runs"] - sum(counts.values())),
             ("CPU hours", f"{summary['cpu_s'] / 3600:.2f}"),
             ("sweep wall time", f"{summary['wall_s']:.0f} s")]
    return "<div class=cards id=summary>" + "".join(
        f"<div class=card><b>{escape(v)}</b><span>{escape(k)}</span></div>"
        for k, v in cells) + "</div>"


def _method_colours(rows: list[dict[str, Any]]) -> dict[str, str]:
    methods = sorted({r["plan.method"] for r in rows})
    return {m: METHOD_COLOURS[i % len(METHOD_COLOURS)] for i, m in enumerate(methods)}


def _claim_figure(rows: list[dict[str, Any]]) -> str:
    fig = new_figure(figsize=(6.5, 5))
    ax = fig.add_subplot()
    for method, colour in _method_colours(rows).items():
        mine = [r for r in rows if r["plan.method"] == method]
        ax.scatter([100 * r["claimed_coverage"] for r in mine],
                   [100 * r["realised_coverage"] for r in mine], s=28, color=colour,
                   label=method, alpha=0.8)
    lo = min(min(100 * r["realised_coverage"] for r in rows),
             min(100 * r["claimed_coverage"] for r in rows), 90.0)
    ax.plot([lo, 100], [lo, 100], color="#999", lw=1, ls="--", label="realised = claimed")
    ax.set_xlabel("claimed coverage (%)")
    ax.set_ylabel("realised coverage (%)")
    ax.legend(fontsize=9)
    ax.grid(alpha=0.3)
    return png_base64(fig)


def _axes_figure(rows: list[dict[str, Any]], axes: list[str]) -> str:
    fig = new_figure(figsize=(4.2 * len(axes), 3.8))
    for k, axis in enumerate(axes):
        ax = fig.add_subplot(1, len(axes), k + 1)
        values = list(dict.fromkeys(repr(r.get(axis)) for r in rows))
        groups = [[100 * r["completeness"] for r in rows if repr(r.get(axis)) == v
                   and r.get("completeness") is not None] for v in values]
        ax.boxplot([g or [math.nan] for g in groups], widths=0.5)
        for i, group in enumerate(groups):
            ax.scatter(np.full(len(group), i + 1.0), group, s=10, color="#444", alpha=0.6)
        ax.set_xticks(range(1, len(values) + 1), [v.strip("'") for v in values],
                      fontsize=9, rotation=30 if len(values) > 4 else 0)
        ax.set_title(axis, fontsize=10)
        ax.set_ylabel("completeness (%)" if k == 0 else "")
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return png_base64(fig)


def _pareto_figure(rows: list[dict[str, Any]], metric: str) -> str:
    fig = new_figure(figsize=(6.5, 5))
    ax = fig.add_subplot()
    usable = [r for r in rows if r.get("n_views") is not None]
    for method, colour in _method_colours(usable).items():
        mine = [r for r in usable if r["plan.method"] == method]
        ax.scatter([r["n_views"] for r in mine], [100 * r[metric] for r in mine],
                   s=28, color=colour, label=method, alpha=0.8)
    if usable:
        views = np.array([r["n_views"] for r in usable], dtype=float)
        value = np.array([100 * r[metric] for r in usable])
        front = pareto_front(views, value)
        ax.step(views[front], value[front], where="post", color="#000", lw=1.2,
                label="Pareto front")
    ax.set_xlabel("viewpoints")
    ax.set_ylabel(f"{METRIC_NAMES[metric]} (%)")
    ax.legend(fontsize=9)
    ax.grid(alpha=0.3)
    return png_base64(fig)


def _probability_figure(table: PatchTable, corners: np.ndarray) -> str:
    cmap = colormaps.get_cmap("RdYlGn")
    norm = mcolors.Normalize(0, 1)
    return patch_views(corners, cmap(norm(table.probability)),
                       "Share of runs that realised each patch",
                       (ScalarMappable(norm=norm, cmap=cmap), "realisation probability"))


def _best_table(best: list[dict[str, Any]], what: str) -> str:
    if not best:
        return "<p>No run finished.</p>"
    head = (f"<tr><th>method</th><th>settings</th><th>runs</th><th>{escape(what)} (mean)</th>"
            "<th>claimed (mean)</th><th>completeness (mean)</th><th>views (mean)</th></tr>")
    rows = []
    for b in best:
        settings = ", ".join(f"{k} = {v}" for k, v in b["values"].items()) or "the base"
        views = f"{b['n_views']:.1f}" if b["n_views"] is not None else "–"
        rows.append(f"<tr><td>{escape(b['method'])}</td><td>{escape(settings)}</td>"
                    f"<td>{b['runs']}</td><td>{pct(b[b['metric']])}</td>"
                    f"<td>{pct(b['claimed_coverage'])}</td><td>{pct(b['completeness'])}</td>"
                    f"<td>{views}</td></tr>")
    return f"<table id=best>{head}{''.join(rows)}</table>"


def _runs_table(rows: list[dict[str, Any]], axes: list[str]) -> str:
    columns = ["run", "status", *axes, "seed", "n_views", "claimed_coverage",
               "realised_coverage", "completeness", "wall_s", "reason"]
    columns = list(dict.fromkeys(c for c in columns if any(c in r for r in rows)))
    head = "<tr>" + "".join(f"<th>{escape(c)}</th>" for c in columns) + "</tr>"
    body = []
    for r in rows[:MAX_RUN_ROWS]:
        cells = []
        for c in columns:
            v = r.get(c)
            text = pct(v) if c.endswith(("coverage", "completeness")) and v is not None \
                else ("" if v is None else f"{v:.0f}" if c == "wall_s" else v)
            cells.append(f"<td>{escape(text)}</td>")
        bad = " class=bad" if r["status"] != "ok" else ""
        body.append(f"<tr{bad}>{''.join(cells)}</tr>")
    more = (f"<p class=note>{len(rows) - MAX_RUN_ROWS} more runs in sweep.csv.</p>"
            if len(rows) > MAX_RUN_ROWS else "")
    return f"<table id=runs>{head}{''.join(body)}</table>{more}"
