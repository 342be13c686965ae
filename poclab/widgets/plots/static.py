"""Static matplotlib figures: the fallback for every interactive view, and what a repository preview shows.

Each function returns a :class:`matplotlib.figure.Figure` built without pyplot (no global figure state, nothing left
open), or draws into a given ``ax``. The interactive :class:`~poclab.widgets.viewers.slice_viewer.SliceViewer` renders
through :func:`draw_sdf_slice` too, so the widget and its fallback always agree.

Conventions (``docs/conventions.md``): grids are indexed [x, y, z] over the cube [-1, 1]^3, +y is up, negative is
inside. Slices are drawn with +y (or +z for a y-slice) pointing up the page.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure

from poclab.errors import MaskError, SDFError
from poclab.widgets.viewers.buffers import mesh_arrays

AXIS_NAMES = ("x", "y", "z")
# For a slice across axis a: (horizontal, vertical) grid axes of the picture, chosen so +y points up when it can.
PLANE_AXES = {0: (2, 1), 1: (0, 2), 2: (0, 1)}
SDF_COLORMAP = "RdBu"  # red inside (negative), blue outside (positive), white at the surface
KNOWN_COLOR = "#4c72b0"
MASKED_COLOR = "#f28e2b"


def check_sdf_grid(sdf: np.ndarray) -> np.ndarray:
    """``sdf`` as a float array of shape (N, N, N) with finite values, else SDFError."""
    grid = np.asarray(sdf, dtype=np.float64)
    if grid.ndim != 3 or not (grid.shape[0] == grid.shape[1] == grid.shape[2]):
        raise SDFError(f"expected an (N, N, N) SDF grid, got shape {grid.shape}; pass one shape's grid")
    if not np.all(np.isfinite(grid)):
        raise SDFError("SDF grid contains NaN or infinite values; recompute it from the mesh")
    return grid


def sdf_slice(sdf: np.ndarray, axis: int, index: int) -> np.ndarray:
    """The 2D slice of ``sdf`` across ``axis`` at ``index``, as (vertical, horizontal) rows for ``imshow``."""
    grid = check_sdf_grid(sdf)
    if axis not in PLANE_AXES:
        raise SDFError(f"slice axis must be 0 (x), 1 (y) or 2 (z), got {axis!r}")
    if not 0 <= index < grid.shape[axis]:
        raise SDFError(f"slice index {index} is outside 0..{grid.shape[axis] - 1}")
    plane = np.take(grid, index, axis=axis)  # remaining axes in increasing order
    horizontal, vertical = PLANE_AXES[axis]
    remaining = [a for a in range(3) if a != axis]
    return plane.transpose(remaining.index(vertical), remaining.index(horizontal))


def draw_sdf_slice(
    ax: Axes,
    sdf: np.ndarray,
    axis: int = 2,
    index: int | None = None,
    *,
    level: float = 0.0,
    tiles_per_axis: int | None = None,
    highlight_tile: tuple[int, int, int] | None = None,
    colorbar: bool = True,
) -> None:
    """Draw one slice of an SDF into ``ax``: a diverging colour map centred on ``level`` and its contour in black.

    Args:
        sdf: (N, N, N) grid over [-1, 1]^3, indexed [x, y, z].
        axis: 0, 1 or 2, the axis the slice cuts across; index: sample index along it (default: the middle).
        level: the iso-level drawn as a contour (0 is the surface).
        tiles_per_axis: if given, tile borders are drawn as grey lines; highlight_tile (i, j, k) gets a frame
            when the slice passes through it.
    """
    grid = check_sdf_grid(sdf)
    n = grid.shape[0]
    index = n // 2 if index is None else int(index)
    image = sdf_slice(grid, axis, index)
    limit = max(float(np.abs(grid - level).max()), 1e-6)
    norm = TwoSlopeNorm(vcenter=level, vmin=level - limit, vmax=level + limit)
    shown = ax.imshow(image, origin="lower", extent=(-1, 1, -1, 1), cmap=SDF_COLORMAP, norm=norm)
    centres = -1.0 + (2.0 * np.arange(n) + 1.0) / n
    if image.min() < level < image.max():  # matplotlib warns on a level outside the data
        ax.contour(centres, centres, image, levels=[level], colors="black", linewidths=1.2)
    horizontal, vertical = PLANE_AXES[axis]
    if tiles_per_axis:
        for edge in np.linspace(-1, 1, tiles_per_axis + 1)[1:-1]:
            ax.axhline(edge, color="0.4", lw=0.6)
            ax.axvline(edge, color="0.4", lw=0.6)
        if highlight_tile is not None and index * tiles_per_axis // n == highlight_tile[axis]:
            side = 2.0 / tiles_per_axis
            x0, y0 = -1 + highlight_tile[horizontal] * side, -1 + highlight_tile[vertical] * side
            ax.add_patch(_rectangle((x0, y0), side))
    position = centres[index]
    ax.set_title(f"{AXIS_NAMES[axis]} = {position:+.3f} (index {index}), contour at {level:g}", fontsize=9)
    ax.set_xlabel(AXIS_NAMES[horizontal])
    ax.set_ylabel(AXIS_NAMES[vertical])
    if colorbar:
        ax.figure.colorbar(shown, ax=ax, shrink=0.8, label="signed distance")


def _rectangle(corner: tuple[float, float], side: float):
    from matplotlib.patches import Rectangle

    return Rectangle(corner, side, side, fill=False, edgecolor="#2ca02c", linewidth=2.0)


def plot_sdf_slice(sdf: np.ndarray, axis: int = 2, index: int | None = None, **options) -> Figure:
    """A figure with one SDF slice (see :func:`draw_sdf_slice` for the arguments)."""
    fig = Figure(figsize=(4.6, 3.8), layout="constrained")
    draw_sdf_slice(fig.add_subplot(), sdf, axis, index, **options)
    return fig


def plot_sdf_slices(sdf: np.ndarray, *, level: float = 0.0, tiles_per_axis: int | None = None) -> Figure:
    """The three middle slices (across x, y and z) side by side."""
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    for axis, ax in enumerate(fig.subplots(1, 3)):
        draw_sdf_slice(ax, sdf, axis, level=level, tiles_per_axis=tiles_per_axis, colorbar=axis == 2)
    return fig


def _axes_3d(fig: Figure, position=111):
    ax = fig.add_subplot(position, projection="3d")
    ax.view_init(elev=20, azim=-60, vertical_axis="y")
    ax.set(xlim=(-1, 1), ylim=(-1, 1), zlim=(-1, 1), xlabel="x", ylabel="y", zlabel="z")
    ax.set_box_aspect((1, 1, 1))
    return ax


def draw_mesh(ax, mesh, color: str = "#8fa8c8") -> None:
    """Draw a triangle mesh (Trimesh or ``(vertices, faces)`` in cube units) into a 3D ``ax``, shaded by normals."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    vertices, faces, _ = mesh_arrays(mesh)
    if len(faces) == 0:
        return
    triangles = vertices[faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    light = np.array([0.4, 0.8, 0.45]) / np.linalg.norm([0.4, 0.8, 0.45])
    # Two-sided lighting: open meshes and inconsistent orientation still read as surfaces.
    shade = 0.35 + 0.65 * np.abs(normals @ light)
    base = np.array([int(color[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    ax.add_collection3d(Poly3DCollection(triangles, facecolors=shade[:, None] * base, edgecolor="none"))


def plot_mesh(mesh, title: str = "", color: str = "#8fa8c8") -> Figure:
    """A figure with one shaded mesh in the cube, +y up."""
    fig = Figure(figsize=(4, 4), layout="constrained")
    ax = _axes_3d(fig)
    draw_mesh(ax, mesh, color)
    ax.set_title(title, fontsize=9)
    return fig


def draw_tile_mask(ax, mask: np.ndarray, title: str = "") -> None:
    """Draw a (T^3,) tile mask (1 = masked/unknown, 0 = known, token order) as a 3D grid of cubes into ``ax``.

    Known tiles are solid blue, masked tiles faint orange, so the given part stands out.
    """
    flags = np.asarray(mask).reshape(-1)
    t = round(len(flags) ** (1 / 3))
    if t**3 != len(flags) or not np.isin(flags, (0, 1)).all():
        raise MaskError(f"expected a 0/1 mask over T^3 tiles, got {len(flags)} values; pass one mask in token order")
    masked = flags.reshape(t, t, t).astype(bool)
    colors = np.empty((t, t, t, 4))
    colors[~masked] = (*_rgb(KNOWN_COLOR), 0.9)
    colors[masked] = (*_rgb(MASKED_COLOR), 0.12)
    edges = np.linspace(-1, 1, t + 1)
    x, y, z = np.meshgrid(edges, edges, edges, indexing="ij")
    ax.voxels(x, y, z, np.ones((t, t, t), bool), facecolors=colors, edgecolor=(0, 0, 0, 0.25), linewidth=0.4)
    ax.set_title(title or f"{int((~masked).sum())} of {t**3} tiles given", fontsize=9)


def _rgb(color: str) -> tuple[float, float, float]:
    return tuple(int(color[i : i + 2], 16) / 255 for i in (1, 3, 5))


def plot_tile_mask(mask: np.ndarray, partial_mesh=None, title: str = "") -> Figure:
    """The tile mask as cubes and, if given, the partial surface it leaves beside it."""
    fig = Figure(figsize=(8 if partial_mesh is not None else 4, 4), layout="constrained")
    draw_tile_mask(_axes_3d(fig, 121 if partial_mesh is not None else 111), mask, title)
    if partial_mesh is not None:
        ax = _axes_3d(fig, 122)
        draw_mesh(ax, partial_mesh)
        ax.set_title("the partial shape the model sees", fontsize=9)
    return fig


def plot_tile_samples(points: np.ndarray, values: np.ndarray, title: str = "") -> Figure:
    """The samples of one tile as a 3D scatter: (M, 3) cube positions coloured by their (M,) SDF values."""
    fig = Figure(figsize=(4.6, 4), layout="constrained")
    ax = _axes_3d(fig)
    lo, hi = points.min(axis=0), points.max(axis=0)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
    limit = max(float(np.abs(values).max()), 1e-6)
    shown = ax.scatter(*points.T, c=values, cmap=SDF_COLORMAP, norm=TwoSlopeNorm(0.0, -limit, limit), s=6)
    fig.colorbar(shown, ax=ax, shrink=0.7, label="signed distance")
    ax.set_title(title, fontsize=9)
    return fig
