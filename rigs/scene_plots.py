"""Drawing and writing a :class:`rigs.scene.Scene`: a PNG (matplotlib, two views) and a PLY mesh (open3d).

matplotlib (Agg) and open3d are imported inside the functions.

PNG: the scene from above (looking down the rig frame's -z, x right) and obliquely, side by side,
orthographic with equal scale on every axis.

PLY (binary, one triangle mesh with vertex colours, which any 3D viewer opens): every segment is a
thin square prism (8 vertices, 12 triangles, width ``line_width_mm``) and every point a small
octahedron centred on it (6 vertices, 8 triangles, ``point_size_mm`` from tip to tip), segments
first in scene order, then points. Text labels are not in the mesh.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from .fileio import atomic_path
from .scene import Scene

__all__ = ["plot_scene", "write_scene_ply", "save_scene", "scene_mesh_arrays", "PRISM_VERTICES", "PRISM_TRIANGLES",
           "MARKER_VERTICES", "MARKER_TRIANGLES"]

PRISM_VERTICES, PRISM_TRIANGLES = 8, 12
MARKER_VERTICES, MARKER_TRIANGLES = 6, 8


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _limits(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = scene.bounds()
    pad = 0.05 * max(float(np.max(hi - lo)), 1.0)
    return lo - pad, hi + pad


def _draw(ax, scene: Scene, lo, hi, labels: bool) -> None:
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    for group in scene.lines:
        width = 1.6 if group.name.startswith("axes") else 1.0
        ax.add_collection3d(Line3DCollection(group.segments, colors=group.colors, linewidths=width))
    for group in scene.points:
        size = 4 if group.name.startswith("target") else 6
        ax.scatter(*group.xyz.T, c=group.colors, s=size, depthshade=False, linewidths=0)
    if labels:
        for label in scene.labels:
            ax.text(*label.position, " " + label.text, fontsize=8, color="0.1")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_proj_type("ortho")
    ax.set_xlabel("x (mm)", fontsize=8)
    ax.set_ylabel("y (mm)", fontsize=8)
    ax.set_zlabel("z (mm)", fontsize=8)
    ax.tick_params(labelsize=7)


def _render_png(scene: Scene, file: Path) -> None:
    plt = _plt()
    lo, hi = _limits(scene)
    fig = plt.figure(figsize=(14, 7), dpi=110)
    views = (("from above (rig -z)", 90, -90), ("oblique", 25, -60))
    for k, (name, elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        _draw(ax, scene, lo, hi, labels=True)
        ax.view_init(elev=elev, azim=azim)
        if elev == 90:  # z points at the viewer: its ticks only clutter
            ax.set_zticks([])
            ax.set_zlabel("")
        ax.text2D(0.5, 0.98, name, transform=ax.transAxes, ha="center", fontsize=10)
    n_targets = sum(g.name.startswith("target") for g in scene.points)
    notes = [f"frustum {scene.scale_mm:g} mm along each ray", "axes x red, y green, z blue"]
    if n_targets:
        notes.append(f"target corners of {n_targets} robot poses")
    points = next((g for g in scene.points if g.name == "points"), None)
    if points is not None:
        notes.append(f"{len(points.xyz)} triangulated points (black)")
    fig.suptitle((scene.title + "\n" if scene.title else "") + "; ".join(notes), fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.96, bottom=0.04, top=0.9, wspace=0.08)
    try:
        fig.savefig(file, format="png")
    finally:
        plt.close(fig)


def plot_scene(scene: Scene, path) -> None:
    """Write the scene as a PNG of two views (atomically)."""
    with atomic_path(Path(path)) as tmp:
        _render_png(scene, tmp)


def _perpendiculars(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit u, v with (u, v, e) right-handed, for unit rows e (K, 3)."""
    helper = np.where(np.abs(e[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(helper, e)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(e, u)


def scene_mesh_arrays(scene: Scene, line_width_mm: float | None = None, point_size_mm: float | None = None):
    """The PLY mesh as arrays: ``(vertices (V, 3) mm, triangles (T, 3) int, colours (V, 3))``.

    Defaults: line width ``scale_mm / 80`` (1 mm for an 80 mm frustum), point size 2.5 line widths.
    Degenerate segments (zero length) become prisms along an arbitrary axis of zero length.
    """
    width = scene.scale_mm / 80 if line_width_mm is None else float(line_width_mm)
    size = 2.5 * width if point_size_mm is None else float(point_size_mm)
    segs, seg_colors = scene.segments()
    pts, pt_colors = scene.all_points()
    verts, tris, cols = [], [], []

    if len(segs):
        a, b = segs[:, 0], segs[:, 1]
        length = np.linalg.norm(b - a, axis=1, keepdims=True)
        e = np.where(length > 0, (b - a) / np.where(length > 0, length, 1.0), [[0.0, 0.0, 1.0]])
        u, v = _perpendiculars(e)
        r = width / np.sqrt(2.0)  # corners at 45 degrees: the prism is `width` across its flats
        angles = np.pi / 4 + np.pi / 2 * np.arange(4)
        ring = r * (np.cos(angles)[None, :, None] * u[:, None] + np.sin(angles)[None, :, None] * v[:, None])  # (K, 4, 3)
        verts.append(np.concatenate([a[:, None] + ring, b[:, None] + ring], axis=1).reshape(-1, 3))
        local = []
        for k in range(4):  # outward sides: a_k, a_k+1, b_k+1 and a_k, b_k+1, b_k (a = 0..3, b = 4..7)
            n = (k + 1) % 4
            local += [[k, n, 4 + n], [k, 4 + n, 4 + k]]
        local += [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]  # caps: -e at a, +e at b
        local = np.array(local)
        tris.append((local[None] + PRISM_VERTICES * np.arange(len(segs))[:, None, None]).reshape(-1, 3))
        cols.append(np.repeat(seg_colors, PRISM_VERTICES, axis=0))

    if len(pts):
        s = size / 2
        offsets = s * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        verts.append((pts[:, None] + offsets[None]).reshape(-1, 3))
        local = []
        for sx in (0, 1):
            for sy in (2, 3):
                for sz in (4, 5):
                    outward = ((sx == 1) + (sy == 3) + (sz == 5)) % 2 == 0  # an even number of minus signs
                    local.append([sx, sy, sz] if outward else [sx, sz, sy])
        local = np.array(local)
        base = (PRISM_VERTICES * len(segs)) + MARKER_VERTICES * np.arange(len(pts))
        tris.append((local[None] + base[:, None, None]).reshape(-1, 3))
        cols.append(np.repeat(pt_colors, MARKER_VERTICES, axis=0))

    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32), np.zeros((0, 3))
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32), np.clip(np.concatenate(cols), 0.0, 1.0)


def _write_ply(scene: Scene, file: Path, line_width_mm=None, point_size_mm=None) -> None:
    import open3d as o3d

    vertices, triangles, colors = scene_mesh_arrays(scene, line_width_mm, point_size_mm)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    mesh.vertex_colors = o3d.utility.Vector3dVector(colors)
    # open3d picks the writer by the extension: write a .ply beside the temporary file, then move it there
    ply = file.with_name(file.name + ".ply")
    try:
        if not o3d.io.write_triangle_mesh(str(ply), mesh, write_ascii=False, write_vertex_normals=False,
                                          write_vertex_colors=True, print_progress=False):
            raise OSError(f"{file}: open3d could not write the PLY mesh")
        os.replace(ply, file)
    finally:
        with contextlib.suppress(FileNotFoundError):
            ply.unlink()


def write_scene_ply(scene: Scene, path, line_width_mm: float | None = None, point_size_mm: float | None = None) -> None:
    """Write the scene as one PLY triangle mesh with vertex colours (see the module docstring), atomically."""
    with atomic_path(Path(path)) as tmp:
        _write_ply(scene, tmp, line_width_mm, point_size_mm)


def save_scene(scene: Scene, png_path, ply_path=None) -> tuple[Path, Path]:
    """Write the PNG and the PLY (default: the PNG's path with ``.ply``); neither appears unless both succeed."""
    png_path = Path(png_path)
    ply_path = png_path.with_suffix(".ply") if ply_path is None else Path(ply_path)
    with atomic_path(png_path) as png_tmp, atomic_path(ply_path) as ply_tmp:
        _render_png(scene, png_tmp)
        _write_ply(scene, ply_tmp)
    return png_path, ply_path
