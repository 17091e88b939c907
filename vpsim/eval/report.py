"""The evaluation report: one self-contained HTML page (inline CSS, figures as base64 PNG).

Figures are matplotlib Figure objects printed by the Agg canvas (no pyplot, no backend chosen
for the process); nothing outside the page is needed to view it.
The numbers come from vpsim.eval.stage; this module only presents them.
"""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib import colors as mcolors
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from vpsim.core import artifacts
from vpsim.core.records import CapturesRecord, MetricsRecord
from vpsim.fly.route_figure import RouteDrawing, draw_route

VIEW_AZIMUTHS = (-60.0, 30.0, 120.0, 210.0)
VIEW_ELEVATION = 20.0
WORST_ROWS = 30
THUMB_WIDTH = 200
LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
CATEGORY_COLOURS = {"claimed and realised": "#9fc9a0", "claimed, not realised": "#d7301f",
                    "realised, not claimed": "#4a7fc1", "neither": "#d9d9d9"}


@dataclass
class ReportData:
    """What the report shows: the metrics record and the per-patch / per-point arrays."""

    metrics: MetricsRecord  # without its outputs
    patch_corners: np.ndarray  # (P, 3, 3) m
    claimed_views: np.ndarray  # (P,) int
    realised_share: np.ndarray  # (P,) float in [0, 1]
    claimed: np.ndarray  # (P,) bool
    realised: np.ndarray  # (P,) bool
    observing: np.ndarray | None  # (P,) int or None
    accuracy: np.ndarray  # (N,) m, kept points' distance to the target
    pose_position_m: np.ndarray  # (M,)
    pose_rotation_deg: np.ndarray  # (M,)
    viewpoints: list[dict]  # plan.json's: "position" (3,) m, "direction" (3,)
    view_graph: dict | None  # plan.json's "view_graph"
    route: dict | None  # route.json
    flight_dir: Path | None
    captures: CapturesRecord | None
    rows: list[dict]  # patches.csv's
    plan_gsd: dict | None = None  # plan.json's "gsd" (vpsim.plan.gsd.gsd_record)


# -- formatting -------------------------------------------------------------------------------

def pct(x: float | None, digits: int = 1) -> str:
    """A share as a percentage that never rounds a shortfall up to 100 % or a hit down to 0 %."""
    if x is None or not np.isfinite(x):
        return "n/a"
    value = 100.0 * x
    text = f"{value:.{digits}f}"
    while digits < 6 and ((x < 1.0 and float(text) >= 100.0) or (x > 0 and float(text) <= 0.0)):
        digits += 1
        text = f"{value:.{digits}f}"
    return f"{text} %"


def pct_pair(a: float, b: float) -> tuple[str, str]:
    """Two percentages with enough digits that they differ when the values do."""
    digits = 1
    while digits < 6 and a != b and pct(a, digits) == pct(b, digits):
        digits += 1
    return pct(a, digits), pct(b, digits)


def length(x: float | None) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    if abs(x) >= 1.0:
        return f"{x:.3g} m"
    if abs(x) >= 0.01:
        return f"{100 * x:.3g} cm"
    return f"{1000 * x:.3g} mm"


def escape(text: Any) -> str:
    return html.escape(str(text))


def new_figure(**kwargs: Any) -> Figure:
    """A figure drawn on its own Agg canvas (nothing registered with pyplot: no figure is left
    open when a report fails halfway)."""
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def png_base64(fig: Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def img_tag(b64: str, alt: str, cls: str = "fig") -> str:
    return f'<img class="{cls}" alt="{escape(alt)}" src="data:image/png;base64,{b64}">'


# -- figures --------------------------------------------------------------------------------

def _shade(corners: np.ndarray) -> np.ndarray:
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return 0.55 + 0.45 * np.abs(n @ LIGHT)


def _setup_axes(ax, corners: np.ndarray, azimuth: float, extra: np.ndarray | None = None,
                zoom: float = 1.0):
    pts = corners.reshape(-1, 3) if extra is None else np.vstack([corners.reshape(-1, 3), extra])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-6 * max(np.ptp(pts), 1e-9)), zoom=zoom)
    ax.view_init(elev=VIEW_ELEVATION, azim=azimuth)
    ax.set_axis_off()


