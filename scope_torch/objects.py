"""Grasped-object models: mesh -> SDF grid, surface samples with outward normals, metadata.

>>> obj = load_object("wrench")                  # a name in objects/, or a path to a mesh
>>> d, grad = obj.sdf(points)                    # (...,), (..., 3); negative inside; metres

Frames. A mesh is expressed in its OBJECT frame. ``T_ee_obj_nominal`` (4 x 4) is the pose of
that frame in the end-effector frame E at the nominal (true) grasp, i.e. ``p_E = T p_obj``.
E has z = approach direction (out of the hand), y = finger closing axis (fingers at
y = +-grasp_width/2), x completes the right-handed frame; the hand plane is x-z. For the
built-in objects the object frame *is* E at the nominal grasp, so T is the identity.

A user mesh without metadata is grasped at its centre of mass, fingers closing along its
thinnest principal axis (-> y_E), its longest principal axis in the hand plane (-> x_E); the
mesh stays in its file's frame and ``T_ee_obj_nominal`` carries that grasp.

SDF. The grid comes from pytorch-volumetric: a ``CachedSDF`` over a ``MeshSDF`` (open3d
closest points + ray-parity sign), nodes every ``resolution`` metres over the mesh bounds
plus ``margin``, stored float32. We keep that grid but do the trilinear interpolation
ourselves with torch ops, because ``CachedSDF(method="linear")`` returns (and backpropagates)
the closest-point gradient stored at the *nearest* node, not the gradient of the trilinear
value it returns (finite differences disagree by ~0.02 in the median), raises on float64
points (its grid_sample needs float32), and its custom autograd Function silently gives zero
second derivatives. Ours: values and their exact gradient in the input's dtype, plain autograd
(any order) through float64 inputs, ~10 ms for 100k points on one core.

The on-disk cache is keyed by a SHA-256 of the mesh's vertex and face bytes, the resolution
and the grid range (CachedSDF's own key is a name + resolution + range, so an edited mesh
would silently reuse a stale grid).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import uuid
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from scope_torch._paths import cache_dir as _default_cache_dir
from scope_torch._paths import known_objects, objects_dir

__all__ = [
    "ObjectModel",
    "load_object",
    "known_objects",
    "mesh_content_hash",
    "radius_of_gyration",
    "principal_grasp_frame",
]

_CACHE_FORMAT = "scope_torch-sdf-v1"


# ---------------------------------------------------------------------------------------------
# mesh helpers
# ---------------------------------------------------------------------------------------------
def mesh_content_hash(mesh: trimesh.Trimesh) -> str:
    """SHA-256 (hex) of the mesh's vertices (float64) and faces (int64), in that order."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def _inertia_about_origin(mesh: trimesh.Trimesh) -> tuple[float, np.ndarray]:
    """Volume (mass at unit density) and inertia tensor about the frame's origin."""
    m = float(mesh.volume)
    c = np.asarray(mesh.center_mass, dtype=np.float64)
    i_com = np.asarray(mesh.moment_inertia, dtype=np.float64)  # about the COM, unit density
    return m, i_com + m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))


def radius_of_gyration(mesh: trimesh.Trimesh, T_ee_obj=None, axis: int = 1) -> float:
    """sqrt(I / m) of the uniform-density solid about an E-frame axis through E's origin.

    The default ``axis=1`` is y_E, the normal of the hand plane, through the grasp point:
    the axis the SE(2) pose particles rotate about.
    """
    T = np.eye(4) if T_ee_obj is None else np.asarray(T_ee_obj, dtype=np.float64)
    m_e = mesh.copy()
    m_e.apply_transform(T)
    m, inertia = _inertia_about_origin(m_e)
    return float(math.sqrt(inertia[axis, axis] / m))


def principal_grasp_frame(mesh: trimesh.Trimesh) -> np.ndarray:
    """T_ee_obj for the default grasp of a mesh without metadata.

    E's origin at the centre of mass; y_E along the principal axis of inertia with the
    smallest extent (the fingers close across the thinnest direction), x_E along the one with
    the largest extent, z_E = x_E x y_E. Axis signs are made canonical (largest component
    positive) so the result is deterministic.
    """
    c = np.asarray(mesh.center_mass, dtype=np.float64)
    _, vecs = np.linalg.eigh(np.asarray(mesh.moment_inertia, dtype=np.float64))
    proj = (np.asarray(mesh.vertices) - c) @ vecs
    extent = proj.max(axis=0) - proj.min(axis=0)
    order = np.argsort(extent, kind="stable")  # thinnest, middle, longest
    y = vecs[:, order[0]]
    x = vecs[:, order[2]]
    x = x * np.sign(x[np.argmax(np.abs(x))])
    y = y * np.sign(y[np.argmax(np.abs(y))])
    z = np.cross(x, y)
    R = np.stack([x, y, z], axis=1)  # columns: E axes in the object frame
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ c
    return T


