"""Headless pictures of a registration (matplotlib, Agg): scan, template, colour-coded correspondences.

Open3D's offscreen renderer needs a GPU or is very slow on a CPU-only machine; matplotlib's 3-D
scatter is enough to see whether the map is right (colours flow smoothly and land on the same body
parts on both sides).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["correspondence_colours", "render_scan_registration"]


def correspondence_colours(vertices: np.ndarray) -> np.ndarray:
    """(n, 3) RGB in [0, 1]: each vertex's position in its bounding box, a smooth colour code."""
    lo, hi = vertices.min(0), vertices.max(0)
    return np.clip((vertices - lo) / np.maximum(hi - lo, 1e-12), 0, 1) * 0.85 + 0.1


def _panel(ax, points, colours, title, up_axis: int, size: float):
    depth_axis = 2 if up_axis == 1 else 1
    ax.scatter(points[:, 0], points[:, depth_axis], points[:, up_axis], c=colours, s=size, linewidths=0, depthshade=False)
    ax.set_title(title, fontsize=10)
    ax.set_axis_off()
    centre = 0.5 * (points.max(0) + points.min(0))
    half = 0.5 * float(np.max(points.max(0) - points.min(0)))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[depth_axis] - half, centre[depth_axis] + half)
    ax.set_zlim(centre[up_axis] - half, centre[up_axis] + half)
    ax.view_init(elev=8, azim=-90)
    ax.set_box_aspect((1, 1, 1), zoom=1.5)


def render_scan_registration(
    path: str | os.PathLike,
    scan_points: np.ndarray,
    template_vertices: np.ndarray,
    deformed_template_vertices: np.ndarray,
    *,
    up_axis: int = 1,
    max_points: int = 20000,
    seed: int = 0,
) -> Path:
    """Write a PNG with three views: the scan, the template coloured by position, and the deformed
    template (same colours) on the scan. Written atomically; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    scan = scan_points if len(scan_points) <= max_points else scan_points[rng.choice(len(scan_points), max_points, replace=False)]
    colours = correspondence_colours(template_vertices)
    fig = plt.figure(figsize=(12, 5.5), dpi=110)
    _panel(fig.add_subplot(1, 3, 1, projection="3d"), scan, np.full((len(scan), 3), 0.45), f"scan ({len(scan_points)} points)", up_axis, 0.6)
    _panel(fig.add_subplot(1, 3, 2, projection="3d"), template_vertices, colours, f"template ({len(template_vertices)} vertices)", up_axis, 1.5)
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    _panel(ax, deformed_template_vertices, colours, "template registered onto the scan", up_axis, 1.5)
    depth_axis = 2 if up_axis == 1 else 1
    ax.scatter(scan[:, 0], scan[:, depth_axis], scan[:, up_axis], c=[(0.8, 0.8, 0.8)], s=0.2, linewidths=0, alpha=0.5)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path