def patch_views(corners: np.ndarray, rgba: np.ndarray, title: str, colourbar=None) -> str:
    """The patches coloured ``rgba`` (P, 4) from four sides, with an optional colour bar
    (a ScalarMappable and its label) or a legend (a dict label -> colour)."""
    shade = _shade(corners)
    shaded = rgba.copy()
    shaded[:, :3] *= shade[:, None]
    fig = new_figure(figsize=(16, 4.6))
    for k, azimuth in enumerate(VIEW_AZIMUTHS):
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        ax.add_collection3d(Poly3DCollection(corners, facecolors=shaded, edgecolors=shaded,
                                             linewidths=0.3))
        _setup_axes(ax, corners, azimuth)
        ax.set_title(f"azimuth {azimuth:.0f}\N{DEGREE SIGN}", fontsize=10)
    fig.subplots_adjust(left=0.0, right=0.9, wspace=0.0, top=0.88, bottom=0.02)
    fig.suptitle(title, fontsize=13)
    if isinstance(colourbar, tuple):
        mappable, label = colourbar
        cax = fig.add_axes([0.92, 0.12, 0.012, 0.68])
        fig.colorbar(mappable, cax=cax, label=label)
    elif isinstance(colourbar, dict):
        handles = [Rectangle((0, 0), 1, 1, color=c) for c in colourbar.values()]
        fig.legend(handles, list(colourbar), loc="center right", fontsize=10, frameon=False)
    return png_base64(fig)


def heat_maps(data: ReportData) -> dict[str, str]:
    gamma = data.metrics.gamma
    corners = data.patch_corners
    views = np.asarray(data.claimed_views)
    top = max(int(np.percentile(views, 99)) if len(views) else 1, gamma + 1, 1)
    cmap = colormaps.get_cmap("viridis")
    norm = mcolors.Normalize(0, top)
    claimed_fig = patch_views(
        corners, cmap(norm(views)),
        f"Claimed: selected viewpoints seeing each patch (planner's model; claim is >= {gamma})",
        (ScalarMappable(norm=norm, cmap=cmap), "viewpoints (colour capped at p99)"))
    share = np.nan_to_num(np.asarray(data.realised_share, float), nan=0.0)
    rcmap = colormaps.get_cmap("RdYlGn")
    rnorm = mcolors.Normalize(0, 1)
    realised_fig = patch_views(
        corners, rcmap(rnorm(share)),
        "Realised: share of each patch's surface within \N{GREEK SMALL LETTER TAU} of a "
        "reconstructed point (realised at >= 0.5)",
        (ScalarMappable(norm=rnorm, cmap=rcmap), "realised share"))
    claimed, realised = np.asarray(data.claimed), np.asarray(data.realised)
    category = np.where(claimed & realised, 0, np.where(claimed, 1, np.where(realised, 2, 3)))
    palette = np.array([mcolors.to_rgba(c) for c in CATEGORY_COLOURS.values()])
    labels = {f"{name} ({int((category == i).sum())})": colour
              for i, (name, colour) in enumerate(CATEGORY_COLOURS.items())}
    gap_fig = patch_views(corners, palette[category], "Claimed but not realised (red)", labels)
    return {"claimed": claimed_fig, "realised": realised_fig, "gap": gap_fig}


def route_figure(data: ReportData) -> str | None:
    """The plan's viewpoints over the target's patches and the flight's route (route.json),
    drawn by :func:`vpsim.fly.route_figure.draw_route`. None without viewpoints."""
    vps = data.viewpoints or []
    if not vps:
        return None
    route = data.route or {}
    every_leg = route.get("legs") or []
    legs, straight = [], []
    for k, leg in enumerate(every_leg):
        if len(leg) > 1:
            legs.append(np.asarray(leg, float).reshape(-1, 3))
            flags = route.get("leg_straight") or []
            straight.append(bool(flags[k]) if k < len(flags) else True)
    takeoff = route.get("takeoff")
    sizes = [int(x.get("n_viewpoints", 0)) for x in route.get("sorties") or []]
    leg_sorties = [k for k, size in enumerate(sizes) for _ in range(size + 1)]
    leg_sorties = [k for k, leg in zip(leg_sorties, every_leg, strict=True) if len(leg) > 1] \
        if len(leg_sorties) == len(every_leg) else []
    title = f"{len(vps)} viewpoints" + (f", route {route.get('length_m', 0):.1f} m"
                                        if data.route else " (no route recorded)")
    if len(sizes) > 1:
        title += f" in {len(sizes)} sorties"
    fig = draw_route(RouteDrawing(
        np.asarray(data.patch_corners, float).reshape(-1, 3, 3),
        np.array([v["position"] for v in vps], float),
        np.array([v["direction"] for v in vps], float), legs, straight,
        None if takeoff is None else np.asarray(takeoff, float), np.zeros(0, int),
        np.zeros(0, int), title, leg_sorties))
    return png_base64(fig)