def _load_mesh(path: Path) -> trimesh.Trimesh:
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=True)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise ValueError(f"could not read a mesh from {path}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path} holds no triangle mesh")
    return mesh


def _check_watertight(mesh: trimesh.Trimesh, label: str) -> trimesh.Trimesh:
    if not mesh.is_watertight:
        # cheap diagnosis: edges used by one face (holes) or by more than two (non-manifold)
        _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
        n_open = int((counts == 1).sum())
        n_nonmanifold = int((counts > 2).sum())
        raise ValueError(
            f"mesh {label} is not watertight (trimesh is_watertight=False): {n_open} boundary "
            f"edges (holes), {n_nonmanifold} non-manifold edges, "
            f"winding consistent={mesh.is_winding_consistent}; the SDF needs a closed surface "
            "(try trimesh.repair.fill_holes or a remesher)"
        )
    if not mesh.is_winding_consistent:
        raise ValueError(
            f"mesh {label} is closed but its face winding is inconsistent, so outward normals "
            "are undefined (try trimesh.repair.fix_normals)"
        )
    if mesh.volume < 0:
        warnings.warn(f"mesh {label} is inside out (negative volume); inverting it", stacklevel=3)
        mesh = mesh.copy()
        mesh.invert()
    if not mesh.volume > 0:
        raise ValueError(f"mesh {label} encloses no volume")
    return mesh


# ---------------------------------------------------------------------------------------------
# metadata
# ---------------------------------------------------------------------------------------------
def _default_metadata(mesh: trimesh.Trimesh, name: str, given: Mapping | None) -> dict:
    meta = dict(given or {})
    meta.setdefault("name", name)
    if "T_ee_obj_nominal" not in meta:
        meta["T_ee_obj_nominal"] = principal_grasp_frame(mesh).tolist()
    T = np.asarray(meta["T_ee_obj_nominal"], dtype=np.float64)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"T_ee_obj_nominal of {name} must be a 4x4 homogeneous transform")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"T_ee_obj_nominal of {name} has no proper rotation")
    if "grasp_width" not in meta:
        y_e = (np.asarray(mesh.vertices) @ R.T + T[:3, 3])[:, 1]
        meta["grasp_width"] = float(y_e.max() - y_e.min())
    rg = radius_of_gyration(mesh, T)
    meta.setdefault("radius_of_gyration_computed", rg)
    meta.setdefault("radius_of_gyration", rg)
    meta.setdefault("contact_region", {"type": "all"})
    meta.setdefault("description", f"user mesh {name}")
    return meta


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"metadata file not found: {path}")
    with open(path) as f:
        return json.load(f)


def _contact_mask(region: Mapping, points: np.ndarray) -> np.ndarray:
    kind = region.get("type", "all")
    if kind == "all":
        return np.ones(len(points), dtype=bool)
    if kind == "box":
        lo = np.asarray(region["min"], dtype=np.float64)
        hi = np.asarray(region["max"], dtype=np.float64)
        return np.all((points >= lo) & (points <= hi), axis=1)
    if kind == "sphere":
        c = np.asarray(region["center"], dtype=np.float64)
        return np.linalg.norm(points - c, axis=1) <= float(region["radius"])
    raise ValueError(f"unknown contact_region type {kind!r}; expected 'all', 'box' or 'sphere'")


