"""Signed distance fields of triangle meshes on the cell-centred grid (``docs/conventions.md``), and their .npz files.

Conventions: values in cube units, negative inside, positive outside; grids are (N, N, N) float32 indexed [x, y, z]
at the cell centres of :func:`poclab.geometry.grid.grid_points`. Meshes are expected in cube coordinates already
(see :func:`poclab.geometry.mesh_io.normalize_mesh`).

Two sign methods:

``winding``
    |sdf| is the exact distance to the triangles (fcpw's vectorized BVH, or libigl's AABB tree where fcpw has no
    wheel; see :class:`MeshDistance`); the sign is negative where the generalized
    winding number w (libigl's fast winding number) has |w| > 1/2: w is about 1 inside an outward-facing closed
    mesh and about -1 inside an inward-facing one (inverted faces), so both give the same SDF; where w lies in
    [0, 1], as for any outward-facing mesh, |w| > 1/2 is w > 1/2. Magnitude and sign are computed separately, because
    libigl's one-call winding-number signed distance does not return exact magnitudes. On a watertight mesh the winding
    number is constant on every connected region of grid points farther than one voxel from the surface (two
    neighbouring such points are joined by a segment that cannot cross the surface), so it is evaluated at every
    point of that one-voxel band but only at every fourth point (per axis) of the regions beyond it; a region whose
    samples do not agree clearly (or that holds no sample) is evaluated point by point. Open meshes are evaluated at
    every point.

``shell`` (robust to open and self-intersecting meshes; akin to the paper's remeshing by voxelization, appendix C)
    With d the unsigned distance and h the shell half-width (default one voxel, 2/N), the shell is {d <= h}.
    Grid points with d > h that connect (6-neighbourhood) to the grid border form the outside; every other point is
    inside, so thin parts and open surfaces become solids dilated by h. Outside, sdf = d - h, the exact distance to
    the set {d <= h}. Inside, sdf = min(d - h, -(|p - q| - sdf(q))) where q is the grid point of the outside nearest
    to p: d - h is a bound the true value cannot exceed, and |p - q| - sdf(q) estimates the distance from p to the
    boundary crossed on the way to q. Both are <= 0, so the zero level set is exactly {d = h} on the outside.
"""

from __future__ import annotations

import os
from pathlib import Path

import igl
import numpy as np

try:  # the faster closest-point backend; absent on platforms without wheels (Linux on ARM)
    import fcpw
except ImportError:  # pragma: no cover - exercised where fcpw is not installed
    fcpw = None
import trimesh
from scipy import ndimage
from tqdm.auto import tqdm

from poclab.atomic import atomic_write
from poclab.errors import SDFError
from poclab.geometry.grid import Normalization, check_resolution, grid_points, voxel_size
from poclab.geometry.mesh_io import validate_mesh

SIGN_METHODS = ("winding", "shell")

# Points per libigl call: large enough that call overhead vanishes, small enough for a smooth progress bar.
_CHUNK = 1 << 17
# Query order (see _coherent_order): points are visited along a Morton curve in runs of this many points.
_MORTON_BITS = 10
_RUN = 512
# A far region takes its sign from samples only if every sample's winding number is this far from 1/2.
_WINDING_MARGIN = 0.25
_SAMPLE_STRIDE = 4


DISTANCE_BACKENDS = ("fcpw", "libigl")