def view_graph_figure(data: ReportData) -> str | None:
    """The plan's view graph: viewpoints coloured by component, joined views linked (line
    width by shared patches), views added to connect it ringed. None without a graph."""
    graph = data.view_graph
    vps = data.viewpoints or []
    if not graph or not vps or len(graph.get("components") or []) != len(vps):
        return None
    positions = np.array([v["position"] for v in vps], float)
    labels = np.asarray(graph["components"], int)
    edges = np.asarray(graph.get("edges") or np.zeros((0, 3)), float).reshape(-1, 3)
    palette = colormaps.get_cmap("tab10")
    fig = new_figure(figsize=(6.5, 4.8))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    corners = data.patch_corners
    grey = np.tile([0.8, 0.8, 0.82, 0.35], (len(corners), 1))
    ax.add_collection3d(Poly3DCollection(corners, facecolors=grey, edgecolors="none"))
    if len(edges):
        ij = edges[:, :2].astype(int)
        width = 0.4 + 2.0 * edges[:, 2] / max(edges[:, 2].max(), 1.0)
        ax.add_collection3d(Line3DCollection(positions[ij], colors="#555555",
                                             linewidths=width, alpha=0.6))
    colours = [palette(int(c) % 10) for c in labels]
    ax.scatter(*positions.T, c=colours, s=22, depthshade=False)
    added = [i for i in graph.get("added_views") or [] if 0 <= i < len(vps)]
    if added:
        ax.scatter(*positions[added].T, s=90, facecolors="none", edgecolors="k",
                   depthshade=False, label="added to connect")
        ax.legend(loc="upper left", fontsize=8)
    _setup_axes(ax, corners, -60.0, positions)
    ax.view_init(elev=28, azim=-60.0)
    fig.suptitle(view_graph_caption(graph, len(vps)), fontsize=10)
    return png_base64(fig)


def view_graph_caption(graph: dict, n_views: int) -> str:
    """One line: threshold, angle, edges, components and added views of a view graph."""
    angle = graph.get("angle_deg")
    at = f" at {angle[0]:g}-{angle[1]:g} deg" if angle else ""
    sizes = graph.get("component_sizes") or []
    parts = [f"k = {graph.get('k')} shared patches{at}: {n_views} views, "
             f"{len(graph.get('edges') or [])} edges, {graph.get('n_components')} "
             f"component{'s' if graph.get('n_components') != 1 else ''}"
             + (f" (sizes {', '.join(str(x) for x in sizes[:8])})" if len(sizes) > 1 else "")]
    if graph.get("added_views"):
        parts.append(f"{len(graph['added_views'])} added to connect it")
    return "; ".join(parts)


def histograms(data: ReportData) -> str | None:
    tau = data.metrics.tau_m
    acc = np.asarray(data.accuracy, float)
    pos = np.asarray(data.pose_position_m, float)
    rot = np.asarray(data.pose_rotation_deg, float)
    if len(acc) == 0 and len(pos) == 0:
        return None
    fig = new_figure(figsize=(15, 3.8))
    axes = fig.subplots(1, 3)
    ax = axes[0]
    if len(acc):
        top = max(3 * tau, float(np.percentile(acc, 99)))
        ax.hist(np.clip(acc, 0, top) * 1000, bins=60, color="#4a7fc1")
        ax.axvline(tau * 1000, color="#d7301f", lw=2,
                   label=f"\N{GREEK SMALL LETTER TAU} = {length(tau)}")
        ax.legend()
        ax.set_xlabel("distance to target (mm; last bin holds the rest)")
    else:
        ax.text(0.5, 0.5, "no reconstructed points", ha="center", transform=ax.transAxes)
    ax.set_title("Accuracy: reconstructed point to target")
    ax.set_ylabel("points")
    for ax, values, label, unit in ((axes[1], pos * 100, "camera position error", "cm"),
                                    (axes[2], rot, "camera rotation error", "deg")):
        if len(values):
            ax.hist(values, bins=min(30, max(5, len(values))), color="#7a5195")
            ax.set_xlabel(unit)
        else:
            ax.text(0.5, 0.5, "no registered camera with a true pose", ha="center",
                    transform=ax.transAxes)
        ax.set_title(f"{label} ({len(values)} cameras)")
    fig.tight_layout()
    return png_base64(fig)


def curve_figure(data: ReportData) -> str:
    curve = data.metrics.curve
    taus = np.array([c["tau_m"] for c in curve]) * 1000
    fig = new_figure(figsize=(7, 4))
    ax = fig.subplots()
    for key, colour in (("precision", "#4a7fc1"), ("completeness", "#2ca25f"),
                        ("f_score", "#333333")):
        ax.plot(taus, [100 * c[key] for c in curve], marker="o", color=colour,
                label=key.replace("_", "-"))
    ax.axvline(data.metrics.tau_m * 1000, color="#d7301f", ls="--", lw=1,
               label="\N{GREEK SMALL LETTER TAU} used")
    ax.set_xlabel("\N{GREEK SMALL LETTER TAU} (mm)")
    ax.set_ylabel("%")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("Precision, completeness and F-score vs \N{GREEK SMALL LETTER TAU}")
    fig.tight_layout()
    return png_base64(fig)