# ---------------------------------------------------------------------------------------------
# surface samples
# ---------------------------------------------------------------------------------------------
def _sample_surface(mesh, spacing, n_points, seed):
    """Evenly spread surface samples, deterministic for a seed.

    Seeded uniform samples (trimesh ``sample_surface``, ~4 candidates per spacing^2 of area)
    thinned by greedy Poisson-disk selection in their random order: a candidate is kept
    unless a kept one lies within ``spacing``. (trimesh's ``remove_close`` culls by pair
    degree instead and leaves holes of 2-3 spacings when candidates are dense.) Nearest
    neighbours end up 1-2 spacings apart, ~1.2 on average.
    """
    from scipy.spatial import cKDTree

    area = float(mesh.area)

    def thinned(radius):
        n_cand = max(int(math.ceil(4.0 * area / radius**2)), 64)
        pts, face = trimesh.sample.sample_surface(mesh, n_cand, seed=seed)
        neighbours = cKDTree(pts).query_ball_point(pts, radius)
        alive = np.ones(len(pts), dtype=bool)
        keep = []
        for i, nb in enumerate(neighbours):  # sequential by nature; ~1e4 cheap iterations
            if alive[i]:
                keep.append(i)
                alive[nb] = False
        keep = np.asarray(keep, dtype=np.int64)
        return pts[keep], face[keep]

    if n_points is None:
        if not spacing > 0:
            raise ValueError("surface_spacing must be positive")
        return thinned(float(spacing))
    n_points = int(n_points)
    if n_points <= 0:
        raise ValueError("n_surface_points must be positive")
    radius = math.sqrt(area / (1.2 * n_points))  # greedy thinning keeps ~0.7 area / r^2
    for _ in range(40):
        pts, face = thinned(radius)
        if len(pts) >= n_points:
            # kept points come in random order, so any prefix is spread over the surface
            return pts[:n_points], face[:n_points]
        radius *= 0.85
    raise RuntimeError(f"could not draw {n_points} surface points")  # pragma: no cover


def _area_samples(mesh, spacing, seed, per_point=64):
    """Poisson-disk samples of ``mesh`` about ``spacing`` apart and their Monte Carlo Voronoi
    areas (``per_point`` uniform area samples per kept sample, each given to its nearest)."""
    from scipy.spatial import cKDTree

    pts, _ = _sample_surface(mesh, spacing, None, seed)
    n_mc = per_point * len(pts)
    mc, _ = trimesh.sample.sample_surface(mesh, n_mc, seed=seed + 1)
    _, near = cKDTree(pts).query(mc)
    w = np.bincount(near, minlength=len(pts)).astype(np.float64) * (float(mesh.area) / n_mc)
    return np.asarray(pts, dtype=np.float64), w


# ---------------------------------------------------------------------------------------------
# SDF grid (pytorch-volumetric) and its cache
# ---------------------------------------------------------------------------------------------
def _grid_range(bounds: np.ndarray, margin: float, resolution: float) -> np.ndarray:
    """(3, 2) [min, max]; spans are whole multiples of the resolution (CachedSDF needs it)."""
    lo = bounds[0] - margin
    n_cells = np.ceil((bounds[1] + margin - lo) / resolution - 1e-9).astype(np.int64)
    return np.stack([lo, lo + n_cells * resolution], axis=1)


def _cache_file(folder: Path, mesh_hash: str, resolution: float, ranges: np.ndarray) -> Path:
    rng = hashlib.sha256(np.ascontiguousarray(ranges, dtype=np.float64).tobytes()).hexdigest()
    res_nm = int(round(resolution * 1e9))
    return folder / f"sdf-{mesh_hash[:20]}-res{res_nm}nm-rng{rng[:12]}.pt"