class MeshDistance:
    """Exact unsigned distance and fast winding number of one mesh, with the search trees built once.

    Build it once and query it many times (e.g. for thousands of random training tiles): building the trees costs
    as much as a great many point queries. Coordinates are whatever the mesh uses (cube units after normalization).

    Distances come from ``backend``: ``"fcpw"`` (the default where installed; a vectorized BVH, faster than libigl
    on the batches of a grid, ``docs/performance.md``) or ``"libigl"`` (its AABB tree, in float64). fcpw works in
    float32, so points and vertices are shifted to the mesh's bounding-box centre first: the rounding error then
    stays near 1e-7 of the mesh size wherever the mesh lies. Both are exact closest-point searches (tests compare
    them with a brute-force point-triangle reference).
    """

    def __init__(self, mesh: trimesh.Trimesh, backend: str | None = None):
        validate_mesh(mesh)
        backend = backend or ("fcpw" if fcpw is not None else "libigl")
        if backend not in DISTANCE_BACKENDS:
            raise SDFError(f"unknown distance backend {backend!r}; use one of {', '.join(DISTANCE_BACKENDS)}")
        if backend == "fcpw" and fcpw is None:
            raise SDFError("the fcpw backend is not installed (pip install fcpw); use backend='libigl'")
        self.backend = backend
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        # A watertight, consistently wound mesh has an integer winding number, which the grid sign method exploits.
        self.watertight = bool(mesh.is_watertight and mesh.is_winding_consistent)
        self._center = (self.vertices.min(axis=0) + self.vertices.max(axis=0)) / 2
        if backend == "fcpw":
            self._scene = fcpw.scene_3D()
            self._scene.set_object_count(1)
            self._scene.set_object_vertices(np.asfortranarray(self.vertices - self._center, dtype=np.float32), 0)
            self._scene.set_object_triangles(np.asfortranarray(self.faces, dtype=np.int32), 0)
            self._scene.build(fcpw.aggregate_type.bvh_surface_area, True)  # True: vectorized (SIMD) traversal
        else:
            self._tree = igl.AABB()
            self._tree.init(self.vertices, self.faces)
        self._winding_tree = igl.FastWindingNumberBVH()
        self._winding_tree.init(self.vertices, self.faces)

    def unsigned(self, points: np.ndarray, progress: bool = False) -> np.ndarray:
        """(M,) float64 exact Euclidean distance from each of ``points`` (M, 3) to the nearest triangle."""
        points = _check_points(points)
        order = _coherent_order(points)
        ordered = points[order]
        distances = np.empty(len(points))
        chunks = range(0, len(points), _CHUNK)
        for start in tqdm(chunks, desc="distance", unit="chunk", disable=not progress or len(chunks) < 2):
            distances[start : start + _CHUNK] = self._distances(ordered[start : start + _CHUNK])
        out = np.empty(len(points))
        out[order] = distances
        return out

    def _distances(self, block: np.ndarray) -> np.ndarray:
        """(B,) float64 distances of the points ``block`` (B, 3) with this mesh's backend."""
        if self.backend == "libigl":
            squared, _, _ = self._tree.squared_distance(self.vertices, self.faces, np.ascontiguousarray(block))
            return np.sqrt(squared)
        queries = np.asfortranarray(block - self._center, dtype=np.float32)
        found = fcpw.interaction_3D_list()
        no_bound = np.full(len(block), np.inf, dtype=np.float32)  # search radius: unbounded, so the result is exact
        self._scene.find_closest_points(queries, no_bound, found)
        return np.fromiter((hit.d for hit in found), dtype=np.float64, count=len(block))

    def winding(self, points: np.ndarray) -> np.ndarray:
        """(M,) float64 generalized winding number at ``points`` (M, 3): about 1 inside, 0 outside a closed mesh
        (about -1 inside one whose faces point inward)."""
        points = _check_points(points)
        if len(points) == 0:
            return np.empty(0)
        return np.asarray(self._winding_tree.winding_number(np.ascontiguousarray(points)))

    def signed(self, points: np.ndarray) -> np.ndarray:
        """(M,) float64 signed distance: exact magnitude, negative where |winding number| exceeds 1/2."""
        return self.unsigned(points) * np.where(_inside(self.winding(points)), -1.0, 1.0)


def _inside(winding: np.ndarray) -> np.ndarray:
    """bool array: |w| > 1/2, inside whichever way the faces point (w is about -1 inside an inverted mesh)."""
    return np.abs(winding) > 0.5


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SDFError(f"query points must have shape (M, 3), got {points.shape}; reshape them to rows of x, y, z")
    if not np.isfinite(points).all():
        raise SDFError("query points contain NaN or infinite values; remove them before computing distances")
    return points