def thumbnail(path: Path, width: int = THUMB_WIDTH) -> str | None:
    """A small base64 JPEG of an image file, or None when it cannot be read."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return None
    h, w = image.shape[:2]
    small = cv2.resize(image, (width, max(1, round(h * width / w))),
                       interpolation=cv2.INTER_AREA)
    ok, buffer = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return base64.b64encode(buffer.tobytes()).decode("ascii") if ok else None


# -- the page ------------------------------------------------------------------------------

CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#222;
background:#f4f5f7;line-height:1.45}
main{max-width:1240px;margin:0 auto;padding:24px 28px 60px;background:#fff}
h1{font-size:26px;margin:0 0 4px}h2{font-size:20px;margin:34px 0 10px;border-bottom:1px solid
#ddd;padding-bottom:4px}.sub{color:#666;margin:0 0 16px}
.headline{font-size:19px;padding:14px 18px;border-radius:6px;margin:14px 0;
background:#eef5ee;border-left:6px solid #2ca25f}
.headline.short{background:#fff4e5;border-left-color:#e6550d}
.failure{background:#fde8e8;border:2px solid #c00;color:#a00;font-size:21px;font-weight:600;
padding:14px 18px;border-radius:6px;margin:14px 0}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin:12px 0}
.card{flex:1 1 150px;border:1px solid #ddd;border-radius:6px;padding:8px 12px}
.card b{display:block;font-size:22px}.card span{color:#666;font-size:13px}
table{border-collapse:collapse;font-size:14px;margin:8px 0}
td,th{border:1px solid #ddd;padding:4px 9px;text-align:right}th{background:#f0f0f0}
td.l,th.l{text-align:left}tr.bad td{background:#fdecea}
img.fig{max-width:100%;display:block;margin:8px 0}
.thumbs{display:flex;flex-wrap:wrap;gap:10px}.thumbs figure{margin:0;font-size:12px;
text-align:center}.thumbs img{border:2px solid #c00;display:block}
.note{color:#666;font-size:13px}
"""


def headline(metrics: MetricsRecord) -> tuple[str, str]:
    """The headline sentence(s) and its CSS class ("" when the claim held, "short" when not)."""
    n = metrics.n_patches
    gamma = metrics.gamma
    table = metrics.patches
    claimed_txt, realised_txt = pct_pair(metrics.claimed_coverage,
                                         metrics.realised_coverage)
    text = (f"The plan claims {claimed_txt} of the {n} patches are seen by at least {gamma} "
            f"viewpoints; the reconstruction realised {realised_txt} of them "
            f"(completeness {pct(metrics.completeness)} of the surface within "
            f"\N{GREEK SMALL LETTER TAU} = {length(metrics.tau_m)}).")
    gap = metrics.claimed_coverage - metrics.realised_coverage
    cnr = table["claimed_not_realised"]
    if cnr:
        text += (f" <b>{cnr} of {table['claimed']} claimed patches were not realised</b>")
        text += (f"; realised coverage falls short of the claim by "
                 f"{100 * gap:.1f} percentage points." if gap > 0 else ".")
    else:
        text += " Every claimed patch was realised."
    if table["realised_not_claimed"]:
        text += f" {table['realised_not_claimed']} patches were realised without being claimed."
    return text, ("short" if cnr or gap > 0 else "")


LINKS = (("not_flown", "not flown",
          "the captured viewpoints at their true poses see them too rarely: missed or "
          "skipped viewpoints, pose errors"),
         ("not_inspected", "not visible in the images",
          "shown unoccluded in too few images, or too coarse or too oblique there"),
         ("not_realised", "not reconstructed", "inspected, but not realised"))


def inspection_headline(metrics: MetricsRecord) -> tuple[str, str] | None:
    """The inspection headline (gamma = 1) and its CSS class; None when the images' inspection
    was not measured."""
    ins = metrics.inspection
    if metrics.inspected_coverage is None or not ins:
        return None
    claimed, inspected = pct_pair(metrics.claimed_coverage, metrics.inspected_coverage)
    text = (f"The plan claims {claimed} of the {metrics.n_patches} patches are seen by at "
            f"least {metrics.gamma} viewpoint(s); flown, at the true poses, the claim is "
            f"{pct(metrics.flown_claimed_coverage)}; the images inspected {inspected} of them "
            f"(shown unoccluded in at least {metrics.gamma} image(s) at a GSD of at most "
            f"{ins['gsd_limit_mm']:.3g} mm/px and an incidence of at most "
            f"{ins['max_incidence_deg']:g}\N{DEGREE SIGN}).")
    short = metrics.inspected_coverage < metrics.claimed_coverage
    return text, "short" if short else ""


