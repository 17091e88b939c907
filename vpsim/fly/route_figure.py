"""Route figures: top and side views of a route over the target (route.png, and the evaluation
report's route figure)."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from vpsim.core import artifacts
from vpsim.fly.route import Route


@dataclass(frozen=True)
class RouteDrawing:
    """What a route figure shows: the target's ``triangles`` (T, 3, 3) m, the ``viewpoints``
    (V, 3) m with their unit ``directions`` (V, 3), the route's ``legs`` (polylines (K_i, 3)
    m) with their ``straight`` flags, the ``takeoff`` point (3,) m (None: none), the
    visiting ``order`` (indices into ``viewpoints``, numbered from 1; empty: no numbers), the
    ``unreachable`` viewpoints (indices), the ``title`` and each leg's sortie
    (``leg_sorties``, empty: one sortie)."""

    triangles: np.ndarray
    viewpoints: np.ndarray
    directions: np.ndarray
    legs: list[np.ndarray]
    straight: list[bool]
    takeoff: np.ndarray | None
    order: np.ndarray
    unreachable: np.ndarray
    title: str
    leg_sorties: list[int] = field(default_factory=list)


def draw_route(drawing: RouteDrawing):
    """A matplotlib Figure (on its own Agg canvas) of ``drawing``: a top view (x, y) and a
    side view (x, z), the target's triangles as a light silhouette, viewpoints with short
    viewing-direction arrows and their visiting numbers, straight legs in blue and detoured
    legs in orange (with several sorties: each sortie in its colour, detours thicker), the
    take-off point as a green triangle, unreachable viewpoints as red crosses."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    everything = np.vstack([drawing.triangles.reshape(-1, 3), drawing.viewpoints]
                           + ([drawing.takeoff[None]] if drawing.takeoff is not None else [])
                           + list(drawing.legs))
    arrow = 0.04 * float(np.linalg.norm(np.ptp(everything, axis=0)))
    fig = Figure(figsize=(14, 7), dpi=110)
    FigureCanvasAgg(fig)
    for panel, (ax_i, ax_j, name) in enumerate(((0, 1, "top view (x, y)"),
                                                (0, 2, "side view (x, z)"))):
        ax = fig.add_subplot(1, 2, panel + 1)
        _route_panel(ax, drawing, (ax_i, ax_j), arrow)
        ax.set_title(name)
        if panel == 0 and ax.get_legend_handles_labels()[0]:  # nothing labelled: no legend
            ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(drawing.title)
    fig.tight_layout()
    return fig


def _route_panel(ax, drawing: RouteDrawing, axes: tuple[int, int], arrow: float) -> None:
    """One panel of :func:`draw_route`: the projection onto the world ``axes`` (i, j)."""
    from matplotlib import colormaps
    from matplotlib.collections import PolyCollection

    ax_i, ax_j = axes
    viewpoints, directions = drawing.viewpoints, drawing.directions
    ax.add_collection(PolyCollection(drawing.triangles[:, :, [ax_i, ax_j]], facecolors="0.82",
                                     edgecolors="0.72", linewidths=0.1, zorder=1))
    sorties = drawing.leg_sorties if len(set(drawing.leg_sorties)) > 1 else []
    palette = colormaps.get_cmap("tab10")
    for k, (leg, is_straight) in enumerate(zip(drawing.legs, drawing.straight, strict=True)):
        color = palette(sorties[k] % 10) if sorties else (
            "tab:blue" if is_straight else "tab:orange")
        ax.plot(leg[:, ax_i], leg[:, ax_j], color=color,
                linewidth=1.6 if not is_straight else 1.0, zorder=2)
    ax.quiver(viewpoints[:, ax_i], viewpoints[:, ax_j], arrow * directions[:, ax_i],
              arrow * directions[:, ax_j], angles="xy", scale_units="xy", scale=1.0,
              color="tab:purple", width=0.003, zorder=3)
    ax.scatter(viewpoints[:, ax_i], viewpoints[:, ax_j], s=14, color="k", zorder=4)
    for k, v in enumerate(drawing.order):
        ax.annotate(str(k + 1), viewpoints[int(v), [ax_i, ax_j]], xytext=(3, 3),
                    textcoords="offset points", fontsize=7, zorder=5)
    if len(drawing.unreachable):
        bad = viewpoints[drawing.unreachable]
        ax.scatter(bad[:, ax_i], bad[:, ax_j], marker="x", s=40, color="red", zorder=5,
                   label="unreachable")
    if drawing.takeoff is not None:
        ax.scatter([drawing.takeoff[ax_i]], [drawing.takeoff[ax_j]], marker="^", s=90,
                   color="tab:green", edgecolors="k", zorder=6, label="take-off")
    if sorties:
        for number in sorted(set(sorties)):
            ax.plot([], [], color=palette(number % 10), label=f"sortie {number + 1}")
    elif drawing.legs:
        ax.plot([], [], color="tab:blue", label="straight leg")
        ax.plot([], [], color="tab:orange", label="detour")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("xyz"[ax_i] + " (m)")
    ax.set_ylabel("xyz"[ax_j] + " (m)")
    ax.grid(True, linewidth=0.3)


def route_figure(route: Route, target: trimesh.Trimesh, viewpoints: np.ndarray,
                 directions: np.ndarray, path: Path) -> Path:
    """Write :func:`draw_route`'s PNG of ``route`` over ``target`` to ``path`` atomically;
    ``viewpoints`` (V, 3) m and ``directions`` (V, 3) are those ``route.order`` indexes."""
    sorties = route.sorties()
    fig = draw_route(RouteDrawing(
        np.asarray(target.triangles), np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3),
        np.asarray(directions, dtype=np.float64).reshape(-1, 3), list(route.legs),
        list(route.straight), route.takeoff, route.order, route.unreachable,
        f"route: {len(route.order)} viewpoints, {route.length_m:.1f} m, "
        f"~{route.est_time_s:.0f} s, {sum(not s for s in route.straight)} detours"
        + (f", {len(sorties)} sorties" if len(sorties) > 1 else ""),
        [k for k, x in enumerate(sorties) for _ in x.legs]))
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return artifacts.write_bytes(Path(path), buffer.getvalue())