def _coherent_order(points: np.ndarray) -> np.ndarray:
    """A permutation of ``points`` (M, 3) that makes the tree queries cheaper, with identical results.

    Neighbouring queries descend the tree along nearly the same path, so visiting the points along a Morton
    (Z-order) curve keeps that path in cache. A parallel backend hands each thread one contiguous slice of a call's
    points (libigl does), so the curve is cut into runs of :data:`_RUN` points that are dealt round-robin to as many
    groups as there are threads: every slice then covers the whole domain and holds a like share of the hard
    (far-field) queries. The saving is measured in ``docs/performance.md``.
    """
    if len(points) <= _RUN:
        return np.arange(len(points))
    low, high = points.min(axis=0), points.max(axis=0)
    cells = (1 << _MORTON_BITS) - 1
    q = ((points - low) * (cells / np.maximum(high - low, 1e-12))).astype(np.int64)  # (M, 3) in [0, 2^bits)
    code = (_spread_bits(q[:, 0]) << 2) | (_spread_bits(q[:, 1]) << 1) | _spread_bits(q[:, 2])
    curve = np.argsort(code.astype(np.int32), kind="stable")  # 30-bit codes; a stable int32 sort is fastest
    threads = max(1, int(os.environ.get("IGL_NUM_THREADS", 0)) or os.cpu_count() or 1)
    runs = -(-len(points) // _RUN)
    dealt = np.concatenate([np.arange(group, runs, threads) for group in range(threads)])  # run indices
    index = (dealt[:, None] * _RUN + np.arange(_RUN)).ravel()
    return curve[index[index < len(points)]]


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Bit i of each 10-bit integer moved to bit 3i, the x, y or z share of a 30-bit Morton code."""
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def _as_distance(mesh: trimesh.Trimesh | MeshDistance) -> MeshDistance:
    return mesh if isinstance(mesh, MeshDistance) else MeshDistance(mesh)


def sdf_at_points(mesh: trimesh.Trimesh | MeshDistance, points: np.ndarray) -> np.ndarray:
    """(M,) float32 signed distance (``winding`` sign) at ``points`` (M, 3), in the mesh's units.

    Pass a :class:`MeshDistance` instead of a mesh to reuse its search trees across calls.
    """
    return _as_distance(mesh).signed(points).astype(np.float32)


def mesh_to_sdf(
    mesh: trimesh.Trimesh | MeshDistance,
    resolution: int,
    sign: str = "winding",
    shell_width: float | None = None,
    progress: bool = False,
) -> np.ndarray:
    """(N, N, N) float32 SDF of a mesh in cube coordinates at the cell centres of the N^3 grid, negative inside.

    ``sign`` is ``"winding"`` or ``"shell"`` (module docstring); ``shell_width`` is the shell half-width h in cube
    units for ``"shell"`` (default one voxel, 2/N). ``progress`` shows a bar over the distance queries.
    """
    if sign not in SIGN_METHODS:
        raise SDFError(f"unknown sign method {sign!r}; use one of {', '.join(SIGN_METHODS)}")
    n = check_resolution(resolution)
    distance = _as_distance(mesh)
    points = grid_points(n)
    unsigned = distance.unsigned(points, progress=progress).reshape(n, n, n)
    if sign == "winding":
        inside = _winding_inside(distance, points, unsigned)
        return np.where(inside, -unsigned, unsigned).astype(np.float32)
    h = voxel_size(n) if shell_width is None else float(shell_width)
    if not h > 0:
        raise SDFError(f"shell width {shell_width!r} must be positive; use about one voxel, 2/N = {voxel_size(n):g}")
    return _shell_sdf(unsigned, h)


def _winding_inside(distance: MeshDistance, points: np.ndarray, unsigned: np.ndarray) -> np.ndarray:
    """(N, N, N) bool: |winding number| > 1/2, evaluated sparsely on watertight meshes (module docstring)."""
    n = unsigned.shape[0]
    if not distance.watertight:
        return _inside(distance.winding(points)).reshape(unsigned.shape)
    far = unsigned > voxel_size(n)
    labels, _ = ndimage.label(far)  # default structure: 6-connected neighbours
    labels = labels.ravel()
    strided = np.zeros(unsigned.shape, dtype=bool)
    strided[::_SAMPLE_STRIDE, ::_SAMPLE_STRIDE, ::_SAMPLE_STRIDE] = True
    sampled = np.flatnonzero(far.ravel() & strided.ravel())
    # |w|: the sign of the winding number only says which way the faces point
    winding_sampled = np.abs(distance.winding(points[sampled]))
    count = labels.max() + 1
    votes = np.bincount(labels[sampled], minlength=count)
    inside_votes = np.bincount(labels[sampled], weights=winding_sampled > 0.5, minlength=count)
    clear_votes = np.bincount(labels[sampled], weights=np.abs(winding_sampled - 0.5) > _WINDING_MARGIN, minlength=count)
    decided = (votes > 0) & (clear_votes == votes) & ((inside_votes == 0) | (inside_votes == votes))
    region_inside = decided & (inside_votes == votes)
    inside = region_inside[labels]
    inside[sampled] = winding_sampled > 0.5
    exact = np.flatnonzero(~far.ravel() | ~decided[labels])
    inside[exact] = _inside(distance.winding(points[exact]))
    return inside.reshape(unsigned.shape)


def _shell_sdf(unsigned: np.ndarray, h: float) -> np.ndarray:
    """(N, N, N) float32 shell-method SDF from the unsigned distance grid (module docstring)."""
    n = unsigned.shape[0]
    labels, _ = ndimage.label(unsigned > h)
    border = np.concatenate(
        [labels[[0, -1]].ravel(), labels[:, [0, -1]].ravel(), labels[:, :, [0, -1]].ravel()]
    )
    outside_labels = np.unique(border[border > 0])
    outside = np.isin(labels, outside_labels)
    if not outside.any():
        raise SDFError(
            f"the shell of half-width {h:g} fills the grid border, so no outside remains; "
            "normalize the mesh with a pad (normalize_mesh) or use a smaller shell width"
        )
    sdf = unsigned - h
    # Index of the nearest outside grid point for every point (distances in voxels, converted below).
    edt, nearest = ndimage.distance_transform_edt(~outside, return_indices=True)
    to_boundary = edt * voxel_size(n) - sdf[tuple(nearest)]
    inside_values = np.minimum(sdf, -to_boundary)
    return np.where(outside, sdf, inside_values).astype(np.float32)


def save_sdf_npz(
    path: str | os.PathLike, sdf: np.ndarray, normalization: Normalization | None = None, sign: str = "winding"
) -> Path:
    """Write an SDF grid atomically to ``path`` (.npz): keys ``sdf`` (N^3 float32), ``resolution``, ``sign`` and,
    when a normalization is given, ``center`` (3,) and ``scale`` with x_cube = (x_mesh - center) * scale."""
    path = check_sdf_path(path)
    grid = check_sdf_grid(np.asarray(sdf), str(path))
    arrays = {"sdf": grid.astype(np.float32), "resolution": np.int64(grid.shape[0]), "sign": np.str_(sign)}
    if normalization is not None:
        arrays["center"] = np.asarray(normalization.center, dtype=np.float64)
        arrays["scale"] = np.float64(normalization.scale)
    return atomic_write(path, lambda handle: np.savez_compressed(handle, **arrays))


def check_sdf_path(path: str | os.PathLike) -> Path:
    """Check, before any work, that an SDF file can be written to ``path`` (SDFError if not); returns it as a Path."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise SDFError(f"{path}: an SDF file must end in .npz; e.g. -o {path.with_suffix('.npz')}")
    if path.is_dir():
        raise SDFError(f"{path} is a directory; give a file name such as {path / 'shape.npz'}")
    if not path.parent.exists():
        raise SDFError(f"{path}: directory {path.parent} does not exist; create it first")
    return path


def load_sdf_npz(path: str | os.PathLike) -> tuple[np.ndarray, Normalization | None]:
    """Read an SDF file written by :func:`save_sdf_npz`: returns ((N, N, N) float32 grid, Normalization or None).

    The normalization is None when the file stores no ``center``/``scale`` (a grid that lives in cube coordinates
    only). Raises SDFError for a missing, unreadable or malformed file.
    """
    path = Path(path)
    if not path.is_file():
        raise SDFError(f"{path}: no such SDF file; create one with `poclab sdf MESH -o {path.name}`")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as exc:  # zipfile, pickle and format errors all mean "not an SDF .npz"
        raise SDFError(f"{path}: not a readable .npz file ({type(exc).__name__}); write it with `poclab sdf`") from None
    if "sdf" not in arrays:
        raise SDFError(f"{path}: has no 'sdf' array (keys: {', '.join(arrays) or 'none'}); write it with `poclab sdf`")
    grid = check_sdf_grid(arrays["sdf"], str(path))
    if "resolution" in arrays:
        resolution = arrays["resolution"]
        # a string or a list of sizes is no resolution (int() of them fails), nor is 64.5 (int() would round it)
        if resolution.size != 1 or not _is_real(resolution) or not float(resolution.item()).is_integer():
            found = repr(resolution.tolist()) if resolution.size <= 3 else f"an array of shape {resolution.shape}"
            raise SDFError(f"{path}: 'resolution' must be one whole number, got {found}; write the file with "
                           "`poclab sdf`")
        if int(resolution.item()) != grid.shape[0]:
            raise SDFError(f"{path}: 'resolution' {int(resolution.item())} does not match the grid {grid.shape}")
    if ("center" in arrays) != ("scale" in arrays):
        raise SDFError(f"{path}: stores only one of 'center' and 'scale'; store both or neither")
    if "center" not in arrays:
        return grid, None
    center, scale = arrays["center"], arrays["scale"]
    # numeric dtypes only: a string array would give a ValueError in the cast, or worse, "3" would read as 3.0
    if center.shape != (3,) or not _is_real(center) or not np.isfinite(center.astype(np.float64)).all():
        raise SDFError(f"{path}: 'center' must be 3 finite numbers; write the file with `poclab sdf`")
    if scale.size != 1 or not _is_real(scale) or not 0 < float(scale.item()) < np.inf:
        raise SDFError(f"{path}: 'scale' must be one positive number; write the file with `poclab sdf`")
    return grid, Normalization(center=tuple(float(c) for c in center), scale=float(scale.item()))


def _is_real(array: np.ndarray) -> bool:
    """Whether an array read from a file holds integer or floating-point numbers (no strings, booleans, complex)."""
    return np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)