def _chain(metrics: MetricsRecord) -> str:
    """The claimed -> flown -> inspected -> realised table and the verdict on its links."""
    ins = metrics.inspection
    chain, lost = ins["chain"], ins["lost"]
    n = metrics.n_patches or 1
    steps = [("claimed", "claimed by the plan", chain["claimed"]),
             ("flown", "and seen by the flown views (planner's model, true poses)",
              chain["flown"]),
             ("inspected", "and inspected in the images", chain["inspected"]),
             ("realised", "and reconstructed", chain["realised"])]
    cells = "".join(f"<tr><th class=l>{escape(label)}</th><td>{'n/a' if count is None else count}"
                    f"</td><td>{'n/a' if count is None else pct(count / n)}</td></tr>"
                    for _, label, count in steps)
    table = ("<table><tr><th class=l>patches</th><th>count</th><th>of all</th></tr>"
             f"{cells}</table>")
    parts = [f"{lost[key]} {escape(name)} ({escape(why)})" for key, name, why in LINKS
             if lost.get(key)]
    if parts:
        worst = max((k for k, _, _ in LINKS if lost.get(k)), key=lambda k: lost[k])
        name = next(label for k, label, _ in LINKS if k == worst)
        verdict = (f"Of the {chain['claimed']} claimed patches, " + "; ".join(parts)
                   + f". The link that lost the most: <b>{escape(name)}</b>.")
    else:
        verdict = "Every claimed patch survived every link measured."
    missing = [label for key, label, _ in LINKS if lost.get(key) is None]
    if missing:
        verdict += f" Not measured: {escape(', '.join(missing))}"
        verdict += f" ({escape(ins['note'])})." if ins.get("note") else "."
    return (f'<h2>Claimed \N{RIGHTWARDS ARROW} flown \N{RIGHTWARDS ARROW} inspected '
            f'\N{RIGHTWARDS ARROW} realised</h2>{table}<p id="verdict">{verdict}</p>')


def _cards(metrics: MetricsRecord) -> str:
    acc = metrics.accuracy_m
    pose = metrics.pose_error
    items = [
        (pct(metrics.claimed_coverage), f"claimed coverage (\N{GREATER-THAN OR EQUAL TO} "
         f"{metrics.gamma} views)"),
        *(((pct(metrics.flown_claimed_coverage), "flown claimed coverage"),)
          if metrics.flown_claimed_coverage is not None else ()),
        *(((pct(metrics.inspected_coverage), "inspected coverage (images)"),)
          if metrics.inspected_coverage is not None else ()),
        (pct(metrics.realised_coverage), "realised coverage (patches)"),
        (pct(metrics.completeness), "completeness (surface)"),
        (pct(metrics.precision), "precision"),
        (pct(metrics.f_score), "F-score"),
        (length(acc.get("median")), f"accuracy median (p90 {length(acc.get('p90'))})"),
        (f"{metrics.registered_images} / {metrics.n_images}", "images registered"),
        (length(pose["position_m"]["median"]), "camera position error (median)"),
    ]
    return '<div class="cards">' + "".join(
        f'<div class="card"><b>{escape(v)}</b><span>{escape(k)}</span></div>' for v, k in items) + \
        "</div>"


def _confusion_table(metrics: MetricsRecord) -> str:
    t = metrics.patch_table
    return (
        "<table><tr><th></th><th>realised</th><th>not realised</th><th>total</th></tr>"
        f"<tr><th class=l>claimed</th><td>{t['claimed_and_realised']}</td>"
        f"<td style='background:#fdecea;font-weight:600'>{t['claimed_not_realised']}</td>"
        f"<td>{t['claimed']}</td></tr>"
        f"<tr><th class=l>not claimed</th><td>{t['realised_not_claimed']}</td>"
        f"<td>{t['neither']}</td><td>{metrics.n_patches - t['claimed']}</td></tr>"
        f"<tr><th class=l>total</th><td>{t['realised']}</td>"
        f"<td>{metrics.n_patches - t['realised']}</td><td>{metrics.n_patches}</td></tr>"
        "</table>")


def _patch_table(data: ReportData) -> str:
    rows = [r for r in data.rows if r["claimed"]]
    rows.sort(key=lambda r: (np.nan_to_num(r["realised_share"], nan=-1.0), r["patch_id"]))
    rows = rows[:WORST_ROWS]
    head = ("<table><tr><th>patch</th><th>centroid x, y, z (m)</th><th>area (m²)</th>"
            "<th>claimed views</th><th>realised share</th><th>realised</th>"
            "<th>observing images</th></tr>")
    body = []
    for r in rows:
        cls = "" if r["realised"] else " class=bad"
        obs = "" if r["observing_images"] is None else r["observing_images"]
        body.append(
            f"<tr{cls}><td>{r['patch_id']}</td><td>{r['centroid_x']:.3f}, "
            f"{r['centroid_y']:.3f}, {r['centroid_z']:.3f}</td><td>{r['area_m2']:.4f}</td>"
            f"<td>{r['claimed_views']}</td><td>{pct(r['realised_share'])}</td>"
            f"<td>{'yes' if r['realised'] else 'no'}</td><td>{obs}</td></tr>")
    return head + "".join(body) + "</table>"