@contextlib.contextmanager
def _seeded_numpy(seed: int):
    """MeshSDF jitters its parity rays with the global numpy RNG: pin it, then restore."""
    state = np.random.get_state()  # noqa: NPY002 - MeshSDF draws from the legacy global RNG
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _build_sdf_grid(
    mesh: trimesh.Trimesh, resolution: float, ranges: np.ndarray, key: str, out_file: Path
) -> torch.Tensor:
    """Build the grid with pytorch-volumetric's CachedSDF over MeshSDF and write out_file.

    CachedSDF writes its own cache file (``{name: (values, gradients)}``) to a temporary
    name; we replace it with ours (``{"values": float32 grid, "_meta": {...}}``: the
    closest-point gradients CachedSDF keeps are not needed, since we differentiate the
    interpolant, and would triple the file) and move that into place, so a concurrent reader
    never sees half a file.
    Signs: MeshSDF decides inside/outside by the parity of a single ray, which fails for rays
    that graze an edge or vertex; nodes whose sign disagrees with open3d's 5-ray majority
    vote get their sign flipped (the magnitude, the closest-point distance, is unaffected).
    On the shipped objects no node needed it beyond the ones lying on the surface itself.
    The range goes in as python floats: numpy scalars would make the view's bounds float64,
    and CachedSDF's "linear" lookups then fail on float32 points too (we don't use them).
    """
    import open3d as o3d
    from pytorch_volumetric import CachedSDF, MeshObjectFactory, MeshSDF

    o3d_mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    factory = MeshObjectFactory(mesh=o3d_mesh)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_file.with_name(f".{out_file.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with _seeded_numpy(0):
            cached = CachedSDF(
                key,
                resolution,
                [tuple(r) for r in ranges.tolist()],  # python floats: see _build_sdf_grid doc
                MeshSDF(factory),
                cache_path=str(tmp),
                method="linear",
            )
        # raw_data is the flattened grid (x slowest, z fastest, as torch.cartesian_prod)
        values = cached.voxels.raw_data.detach().to(torch.float32).reshape(cached.voxels.shape)
        values = values.clone()
        expect = tuple(int(round((r[1] - r[0]) / resolution)) + 1 for r in ranges)
        if tuple(values.shape) != expect:  # pragma: no cover - guards the node layout we assume
            raise RuntimeError(f"CachedSDF made a {tuple(values.shape)} grid, expected {expect}")
        # sign repair with a multi-ray vote (see docstring)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d_mesh))
        coords = [
            np.arange(n, dtype=np.float64) * resolution + ranges[i, 0]
            for i, n in enumerate(values.shape)
        ]
        pts = np.stack(np.meshgrid(*coords, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = scene.compute_occupancy(o3d.core.Tensor(pts.astype(np.float32)), nsamples=5)
        flat = values.view(-1)
        v = flat.numpy()
        # nodes on the surface (float32 closest points: |v| ~ 1e-7) have no meaningful sign
        bad = torch.from_numpy((inside.numpy() > 0.5) != (v < 0)) & (flat.abs() > 1e-6)
        flat[bad] = -flat[bad]
        torch.save(
            {
                "values": values,
                "_meta": _cache_meta(key, resolution, ranges, values.shape, int(bad.sum())),
            },
            tmp,
        )
        os.replace(tmp, out_file)
    finally:
        if tmp.exists():
            tmp.unlink()
    return values


def _cache_meta(key, resolution, ranges, shape, n_sign_fixed=0):
    return {
        "format": _CACHE_FORMAT,
        "key": key,
        "resolution": float(resolution),
        "ranges": np.asarray(ranges, dtype=np.float64).tolist(),
        "shape": list(shape),
        "n_sign_fixed": n_sign_fixed,
    }


def _load_cached_grid(path: Path, key: str, resolution, ranges) -> torch.Tensor | None:
    try:
        data = torch.load(path, weights_only=True)
        meta = data["_meta"]
        values = data["values"]
    except Exception:  # noqa: BLE001 - unreadable / foreign / truncated: rebuild
        return None
    expect = [int(round((r[1] - r[0]) / resolution)) + 1 for r in ranges]
    if (
        meta.get("format") != _CACHE_FORMAT
        or meta.get("key") != key
        or list(values.shape) != expect
        or not np.allclose(meta.get("ranges"), ranges, rtol=0, atol=1e-12)
    ):
        return None
    return values.to(torch.float32)


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
class ObjectModel:
    """A rigid object: mesh, SDF grid, surface samples, grasp metadata. See the module doc.

    Tensors follow ``dtype``/``device`` (``.to()`` returns a converted copy); the SDF grid is
    float32 on ``device`` and ``sdf()`` computes in the dtype of the points it is given.
    """

    def __init__(
        self,
        name: str,
        mesh: trimesh.Trimesh,
        metadata: dict,
        grid: torch.Tensor,
        grid_range: np.ndarray,
        resolution: float,
        surface_points: np.ndarray,
        surface_normals: np.ndarray,
        surface_faces: np.ndarray,
        contact_region: np.ndarray,
        cache_file: Path | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ):
        self.name = name
        self.mesh = mesh
        self.metadata = metadata
        self.resolution = float(resolution)
        self.grid_range = np.asarray(grid_range, dtype=np.float64)  # (3, 2)
        self.cache_file = cache_file
        self.mesh_hash = mesh_content_hash(mesh)
        self.dtype = dtype
        self.device = torch.device(device)
        kw = dict(dtype=dtype, device=self.device)
        self._np = dict(
            points=surface_points,
            normals=surface_normals,
            faces=surface_faces,
            contact=contact_region,
        )
        # torch.tensor copies: the tensors never alias the arrays kept for .to()
        self.surface_points = torch.tensor(surface_points, **kw)
        self.surface_normals = torch.tensor(surface_normals, **kw)
        self.surface_face_index = torch.tensor(surface_faces, dtype=torch.long, device=self.device)
        self.contact_region = torch.tensor(contact_region, dtype=torch.bool, device=self.device)
        self.T_ee_obj_nominal = torch.tensor(metadata["T_ee_obj_nominal"], **kw)
        self.bounds = torch.tensor(np.array(mesh.bounds), **kw)
        self.grasp_width = float(metadata["grasp_width"])
        self.radius_of_gyration = float(metadata["radius_of_gyration"])
        self.radius_of_gyration_computed = float(metadata["radius_of_gyration_computed"])
        # trilinear interpolation of exact node values of a 1-Lipschitz function errs by at
        # most sum_i w_i |p - v_i| <= sqrt(sum_k t_k (1 - t_k)) h <= (sqrt(3) / 2) h
        self.sdf_error_bound = math.sqrt(3.0) / 2.0 * self.resolution
        self._grid = grid.to(device=self.device, dtype=torch.float32).contiguous()
        n = self._grid.shape
        self._grid_flat = self._grid.view(-1)
        self._strides = (n[1] * n[2], n[2], 1)
        off = [
            a * self._strides[0] + b * self._strides[1] + c
            for a in (0, 1)
            for b in (0, 1)
            for c in (0, 1)
        ]
        self._corner_offsets = torch.tensor(off, dtype=torch.long, device=self.device)
        self._consts_cache = {}
        # tables that estimators derive from this model (CPFGrasp's contact-region tables and
        # snapper), built on first use and kept with the model; a .to() copy builds its own
        self.derived_tables: dict = {}

    # -- area-weighted samples (penetrated area) ------------------------------------------
    def area_samples(
        self, spacing: float = 0.0005, seed: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(points (P, 3), areas (P,))``: surface samples about ``spacing`` apart (m) with the
        surface area each one stands for (m^2; they sum to the mesh area).

        For measures of overlap in physical units (SCOPE's N_PP is the penetrated *area* of the
        poker, :func:`scope_torch.losses.penetrated_area`): a sum of ``areas`` over the samples
        inside another object estimates that area whatever the sampling density, quantised at
        about one sample's area (~1.4 spacing^2). Samples: the same Poisson-disk thinning as
        ``surface_points`` (its own set, seeded); areas: each sample's share of 64 uniform area
        samples per point assigned to their nearest sample (a Monte Carlo Voronoi area,
        deterministic for a seed). Cached per ``(spacing, seed)``.
        """
        key = (float(spacing), int(seed))
        cache = self.__dict__.setdefault("_area_samples", {})
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = _area_samples(self.mesh, float(spacing), int(seed))
        pts, w = hit
        kw = dict(dtype=self.dtype, device=self.device)
        return torch.tensor(pts, **kw), torch.tensor(w, **kw)

    def voxel_band_samples(
        self, voxel: float = 0.000773, half_width: float | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(points (P, 3), areas (P,))``: the authors' kind of surface point set, the centres of
        a cubic grid of spacing ``voxel`` (m) whose SDF lies within ``half_width`` (default: one
        voxel, the two voxel layers on either side of the surface that their +-0.08 cm band keeps
        on their 0.773 mm poker grid) of the surface, each standing for an equal share of the mesh
        area (mesh area / P). The grid is anchored at the mesh's lower bound."""
        hw = float(voxel) if half_width is None else float(half_width)
        key = ("band", float(voxel), hw)
        cache = self.__dict__.setdefault("_area_samples", {})
        hit = cache.get(key)
        if hit is None:
            lo, hi = np.asarray(self.mesh.bounds, dtype=np.float64)
            pad = 2 * voxel
            axes = [np.arange(a - pad, b + pad, voxel) for a, b in zip(lo, hi, strict=True)]
            g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            d, _ = self.sdf(torch.as_tensor(g, dtype=torch.float64, device=self.device), False)
            pts = g[(d.abs() < hw).cpu().numpy()]
            hit = cache[key] = (pts, np.full(len(pts), float(self.mesh.area) / len(pts)))
        pts, w = hit
        kw = dict(dtype=self.dtype, device=self.device)
        return torch.tensor(pts, **kw), torch.tensor(w, **kw)

    # -- conveniences ----------------------------------------------------------------------
    @property
    def contact_points(self) -> torch.Tensor:
        return self.surface_points[self.contact_region]

    @property
    def contact_normals(self) -> torch.Tensor:
        return self.surface_normals[self.contact_region]

    @property
    def grid(self) -> torch.Tensor:
        """The SDF node values (n_x, n_y, n_z), float32; node (i, j, k) at
        ``grid_range[:, 0] + (i, j, k) * resolution``."""
        return self._grid

    def __repr__(self) -> str:
        return (
            f"ObjectModel({self.name!r}, {len(self.mesh.faces)} faces, "
            f"{len(self.surface_points)} surface points, grid {tuple(self._grid.shape)} @ "
            f"{self.resolution * 1e3:g} mm, dtype={self.dtype}, device={self.device})"
        )

    def to(self, dtype: torch.dtype | None = None, device=None) -> ObjectModel:
        """A copy whose tensors have this dtype/device (grid stays float32, on the device)."""
        return ObjectModel(
            self.name,
            self.mesh,
            self.metadata,
            self._grid,
            self.grid_range,
            self.resolution,
            self._np["points"],
            self._np["normals"],
            self._np["faces"],
            self._np["contact"],
            cache_file=self.cache_file,
            dtype=self.dtype if dtype is None else dtype,
            device=self.device if device is None else device,
        )

    # -- the SDF ---------------------------------------------------------------------------
    def sdf(self, points, compute_grad: bool = True):
        """Signed distance (negative inside, metres) and its gradient at ``points`` (..., 3).

        Returns ``(d, grad)`` with shapes (...) and (..., 3), in the dtype and on the device of
        ``points`` (grad is None if ``compute_grad`` is False). ``d`` is built from
        differentiable torch ops, so autograd reaches the points in any dtype; ``grad`` is the
        exact gradient of the same interpolant. Outside the grid box the value is the one at
        the nearest box point plus the distance to the box: continuous and positive there
        (the box is ``margin`` outside the mesh).
        """
        if not torch.is_tensor(points):
            points = torch.as_tensor(np.asarray(points))
        if not points.is_floating_point():
            raise TypeError(f"sdf() needs floating-point points, got {points.dtype}")
        if points.ndim == 0 or points.shape[-1] != 3:
            raise ValueError(f"sdf() needs points of shape (..., 3), got {tuple(points.shape)}")
        if points.device != self.device:
            raise ValueError(
                f"points are on {points.device} but {self.name!r} is on {self.device}; "
                f"use obj.to(device=...)"
            )
        if not bool(torch.isfinite(points).all()):
            raise ValueError("sdf() got NaN or infinite points")
        out_dtype = points.dtype
        dt = out_dtype if out_dtype in (torch.float32, torch.float64) else torch.float32
        batch = points.shape[:-1]
        d, grad = self._interpolate(points.reshape(-1, 3).to(dt), compute_grad)
        d = d.reshape(batch).to(out_dtype)
        if grad is not None:
            grad = grad.reshape(*batch, 3).to(out_dtype)
        return d, grad

    def min_sdf(
        self, T: torch.Tensor, points: torch.Tensor, clusters: Any = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(values (...), index (...))``: for every placement ``T (..., 4, 4)`` (points into
        this object's frame) the smallest SDF value over ``points (M, 3)`` and the index of a
        point that attains it (the lowest index on ties) --
        ``self.sdf(transform_points(T, points))[0].min(-1)`` without forming the ``(..., M)``
        values: one fused kernel call on the CPU where :mod:`scope_torch.fast` is available (no
        autograd), the eager formula otherwise. ``clusters`` (a
        :class:`~scope_torch.point_index.PointClusters` of ``points``) lets the kernel skip the
        clusters whose Lipschitz lower bound (:attr:`sdf_lipschitz`) cannot beat the best value
        found: the same minimum, far fewer lookups."""
        if T.dim() < 2 or tuple(T.shape[-2:]) != (4, 4):
            raise ValueError(f"T must have shape (..., 4, 4), got {tuple(T.shape)}")
        if points.dim() != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (M, 3), got {tuple(points.shape)}")
        from . import fast

        grad = torch.is_grad_enabled() and (T.requires_grad or points.requires_grad)
        if (
            not grad
            and T.device.type == "cpu"
            and self.device.type == "cpu"
            and T.dtype in (torch.float32, torch.float64)
            and fast.enabled()
        ):
            if not bool(torch.isfinite(T).all()):
                raise ValueError("min_sdf() got NaN or infinite placements")
            batch = T.shape[:-2]
            dt = T.dtype
            if clusters is None:
                cl = (torch.zeros(0, 3, dtype=dt), torch.zeros(0, dtype=dt))
                cl += (torch.zeros(0, 1, dtype=torch.long), torch.zeros(0, dtype=torch.long))
            else:
                cl = (
                    clusters.centres.to(dt).contiguous(),
                    clusters.radii.to(dt).contiguous(),
                    clusters.members.contiguous(),
                    clusters.mask.sum(1).contiguous(),
                )
            v, i = fast.call(
                "min_sdf",
                T.reshape(-1, 4, 4).contiguous(),
                points.to(dt).contiguous(),
                *self.grid_args(dt),
                *cl,
                self.sdf_lipschitz,
            )
            return v.reshape(batch), i.reshape(batch)
        from .geometry import transform_points

        d, _ = self.sdf(transform_points(T, points.to(T.dtype)), compute_grad=False)
        return d.min(-1)

    def grid_args(self, dt: torch.dtype) -> tuple:
        """The SDF grid as the fused kernels of :mod:`scope_torch.fast` read it: ``(values
        (float32, flat), lo, hi, top (3,) in dt, strides, 1 / resolution)``."""
        lo, hi, _, top, _ = self._consts(dt)
        return (
            self._grid_flat,
            lo.contiguous(),
            hi.contiguous(),
            top.contiguous(),
            list(self._strides),
            1.0 / self.resolution,
        )

    @property
    def sdf_lipschitz(self) -> float:
        """A Lipschitz constant of the interpolated SDF inside the grid box: with ``L_k`` the
        largest node difference along axis ``k`` over the grid step, the trilinear interpolant's
        gradient is bounded by ``sqrt(L_x^2 + L_y^2 + L_z^2)`` in every cell (each partial
        derivative is a blend of that axis' node differences). ~``sqrt(3)`` for an exact
        distance grid; the query kernels use it to skip point clusters exactly."""
        hit = self._consts_cache.get("lipschitz")
        if hit is None:
            g = self._grid.to(torch.float64)
            parts = [g.diff(dim=k).abs().max() for k in range(3)]
            hit = float(torch.stack(parts).square().sum().sqrt()) / self.resolution
            self._consts_cache["lipschitz"] = hit
        return hit

    def _consts(self, dt):
        c = self._consts_cache.get(dt)
        if c is None:
            kw = dict(dtype=dt, device=self.device)
            lo = torch.tensor(self.grid_range[:, 0], **kw)
            hi = torch.tensor(self.grid_range[:, 1], **kw)
            top = torch.tensor([s - 2 for s in self._grid.shape], **kw)  # last cell's index
            strides = torch.tensor(self._strides, dtype=torch.float64, device=self.device)
            c = self._consts_cache[dt] = (lo, hi, torch.zeros(3, **kw), top, strides)
        return c

    def _interpolate(self, p, compute_grad):
        """Trilinear interpolation of the node values at p (M, 3), with its exact gradient.

        Written with plain torch ops so that autograd differentiates d exactly like grad (and
        to any order); the gather uses index_select on the flat grid (2x faster than
        advanced indexing on CPU).
        """
        lo, hi, zero, top, strides = self._consts(p.dtype)
        inv_h = 1.0 / self.resolution
        q = torch.clamp(p, lo, hi)  # nearest point of the grid box
        u = (q - lo) * inv_h
        i0 = torch.clamp(u.detach().floor(), zero, top)  # cell index, as floats
        t = u - i0  # (M, 3) in [0, 1]; carries the autograd path
        base = torch.mv(i0.to(torch.float64), strides).long()  # exact below 2^53 nodes
        idx = (base[:, None] + self._corner_offsets).view(-1)
        c = self._grid_flat.index_select(0, idx).view(-1, 2, 2, 2).to(p.dtype)
        tx, ty, tz = t.unbind(-1)
        cz = torch.lerp(c[..., 0], c[..., 1], tz[:, None, None])  # (M, 2, 2) along z
        cyz = torch.lerp(cz[..., 0], cz[..., 1], ty[:, None])  # (M, 2) along y
        d = torch.lerp(cyz[:, 0], cyz[:, 1], tx)  # (M,) along x
        # outside the box: value at the nearest box point + distance to the box
        diff = p - q
        sq = (diff * diff).sum(-1)
        outside = sq > 0
        any_outside = bool(outside.any())
        if any_outside:
            # double where: keeps sqrt's derivative finite at the (exactly 0) inside points
            dist = torch.where(outside, torch.sqrt(torch.where(outside, sq, 1.0)), 0.0)
            d = d + dist
        if not compute_grad:
            return d, None
        dzv = c[..., 1] - c[..., 0]  # (M, 2, 2)
        dz = torch.lerp(dzv[..., 0], dzv[..., 1], ty[:, None])
        dz = torch.lerp(dz[:, 0], dz[:, 1], tx)
        dyv = cz[..., 1] - cz[..., 0]  # (M, 2)
        dy = torch.lerp(dyv[:, 0], dyv[:, 1], tx)
        dx = cyz[:, 1] - cyz[:, 0]
        grad = torch.stack([dx, dy, dz], dim=-1) * inv_h
        if any_outside:
            # d/dp of the distance term in the clamped coordinates (clamp's own derivative
            # is 0 there, so the interpolant contributes nothing in those coordinates)
            g_out = diff / torch.where(outside, dist, 1.0)[:, None]
            grad = torch.where(diff != 0, g_out, grad)
        return d, grad


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
def _resolve(name_or_path) -> tuple[str, Path, dict | None]:
    """-> (name, mesh path, metadata from a JSON or None)."""
    s = os.fspath(name_or_path)
    p = Path(s).expanduser()
    looks_like_name = os.sep not in s and "/" not in s and p.suffix == ""
    if looks_like_name:
        meta_file = objects_dir() / f"{s}.json"
        if meta_file.is_file():
            meta = _read_json(meta_file)
            return meta.get("name", s), objects_dir() / meta["mesh"], meta
        if not p.exists():
            raise ValueError(
                f"unknown object {s!r}; known objects: {', '.join(known_objects()) or '(none)'}"
                f" (in {objects_dir()}), or give a path to a watertight mesh file"
            )
    if not p.exists():
        raise FileNotFoundError(f"object file not found: {p}")
    if p.suffix.lower() == ".json":
        meta = _read_json(p)
        if "mesh" not in meta:
            raise ValueError(f"metadata {p} has no 'mesh' entry")
        return meta.get("name", p.stem), p.parent / meta["mesh"], meta
    return p.stem, p, None


def load_object(
    name_or_path,
    resolution: float = 0.001,
    n_surface_points: int | None = None,
    surface_spacing: float = 0.0015,
    margin: float = 0.02,
    cache_dir=None,
    seed: int = 0,
    metadata: Mapping | str | os.PathLike | None = None,
    dtype: torch.dtype = torch.float64,
    device="cpu",
) -> ObjectModel:
    """Load a shipped object by name, or a watertight mesh / metadata JSON by path.

    name_or_path: ``"hex_key"``, ``"wrench"``, ``"poker"`` (see ``known_objects()``), a mesh
        file (.obj/.ply/.stl/...) or a metadata JSON with a ``"mesh"`` entry.
    resolution: SDF grid spacing (m). margin: grid extends this far past the mesh bounds (m).
    n_surface_points: exact number of surface samples (overrides ``surface_spacing``, the
        minimum distance between samples, m). seed: surface sampling seed.
    cache_dir: where SDF grids are cached (default ``scope_torch._paths.cache_dir()``).
    metadata: dict or JSON path overriding/adding metadata keys (missing keys get defaults:
        grasp at the centre of mass, thinnest principal axis -> y_E, longest -> x_E, grasp
        width = extent along y_E, computed radius of gyration, contacts anywhere).
    """
    if not resolution > 0 or not margin >= 0:
        raise ValueError("resolution must be positive and margin non-negative")
    name, mesh_path, file_meta = _resolve(name_or_path)
    mesh = _check_watertight(_load_mesh(mesh_path), str(mesh_path))
    mesh_hash = mesh_content_hash(mesh)
    if file_meta and file_meta.get("mesh_sha256") not in (None, mesh_hash):
        warnings.warn(
            f"{mesh_path} changed since its metadata was written (mesh_sha256 differs); "
            "its dimensions / grasp figures may be stale (rerun scripts/make_objects.py)",
            stacklevel=2,
        )
    given = dict(file_meta or {})
    if metadata is not None:
        extra = _read_json(Path(metadata)) if isinstance(metadata, (str, os.PathLike)) else metadata
        given.update(dict(extra))
    meta = _default_metadata(mesh, given.get("name", name), given)
    meta["mesh"] = str(mesh_path) if file_meta is None else meta.get("mesh", mesh_path.name)

    # SDF grid, from the content-keyed cache or built
    ranges = _grid_range(np.asarray(mesh.bounds), float(margin), float(resolution))
    folder = Path(cache_dir) if cache_dir is not None else _default_cache_dir()
    cfile = _cache_file(folder, mesh_hash, float(resolution), ranges)
    key = f"{mesh_hash} {float(resolution)!r} {ranges.tolist()!r}"
    grid = _load_cached_grid(cfile, key, resolution, ranges) if cfile.is_file() else None
    if grid is None:
        grid = _build_sdf_grid(mesh, float(resolution), ranges, key, cfile)

    pts, faces = _sample_surface(mesh, surface_spacing, n_surface_points, seed)
    normals = np.asarray(mesh.face_normals)[faces]
    contact = _contact_mask(meta["contact_region"], pts)
    if not contact.any():
        warnings.warn(f"contact region of {name} holds no surface points", stacklevel=2)
    return ObjectModel(
        meta["name"],
        mesh,
        meta,
        grid,
        ranges,
        resolution,
        pts,
        normals,
        faces,
        contact,
        cache_file=cfile,
        dtype=dtype,
        device=device,
    )