def check_sdf_grid(grid: np.ndarray, name: str = "sdf") -> np.ndarray:
    """Return ``grid`` as float32, or raise SDFError unless it is a finite, cubic (N, N, N) floating-point grid.

    Booleans and integers are refused: an occupancy grid (True or 1 inside) read as signed distances would be all
    "outside", its sign inverted.
    """
    if grid.ndim != 3 or len(set(grid.shape)) != 1 or grid.shape[0] == 0:
        raise SDFError(f"{name}: the SDF must be a cubic (N, N, N) grid, got shape {grid.shape}")
    if not np.issubdtype(grid.dtype, np.floating):
        raise SDFError(f"{name} holds {grid.dtype} values, not floating-point signed distances (negative inside); "
                       "compute an SDF from the mesh (`poclab sdf`, or poclab.geometry.sdf.mesh_to_sdf)")
    # checked after the cast: a float64 value beyond float32's range (1e300) is finite until it becomes inf
    with np.errstate(over="ignore"):  # the overflow is reported below, as an SDFError, not as a numpy warning
        grid = grid.astype(np.float32, copy=False)
    if not np.isfinite(grid).all():
        raise SDFError(f"{name}: the SDF contains NaN or infinite values (or values too large for float32); "
                       "recompute it")
    return grid