def _failures(data: ReportData) -> str:
    m = data.metrics
    parts = []
    missed = m.flight_summary["missed"]
    skipped = m.flight_summary["skipped"]
    if data.captures is None:
        parts.append("<p>No flight record (captures.json) was found: capture failures and "
                     "camera pose errors are not reported.</p>")
    else:
        parts.append(f"<p>{len(missed)} missed capture(s), {len(skipped)} skipped "
                     "viewpoint(s).</p>")
        if missed or skipped:
            parts.append("<table><tr><th>viewpoint</th><th class=l>what</th>"
                         "<th class=l>reason</th></tr>" + "".join(
                             f"<tr><td>{escape(x.get('viewpoint_id'))}</td><td class=l>{what}</td>"
                             f"<td class=l>{escape(x.get('reason'))}</td></tr>"
                             for what, items in (("missed", missed), ("skipped", skipped))
                             for x in items) + "</table>")
    unregistered = [im for im in m.images if not im["registered"]]
    parts.append(f"<p>{len(unregistered)} of {m.n_images} image(s) not registered.</p>")
    thumbs = []
    cameras = {Path(c.image).name: c.camera for c in data.captures.captures
               if c.camera} if data.captures is not None else {}
    for im in unregistered[:60]:
        b64, why = None, ""
        if data.flight_dir is not None and im.get("image"):
            path = Path(data.flight_dir) / im["image"]
            if not path.is_file():
                path = Path(data.flight_dir) / "images" / Path(im["image"]).name
            if path.is_file():
                b64 = thumbnail(path)
                why = _why_unregistered(path, cameras.get(path.name))
        label = escape(Path(str(im["image"])).name)
        if b64:
            thumbs.append(f'<figure><img alt="unregistered {label}" '
                          f'src="data:image/jpeg;base64,{b64}"><figcaption>{label}'
                          f"{escape(why)}</figcaption></figure>")
        else:
            thumbs.append(f"<figure><figcaption>{label} (image not found)</figcaption></figure>")
    if thumbs:
        parts.append('<div class="thumbs">' + "".join(thumbs) + "</div>")
    if len(unregistered) > 60:
        parts.append(f"<p class=note>... and {len(unregistered) - 60} more.</p>")
    return "".join(parts)


def _sorties_table(data: ReportData) -> str:
    """The sorties flown (captures.json's summary): their count, total flight time and path
    length, and per sortie its viewpoints, captures, length, estimated and flown time and
    the battery it used. Empty without a flight record of them."""
    summary = data.captures.summary if data.captures is not None else {}
    sorties = summary.get("sorties") or []
    if not sorties:
        return ""
    settings = data.captures.settings or {}
    endurance = settings.get("endurance_min")
    battery = (f"one battery: {endurance:g} min, {pct(settings.get('battery_reserve'), 0)} "
               f"kept in reserve" if endurance else "no battery limit")
    total_m = sum(float(x["length_m"]) for x in sorties)
    text = (f"Flown in {len(sorties)} sortie{'s' if len(sorties) > 1 else ''} ({battery}): "
            f"{float(summary.get('flight_time_s', 0.0)) / 60:.1f} min in the air, path "
            f"{length(total_m)}.")
    rows = "".join(
        f"<tr><td>{k}</td><td>{x['n_viewpoints']}</td><td>{x['n_captured']}</td>"
        f"<td>{length(x['length_m'])}</td><td>{_minutes(x['est_time_s'])}</td>"
        f"<td>{_minutes(x['flight_time_s'])}</td><td>{pct(x['battery_used'], 0)}</td></tr>"
        for k, x in enumerate(sorties, start=1))
    return (f'<p class=note id="sorties">{escape(text)}</p><table><tr><th>sortie</th>'
            "<th>viewpoints</th><th>captured</th><th>path</th><th>estimated</th>"
            f"<th>flown</th><th>battery used</th></tr>{rows}</table>")


def _conditions_section(data: ReportData) -> str:
    """The photometric conditions flown in (captures.json's "conditions"), what the camera
    made of them (exposure gain, motion blur, clipped highlights per capture) and two sample
    images (the first capture and the one with the most blur). Empty without a record."""
    if data.captures is None or not data.captures.conditions:
        return ""
    c = data.captures.conditions
    sun = ("the renderer's fixed sun" if c.get("sun_azimuth_deg") is None else
           f"sun at azimuth {c['sun_azimuth_deg']:.0f}°, elevation {c['sun_elevation_deg']:.0f}°")
    image = ("PNG" if c.get("image_format") == "png" else f"JPEG quality {c.get('jpeg_quality')}")
    text = (f"Conditions: {c.get('preset')}, capture mode {c.get('capture_mode')}: {sun}, "
            f"ambient {c.get('ambient')}, diffuse {c.get('diffuse')}, shadows "
            f"{'on' if c.get('shadows') else 'off'}; surface contrast × "
            f"{c.get('surface_contrast')}; {c.get('exposure')} exposure at {c.get('ev')} EV, "
            f"shutter {c.get('shutter_s'):g} s, rolling shutter {c.get('rolling_row_time_s'):g} "
            f"s a row, ISO {c.get('iso'):g}, vignetting {c.get('vignetting')}; {image}.")
    captures = [x for x in data.captures.captures if x.camera]
    if captures:
        blur = np.array([x.camera.get("blur_px", 0.0) for x in captures])
        clipped = np.array([x.camera.get("clipped_high", 0.0) for x in captures])
        text += (f" Motion blur median {np.median(blur):.2f} px, max {blur.max():.2f} px; "
                 f"highlights clipped in {pct(float(np.mean(clipped > 0.01)), 0)} of the images "
                 f"(over 1 % of their pixels).")
    figures = []
    if captures and data.flight_dir is not None:
        picks = {0: "first capture", int(np.argmax(blur)): "most motion blur"}
        for k, label in picks.items():
            b64 = thumbnail(Path(data.flight_dir) / captures[k].image)
            if b64:
                name = escape(Path(captures[k].image).name)
                figures.append(f'<figure><img alt="sample {name}" src="data:image/jpeg;'
                               f'base64,{b64}"><figcaption>{name}: {label}</figcaption>'
                               "</figure>")
    return (f'<h3>Conditions</h3><p class=note id="conditions">{escape(text)}</p>'
            + ('<div class="thumbs">' + "".join(figures) + "</div>" if figures else ""))


BLURRED_PX = 2.0  # motion blur that costs SIFT its fine scales
CLIPPED_SHARE = 0.2  # a fifth of the pixels blown out or black: exposure
FEW_KEYPOINTS_PER_MP = 500  # SIFT at OpenCV's defaults (a painted wall's texture: ~200)


def _why_unregistered(path: Path, camera: dict | None) -> str:
    """What an unregistered image shows (its motion blur and clipped share, from the
    flight's record, and its SIFT keypoints per megapixel) and the likely cause: motion
    blur, exposure or texture (thresholds BLURRED_PX, CLIPPED_SHARE, FEW_KEYPOINTS_PER_MP)."""
    import cv2

    from vpsim.scene.materials import contrast_stats

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return ""
    keypoints = contrast_stats(np.ascontiguousarray(image[:, :, ::-1]))["sift_per_mp"]
    camera = camera or {}
    blur = float(camera.get("blur_px", 0.0))
    clipped = max(float(camera.get("clipped_high", 0.0)), float(camera.get("clipped_low", 0.0)))
    causes = [cause for cause, hit in (("motion blur", blur >= BLURRED_PX),
                                       ("exposure", clipped >= CLIPPED_SHARE),
                                       ("texture", keypoints < FEW_KEYPOINTS_PER_MP)) if hit]
    return (f": blur {blur:.1f} px, clipped {pct(clipped, 0)}, {keypoints:.0f} SIFT "
            f"keypoints/MP; likely {' and '.join(causes) if causes else 'the view itself'}")


def _minutes(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds / 60:.1f} min"


def _gsd_note(gsd: dict | None) -> str:
    """One paragraph on the GSD the plan achieves per patch (plan.json's "gsd")."""
    achieved = (gsd or {}).get("achieved_mm") or {}
    if achieved.get("median") is None:
        return ""
    along = gsd.get("along_slope_mm") or {}
    text = (f"Achieved GSD per patch (the finest selected viewpoint seeing it, distance / "
            f"focal length): median {achieved['median']:.3g} mm/px, p90 "
            f"{achieved['p90']:.3g} mm/px; along the slope of slanted patches median "
            f"{along.get('median', float('nan')):.3g}, p90 {along.get('p90', float('nan')):.3g}"
            " mm/px.")
    if gsd.get("asked_mm") is not None:
        text += (f" Asked for {gsd['asked_mm']:g} mm/px (stand-off at most "
                 f"{length(gsd['stand_off_m'])}): {pct(gsd['share_meeting_asked'])} of the "
                 "patches reach it.")
    return f'<p class=note id="gsd">{escape(text)}</p>'


def _surface_note(surface: dict, n_patches: int) -> str:
    """One paragraph on the surface to cover: how the patches were made and what of the mesh
    can never be seen from outside (vpsim.scene.stage.Scene.surface_summary, through plan.json)."""
    text = f"The surface to cover: {n_patches} patches"
    distance = (surface.get("distance_to_target_m") or {}).get("median")
    if surface.get("path") == "proxy":
        text += (" on a closed proxy of the mesh's outer surface (the mesh is not a clean "
                 "surface: part soup, open or intersecting parts)")
        if distance is not None:
            text += f", a median {length(distance)} off the mesh"
    text += "."
    hidden = surface.get("hidden_faces") or 0
    if hidden:
        total = surface.get("target_faces")
        share = f" of {total}" if total else ""
        text += (f" {hidden}{share} faces of the mesh ({surface.get('hidden_area_m2', 0):.4g} "
                 "m²) can never be seen from outside and are not patches: "
                 f"{surface.get('hidden_enclosed_faces', 0)} enclosed (inside another part or "
                 f"a sealed cavity), {surface.get('hidden_below_ground_faces', 0)} below the "
                 "ground. Coverage figures are over the patches.")
    return f'<p class=note id="surface">{escape(text)}</p>'


def render_html(data: ReportData) -> str:
    m = data.metrics
    title = f"vpsim evaluation: {m.scene or 'target'}"
    body = [f"<h1>{escape(title)}</h1>",
            f"<p class=sub>plan method {escape(m.method)}, \N{GREEK SMALL LETTER GAMMA} = "
            f"{m.gamma}, {m.n_patches} patches, \N{GREEK SMALL LETTER TAU} = "
            f"{length(m.tau_m)} ({escape(m.tau_definition)})</p>"]
    if m.surface:
        body.append(_surface_note(m.surface, m.n_patches))
    if m.failure:
        body.append(f'<div class="failure" id="failure">The reconstruction failed: '
                    f"{escape(m.failure)}. Nothing of the claimed coverage is realised "
                    "(realised coverage 0 %).</div>")
    text, cls = headline(m)
    inspection = inspection_headline(m)
    if inspection is not None and m.inspection["headline"] == "inspection":
        body.append(f'<div class="headline {inspection[1]}" id="headline">{inspection[0]}'
                    f'</div><p id="reconstruction-headline">{text}</p>')
    else:
        body.append(f'<div class="headline {cls}" id="headline">{text}</div>')
    body.append(_cards(m))
    if m.inspection:
        body.append(_chain(m))
    body.append("<h2>Claimed vs realised</h2>" + _confusion_table(m))
    ids = list(m.claimed_not_realised_ids or [])
    if ids:
        shown = ", ".join(str(i) for i in ids[:80])
        more = f" and {len(ids) - 80} more" if len(ids) > 80 else ""
        body.append(f"<p>Claimed but not realised: patches {shown}{more} "
                    "(ids as in patches.ply and patches.csv).</p>")
    figures = heat_maps(data)
    body.append(img_tag(figures["claimed"], "claimed views per patch"))
    body.append(img_tag(figures["realised"], "realised share per patch"))
    body.append(img_tag(figures["gap"], "claimed but not realised"))
    body.append(f"<h2>Worst claimed patches (lowest realised share, {WORST_ROWS} shown)</h2>"
                "<p class=note>All patches are in patches.csv beside this report.</p>"
                + _patch_table(data))
    body.append("<h2>Reconstruction quality</h2>")
    hist = histograms(data)
    if hist:
        body.append(img_tag(hist, "accuracy and pose error histograms"))
    body.append(img_tag(curve_figure(data), "precision completeness F-score vs tau"))
    pts = m.points
    body.append(
        f"<p class=note>{pts['loaded']} points loaded"
        + (f" (subsampled to {pts['used']})" if pts.get("subsampled_to") else "")
        + f"; cropped {pts['cropped_outside_bbox']} outside the target's bounding box + "
        f"\N{GREEK SMALL LETTER TAU} and {pts['cropped_ground']} ground points (below z = "
        f"\N{GREEK SMALL LETTER TAU}, farther than \N{GREEK SMALL LETTER TAU} from the target); "
        f"{pts['kept']} kept. Completeness from {m.surface_samples['count']} surface samples "
        f"({length(m.surface_samples['mean_spacing_m'])} apart on average).</p>")
    body.append("<h2>Viewpoints and route</h2>" + _gsd_note(data.plan_gsd))
    route = route_figure(data)
    body.append(img_tag(route, "viewpoints and route") if route else "<p>No viewpoints.</p>")
    body.append(_sorties_table(data))
    body.append(_conditions_section(data))
    graph_fig = view_graph_figure(data)
    if graph_fig:
        body.append("<h3>View graph</h3><p class=note>Views joined when they share enough "
                    "patches at a usable triangulation angle; structure from motion needs "
                    "one connected graph.</p>" + img_tag(graph_fig, "view graph"))
    body.append("<h2>What failed</h2>" + _failures(data))
    page = (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>{escape(title)}"
            f"</title><style>{CSS}</style></head><body><main>{''.join(body)}</main></body>"
            "</html>\n")
    return page


def write_report(path: Path, data: ReportData) -> Path:
    """Write the report page atomically; return its path."""
    return artifacts.write_bytes(Path(path), render_html(data).encode("utf-8"))
