"""Tests for scope_torch.objects: shipped meshes, SDF grid, surface samples, cache, errors."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest
import torch
import trimesh

from scope_torch import objects as so
from scope_torch._paths import REPO_ROOT, objects_dir
from scope_torch.objects import load_object

NAMES = ["hex_key", "wrench", "poker"]
HEX_R = 0.005
HEX_RC = 2 * HEX_R / math.sqrt(3)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sdf_cache")


@pytest.fixture(scope="module")
def objs(cache):
    """The shipped objects at the default 1 mm grid (cold builds into a fresh cache)."""
    return {n: load_object(n, cache_dir=cache) for n in NAMES}


def _rand_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)


# ---------------------------------------------------------------------------------------------
# shipped files
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_shipped_mesh_and_metadata(name):
    meta = json.loads((objects_dir() / f"{name}.json").read_text())
    mesh = trimesh.load(objects_dir() / meta["mesh"], force="mesh", process=True)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert meta["name"] == name
    np.testing.assert_array_equal(meta["T_ee_obj_nominal"], np.eye(4))
    assert meta["mesh_sha256"] == so.mesh_content_hash(mesh)
    assert meta["grasp_width"] == pytest.approx(0.01)
    # fingers at y = +-width/2 squeeze the object: its y extent is the grasp width
    assert mesh.bounds[:, 1] == pytest.approx([-0.005, 0.005], abs=1e-9)
    # nothing reaches into the palm / finger bodies (z < -1 cm) near the fingers (18 mm pads);
    # only the wrench's head does, 23 mm or more ahead of the grasp along x
    low = mesh.vertices[mesh.vertices[:, 2] < -0.01 - 1e-9]
    assert (np.abs(low[:, 0]) > 0.02).all()
    assert len(low) == 0 or name == "wrench"
    assert meta["radius_of_gyration_computed"] == pytest.approx(
        so.radius_of_gyration(mesh), abs=2e-6
    )
    paper = {"wrench": 0.05, "poker": 0.0525}
    if name in paper:
        assert meta["radius_of_gyration"] == paper[name]
    else:
        assert meta["radius_of_gyration"] == meta["radius_of_gyration_computed"]


def test_hex_key_dimensions(objs):
    o = objs["hex_key"]
    lo, hi = o.mesh.bounds
    # long arm 70 mm along x with its free end 20 mm behind the grasp; short arm 40 mm in +z
    np.testing.assert_allclose(lo, [-0.02, -HEX_R, -HEX_RC], atol=1e-9)
    np.testing.assert_allclose(hi, [0.05, HEX_R, 0.04 - HEX_RC], atol=1e-9)
    # the long arm's cross-section is a hexagon with inradius 5 mm (area 2 sqrt(3) r^2)
    sec = o.mesh.section(plane_origin=[0.0, 0, 0], plane_normal=[1, 0, 0])
    poly, _ = sec.to_2D()
    assert poly.area == pytest.approx(2 * math.sqrt(3) * HEX_R**2, rel=1e-6)
    # grasp point on the long arm's axis: nearest surface = a flat, 5 mm away
    d, _ = o.sdf(torch.zeros(1, 3, dtype=torch.float64))
    # (the axis is the medial ridge of the SDF, where interpolation errs the most)
    assert d.item() == pytest.approx(-HEX_R, abs=o.sdf_error_bound)
    assert o.grasp_width == pytest.approx(2 * HEX_R)
    # short arm: a hexagon too, cut horizontally
    sec = o.mesh.section(plane_origin=[0, 0, 0.02], plane_normal=[0, 0, 1])
    assert sec.to_2D()[0].area == pytest.approx(2 * math.sqrt(3) * HEX_R**2, rel=1e-6)
    assert o.contact_region.all()


def test_wrench_dimensions(objs):
    o = objs["wrench"]
    lo, hi = o.mesh.bounds
    np.testing.assert_allclose(hi - lo, [0.100, 0.010, 0.025], atol=1e-8)
    np.testing.assert_allclose(o.mesh.center_mass, 0.0, atol=1e-7)  # grasped at the COM
    d, _ = o.sdf(torch.zeros(1, 3, dtype=torch.float64))
    assert d.item() < -0.004  # the COM lies in the material (handle)
    # an open-end wrench, not a box: the jaw opening at the +x end is empty
    jaw = torch.tensor([[hi[0] - 0.004, 0.0, 0.0]], dtype=torch.float64)
    assert o.sdf(jaw)[0].item() > 0.003
    assert o.mesh.volume < 0.6 * np.prod(hi - lo)
    assert o.radius_of_gyration == 0.05
    assert o.contact_region.all()


def test_poker_dimensions(objs):
    o = objs["poker"]
    lo, hi = o.mesh.bounds
    np.testing.assert_allclose(lo, [-0.01, -0.005, -0.01], atol=1e-8)
    np.testing.assert_allclose(hi, [0.01, 0.005, 0.11], atol=1e-8)
    pts = torch.tensor(
        [[0, 0, 0.06], [0, 0, 0.11 - 0.004], [0, 0, 0.0]], dtype=torch.float64
    )  # rod axis, tip centre, disk centre
    d, _ = o.sdf(pts)
    np.testing.assert_allclose(d.numpy(), [-0.004, -0.004, -0.005], atol=3e-4)
    # contacts only on the tip: the rod's last 2 cm
    cp = o.contact_points
    assert 10 < len(cp) < 0.3 * len(o.surface_points)
    assert (cp[:, 2] >= 0.09).all()
    assert (o.surface_points[~o.contact_region][:, 2] < 0.09).all()
    assert o.radius_of_gyration == 0.0525
    assert o.radius_of_gyration_computed == pytest.approx(0.0525, rel=0.05)


def test_make_objects_reproduces_shipped_files(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "make_objects", REPO_ROOT / "scripts" / "make_objects.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.build_all(tmp_path)
    for name in NAMES:
        # Geometry, not bytes. Between numpy/manifold3d releases the last printed digit of a
        # vertex moves (a 1e-9 m change), and manifold3d 4 triangulates the flat caps of the
        # wrench and the poker differently (same vertices, same surface, other triangles). So:
        # the same vertices in the same order within 1e-7 m (a hundred times the print rounding,
        # far below the 1.5 mm surface-sample spacing), the same number of faces and the same
        # topology (Euler number, watertight), the same area and volume, and the same surface:
        # every face centroid of each mesh within 1e-7 m of the other mesh's surface, so a moved
        # or missing face fails while a re-triangulated planar polygon passes.
        new, old = (
            trimesh.load(d / f"{name}.obj", process=False, force="mesh")
            for d in (tmp_path, objects_dir())
        )
        np.testing.assert_allclose(new.vertices, old.vertices, rtol=0, atol=1e-7, err_msg=name)
        assert new.faces.shape == old.faces.shape, name
        assert new.euler_number == old.euler_number and new.is_watertight and old.is_watertight
        assert new.area == pytest.approx(old.area, rel=1e-6), name
        assert new.volume == pytest.approx(old.volume, rel=1e-6), name
        for a, b in ((new, old), (old, new)):
            dist = trimesh.proximity.closest_point(b, a.triangles_center)[1]
            assert float(dist.max()) < 1e-7, (name, float(dist.max()))
        metas = [json.loads((d / f"{name}.json").read_text()) for d in (tmp_path, objects_dir())]
        for d, meta in zip((tmp_path, objects_dir()), metas, strict=True):
            # the hash of the mesh's own vertex and face arrays: each file's, of its own mesh
            mesh = so._load_mesh(d / f"{name}.obj")  # the loader load_object checks it with
            assert meta["mesh_sha256"] == so.mesh_content_hash(mesh), (name, d)
            meta.pop("mesh_sha256")
        _assert_same_metadata(*metas, name)


def _assert_same_metadata(a, b, where: str) -> None:
    """Equal JSON trees; floats (figures computed from the mesh) within 1e-7 absolute."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, sorted(set(a) ^ set(b)))
        for k in a:
            _assert_same_metadata(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_metadata(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=0, abs=1e-7), where
    else:
        assert a == b, where


# ---------------------------------------------------------------------------------------------
# SDF values and gradients
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_sdf_matches_trimesh(objs, name):
    o = objs[name]
    rng = np.random.default_rng(1)
    n = 300 if name == "poker" else 600  # trimesh's signed_distance is slow on many faces
    uniform = rng.uniform(o.grid_range[:, 0], o.grid_range[:, 1], size=(n, 3))
    sp = o.surface_points.numpy()
    near = sp[rng.integers(len(sp), size=n)] + rng.normal(scale=0.003, size=(n, 3))
    pts = np.concatenate([uniform, near])
    ref = -trimesh.proximity.signed_distance(o.mesh, pts)  # trimesh: positive inside
    d, _ = o.sdf(torch.from_numpy(pts))
    err = np.abs(d.numpy() - ref)
    assert err.max() <= o.sdf_error_bound, err.max()
    assert o.sdf_error_bound == pytest.approx(math.sqrt(3) / 2 * 0.001)
    # and the inside/outside classification is right away from the surface
    far = np.abs(ref) > o.sdf_error_bound
    assert np.all(np.sign(d.numpy()[far]) == np.sign(ref[far]))


def _near_surface_points(o, rng, n, lo=0.001, hi=0.003):
    """Points 1-3 mm outside flat/smooth surface patches, kept away from edges: the true SDF
    there is smooth, the closest point being the sample's own face."""
    sp, nn = o.surface_points.numpy(), o.surface_normals.numpy()
    idx = rng.permutation(len(sp))
    off = rng.uniform(lo, hi, size=len(sp))
    p = sp[idx] + off[:, None] * nn[idx]
    closest, dist, tri = trimesh.proximity.closest_point(o.mesh, p)
    ok = np.abs(dist - off) < 1e-6  # nearest feature is the sample's own patch
    return p[ok][:n], nn[idx][ok][:n]


@pytest.mark.parametrize("name", ["hex_key", "wrench"])
def test_sdf_gradient_fd_autograd_and_true_normal(objs, name):
    o = objs[name]
    rng = np.random.default_rng(2)
    p_np, n_np = _near_surface_points(o, rng, 200)
    p = torch.from_numpy(p_np).requires_grad_(True)
    d, g = o.sdf(p)
    assert d.dtype == g.dtype == torch.float64
    # autograd through the float64 inputs gives the returned gradient
    (g_auto,) = torch.autograd.grad(d.sum(), p)
    torch.testing.assert_close(g_auto, g, rtol=1e-9, atol=1e-9)
    # central finite differences of the values (eps well inside a grid cell)
    eps = 1e-7
    fd = torch.empty_like(g)
    with torch.no_grad():
        for k in range(3):
            e = torch.zeros(3, dtype=torch.float64)
            e[k] = eps
            fd[:, k] = (o.sdf(p + e)[0] - o.sdf(p - e)[0]) / (2 * eps)
    assert len(p) >= 150
    bad = (fd - g).norm(dim=-1) > 1e-5
    assert bad.float().mean() < 0.03  # only points within eps of a cell face may disagree
    # the interpolant's gradient is close to the true outward normal there
    cos = torch.nn.functional.cosine_similarity(g.detach(), torch.from_numpy(n_np), dim=-1)
    assert (cos > 0.95).float().mean() > 0.95 and cos.min() > 0.7
    assert g.detach().norm(dim=-1).sub(1).abs().median() < 0.05


def test_sdf_gradcheck_and_second_order(objs):
    o = objs["hex_key"]
    p = torch.tensor(
        # inside, inside, outside the grid box in x; none on a cell face (the interpolant is
        # only C0 across those)
        [[0.0123, 0.0071, 0.0011], [0.03, -0.0043, 0.0021], [0.0813, 0.01037, 0.0301]],
        dtype=torch.float64,
        requires_grad=True,
    )
    assert torch.autograd.gradcheck(lambda x: o.sdf(x)[0], (p,), eps=1e-7, atol=1e-5)
    # the returned gradient is itself differentiable (plain torch ops)
    _, g = o.sdf(p)
    (h,) = torch.autograd.grad(g.sum(), p)
    assert torch.isfinite(h).all()


def test_sdf_outside_grid_box(objs):
    o = objs["wrench"]
    lo, hi = o.grid_range[:, 0], o.grid_range[:, 1]
    far = torch.tensor(
        [[1.0, 0, 0], [0, -5.0, 0], [100.0, 100.0, -100.0], [0, 0, 1e6]], dtype=torch.float64
    )
    d, g = o.sdf(far)
    bbox_dist = np.linalg.norm(
        np.maximum(0, np.maximum(o.mesh.bounds[0] - far.numpy(), far.numpy() - o.mesh.bounds[1])),
        axis=1,
    )
    assert (d.numpy() >= bbox_dist - 1e-6).all()  # positive, never inside
    assert (d.numpy() <= np.linalg.norm(far.numpy(), axis=1) + 0.06).all()
    torch.testing.assert_close(
        g.norm(dim=-1), torch.ones(4, dtype=torch.float64), atol=1e-6, rtol=0
    )
    # continuous across the box boundary
    x0 = torch.tensor([[hi[0], 0.001, 0.002]], dtype=torch.float64)
    step = torch.tensor([[1e-9, 0, 0]], dtype=torch.float64)
    assert abs(o.sdf(x0 + step)[0] - o.sdf(x0 - step)[0]).item() < 1e-8
    # FD consistency out there too
    p = torch.tensor([[hi[0] + 0.01, 0.004, lo[2] - 0.02]], dtype=torch.float64, requires_grad=True)
    d, g = o.sdf(p)
    (ga,) = torch.autograd.grad(d.sum(), p)
    torch.testing.assert_close(ga, g)


@pytest.mark.parametrize("name", NAMES)
def test_normals_outward_and_surface_on_zero_level(objs, name):
    o = objs[name]
    p, n = o.surface_points, o.surface_normals
    assert p.dtype == n.dtype == torch.float64 and p.shape == n.shape and p.shape[1] == 3
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(len(n), dtype=torch.float64))
    d_out, _ = o.sdf(p + 0.002 * n)
    d_in, _ = o.sdf(p - 0.002 * n)
    assert (d_out > d_in).all()
    assert (d_out > 0).all()
    # 2 mm inwards is inside, except near sharp edges and the wrench's thin jaw tips
    assert (d_in < 0).float().mean() > 0.98
    d, _ = o.sdf(p)
    assert d.abs().max() < o.sdf_error_bound


def test_sdf_dtypes_shapes_and_bad_points(objs):
    o = objs["poker"]
    rng = np.random.default_rng(3)
    base = torch.from_numpy(rng.uniform(o.grid_range[:, 0], o.grid_range[:, 1], size=(2, 5, 3)))
    d64, g64 = o.sdf(base)
    assert d64.shape == (2, 5) and g64.shape == (2, 5, 3)
    for dt in (torch.float32, torch.float16, torch.bfloat16):
        d, g = o.sdf(base.to(dt))
        assert d.dtype == g.dtype == dt and d.shape == (2, 5)
        tol = 1e-6 if dt == torch.float32 else 2e-3
        torch.testing.assert_close(d.double(), d64, atol=tol, rtol=0)
    d1, g1 = o.sdf(base[0, 0])  # a single point, shape (3,)
    assert d1.shape == () and g1.shape == (3,)
    assert o.sdf(base, compute_grad=False)[1] is None
    assert o.sdf(torch.zeros(0, 3))[0].shape == (0,)
    assert o.sdf(base.numpy())[0].dtype == torch.float64  # array-likes are accepted
    # bad inputs
    for bad in (float("nan"), float("inf"), -float("inf")):
        x = base.clone()
        x[1, 2, 0] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            o.sdf(x)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        o.sdf(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        o.sdf(torch.tensor(1.0))
    with pytest.raises(TypeError, match="floating-point"):
        o.sdf(torch.zeros(4, 3, dtype=torch.long))


def test_to_dtype_device(objs):
    o = objs["hex_key"]
    o32 = o.to(dtype=torch.float32)
    assert o32.surface_points.dtype == o32.surface_normals.dtype == torch.float32
    assert o32.T_ee_obj_nominal.dtype == o32.bounds.dtype == torch.float32
    assert o.surface_points.dtype == torch.float64  # the original is untouched
    assert o32.grid.data_ptr() == o.grid.data_ptr()  # the grid is shared, not copied
    d, _ = o32.sdf(o32.surface_points)
    assert d.dtype == torch.float32
    assert o.to(device="cpu").device == torch.device("cpu")
    assert o.bounds.shape == (2, 3) and o.T_ee_obj_nominal.shape == (4, 4)
    assert "hex_key" in repr(o)


# ---------------------------------------------------------------------------------------------
# surface samples
# ---------------------------------------------------------------------------------------------
def test_surface_sampling_spacing_and_determinism(objs, cache):
    from scipy.spatial import cKDTree

    o = objs["wrench"]
    p = o.surface_points.numpy()
    nn = cKDTree(p).query(p, k=2)[0][:, 1]
    assert nn.min() >= 0.0015 - 1e-12
    assert 0.0015 <= nn.mean() <= 0.0022 and nn.max() < 0.0035
    again = load_object("wrench", cache_dir=cache)
    torch.testing.assert_close(again.surface_points, o.surface_points, rtol=0, atol=0)
    other = load_object("wrench", cache_dir=cache, seed=1)
    assert not torch.equal(other.surface_points[:10], o.surface_points[:10])
    exact = load_object("wrench", cache_dir=cache, n_surface_points=300)
    assert exact.surface_points.shape == (300, 3)
    # face indices are consistent with the normals
    np.testing.assert_allclose(
        o.mesh.face_normals[o.surface_face_index.numpy()], o.surface_normals.numpy()
    )
    counts = {n: len(objs[n].surface_points) for n in NAMES}
    assert all(300 < c < 3000 for c in counts.values()), counts


# ---------------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------------
def test_cache_reuse_and_invalidation(tmp_path, monkeypatch):
    builds = []
    real_build = so._build_sdf_grid

    def counting_build(*args, **kwargs):
        builds.append(args[-1])
        return real_build(*args, **kwargs)

    monkeypatch.setattr(so, "_build_sdf_grid", counting_build)
    cache = tmp_path / "cache"
    mesh = trimesh.creation.box(extents=(0.03, 0.01, 0.02))
    path = tmp_path / "box.stl"
    mesh.export(path)
    a = load_object(path, resolution=0.002, cache_dir=cache)
    assert len(builds) == 1 and a.cache_file.is_file()
    b = load_object(path, resolution=0.002, cache_dir=cache)
    assert len(builds) == 1  # reused
    assert b.cache_file == a.cache_file and torch.equal(a.grid, b.grid)
    # the environment variable is honoured when no cache_dir is given
    monkeypatch.setenv("SCOPE_TORCH_CACHE", str(cache))
    load_object(path, resolution=0.002)
    assert len(builds) == 1
    # another resolution or margin: another grid
    load_object(path, resolution=0.0025, cache_dir=cache)
    load_object(path, resolution=0.002, margin=0.03, cache_dir=cache)
    assert len(builds) == 3
    # a modified mesh with the same file name and the same bounds gets a new grid
    dented = mesh.copy()
    top = np.flatnonzero(np.isclose(dented.vertices[:, 2], 0.01))
    dented.vertices[top[0]] += [0.0, 0.0, -0.004]  # bounds unchanged: only the hash differs
    assert np.allclose(dented.bounds, mesh.bounds)
    dented.export(path)
    c = load_object(path, resolution=0.002, cache_dir=cache)
    assert len(builds) == 4 and c.cache_file != a.cache_file
    assert not torch.equal(c.grid, a.grid)
    # a corrupt cache file is rebuilt, not trusted
    c.cache_file.write_bytes(b"not a torch file")
    load_object(path, resolution=0.002, cache_dir=cache)
    assert len(builds) == 5
    assert not list(cache.glob(".*.tmp"))  # no temporary files left behind
    # builds are deterministic: a fresh cache gives the same grid, bit for bit
    d = load_object(path, resolution=0.002, cache_dir=tmp_path / "other")
    assert len(builds) == 6 and torch.equal(d.grid, c.grid)


# ---------------------------------------------------------------------------------------------
# user meshes
# ---------------------------------------------------------------------------------------------
def test_user_mesh_principal_axes(tmp_path, cache):
    rng = np.random.default_rng(4)
    ext = np.array([0.02, 0.08, 0.05])  # thinnest, longest, middle in the file's frame
    box = trimesh.creation.box(extents=ext)
    T_file = _rand_rotation(rng)
    T_file[:3, 3] = [0.3, -0.1, 0.05]
    box.apply_transform(T_file)
    path = tmp_path / "plate.ply"
    box.export(path)
    o = load_object(path, resolution=0.002, cache_dir=cache)
    T = o.T_ee_obj_nominal.numpy()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.linalg.det(T[:3, :3]) > 0
    in_e = trimesh.transform_points(o.mesh.vertices, T)
    np.testing.assert_allclose(in_e.mean(axis=0), 0.0, atol=1e-7)  # COM at the grasp point
    np.testing.assert_allclose(in_e.max(0) - in_e.min(0), [0.08, 0.02, 0.05], atol=1e-7)
    assert o.grasp_width == pytest.approx(0.02)
    # box about y through its centre: I_yy = m (a^2 + c^2) / 12
    assert o.radius_of_gyration == pytest.approx(math.sqrt((0.08**2 + 0.05**2) / 12))
    assert o.radius_of_gyration_computed == o.radius_of_gyration
    assert o.contact_region.all() and o.name == "plate"
    # the mesh itself stays in its file's frame; SDF and samples are in that frame
    assert np.allclose(o.mesh.centroid, [0.3, -0.1, 0.05])
    assert o.sdf(torch.tensor([[0.3, -0.1, 0.05]]))[0].item() == pytest.approx(-0.01, abs=1e-3)

    # a capsule: the longest axis goes to x
    cap = trimesh.creation.capsule(height=0.06, radius=0.01, count=[16, 16])
    cap.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 1, 0]))
    cpath = tmp_path / "capsule.obj"
    cap.export(cpath)
    oc = load_object(cpath, resolution=0.002, cache_dir=cache)
    in_e = trimesh.transform_points(oc.mesh.vertices, oc.T_ee_obj_nominal.numpy())
    e = in_e.max(0) - in_e.min(0)
    assert e[0] == pytest.approx(0.08, abs=1e-3) and e[0] > 1.5 * max(e[1], e[2])
    np.testing.assert_allclose(
        trimesh.transform_points([oc.mesh.center_mass], oc.T_ee_obj_nominal.numpy()), 0, atol=1e-9
    )

    # explicit metadata: a dict overrides, missing keys get defaults
    om = load_object(path, resolution=0.002, cache_dir=cache, metadata={"grasp_width": 0.03})
    assert om.grasp_width == 0.03 and om.radius_of_gyration == pytest.approx(o.radius_of_gyration)
    # a metadata JSON naming its mesh, with a tip-only contact region
    meta = {
        "name": "plate_tip",
        "mesh": "plate.ply",
        "T_ee_obj_nominal": np.eye(4).tolist(),
        "contact_region": {"type": "sphere", "center": box.vertices[0].tolist(), "radius": 0.01},
    }
    (tmp_path / "plate_tip.json").write_text(json.dumps(meta))
    oj = load_object(tmp_path / "plate_tip.json", resolution=0.002, cache_dir=cache)
    assert oj.name == "plate_tip" and np.allclose(oj.T_ee_obj_nominal.numpy(), np.eye(4))
    assert 0 < oj.contact_region.sum() < len(oj.surface_points)
    assert (oj.contact_points - torch.tensor(box.vertices[0])).norm(dim=-1).max() <= 0.01
    # a metadata dict with T_ee_obj: grasp width measured along that frame's y
    ow = load_object(
        path, resolution=0.002, cache_dir=cache, metadata={"T_ee_obj_nominal": np.eye(4).tolist()}
    )
    yv = ow.mesh.vertices[:, 1]
    assert ow.grasp_width == pytest.approx(yv.max() - yv.min())


# ---------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------
def test_errors(tmp_path, cache):
    with pytest.raises(ValueError, match="unknown object 'spanner'.*hex_key.*poker.*wrench"):
        load_object("spanner", cache_dir=cache)
    with pytest.raises(FileNotFoundError, match="missing.obj"):
        load_object(tmp_path / "missing.obj", cache_dir=cache)
    with pytest.raises(FileNotFoundError):
        load_object(str(tmp_path / "missing.json"), cache_dir=cache)
    # a box with one face removed: open
    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    open_box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    p = tmp_path / "open_box.obj"
    open_box.export(p)
    with pytest.raises(ValueError, match=r"not watertight.*boundary edges"):
        load_object(p, cache_dir=cache)
    # not a mesh at all
    junk = tmp_path / "junk.stl"
    junk.write_text("solid nothing\nendsolid nothing\n")
    with pytest.raises(ValueError):
        load_object(junk, cache_dir=cache)
    # a metadata JSON without a mesh entry
    (tmp_path / "nomesh.json").write_text("{}")
    with pytest.raises(ValueError, match="no 'mesh'"):
        load_object(tmp_path / "nomesh.json", cache_dir=cache)
    # bad contact region type / bad T
    box.export(tmp_path / "box.obj")
    with pytest.raises(ValueError, match="contact_region"):
        load_object(
            tmp_path / "box.obj",
            resolution=0.002,
            cache_dir=cache,
            metadata={"contact_region": {"type": "cone"}},
        )
    with pytest.raises(ValueError, match="T_ee_obj_nominal"):
        load_object(
            tmp_path / "box.obj",
            resolution=0.002,
            cache_dir=cache,
            metadata={"T_ee_obj_nominal": np.diag([1, 1, -1, 1]).tolist()},
        )
    with pytest.raises(ValueError, match="resolution"):
        load_object("wrench", resolution=0.0, cache_dir=cache)


def test_inside_out_mesh_is_inverted_with_a_warning(tmp_path, cache):
    box = trimesh.creation.box(extents=(0.02, 0.01, 0.03))
    box.invert()
    p = tmp_path / "inv.obj"
    box.export(p)
    with pytest.warns(UserWarning, match="inside out"):
        o = load_object(p, resolution=0.002, cache_dir=cache)
    assert o.sdf(torch.zeros(1, 3))[0].item() < 0
    d_out = o.sdf(o.surface_points + 0.002 * o.surface_normals)[0]
    assert (d_out > 0).all()


def test_sdf_lipschitz_bounds_the_interpolant(objs):
    """The constant the kernels prune with really bounds |d(p) - d(q)| / |p - q| inside the
    grid box (random close pairs across many cells), and is ~sqrt(3) for a distance grid."""
    g = torch.Generator().manual_seed(3)
    for o in objs.values():
        L = o.sdf_lipschitz
        assert math.sqrt(3.0) * 0.99 < L < 2.0  # node differences of a distance function
        lo = torch.as_tensor(o.grid_range[:, 0])
        hi = torch.as_tensor(o.grid_range[:, 1])
        p = lo + (hi - lo) * torch.rand(20000, 3, generator=g, dtype=torch.float64)
        q = p + 0.5 * o.resolution * torch.randn(20000, 3, generator=g, dtype=torch.float64)
        q = torch.minimum(torch.maximum(q, lo), hi)
        dp, _ = o.sdf(p, compute_grad=False)
        dq, _ = o.sdf(q, compute_grad=False)
        ratio = (dp - dq).abs() / (p - q).norm(dim=-1).clamp_min(1e-12)
        assert float(ratio.max()) <= L * (1 + 1e-9)
        assert float(ratio.max()) > 0.5  # the test sees real slopes, not flat regions


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_min_sdf_fast_and_clustered_equal_eager(objs, dtype):
    """ObjectModel.min_sdf: the fused kernel (with and without cluster pruning) against the
    eager ``sdf(...).min(-1)`` on placements near and far from the object: the same minimum
    (float64 within 1e-12 m: the same interpolation formula, the transform's products in
    another order; float32 within 1e-6 m) at the same point index."""
    from scope_torch import fast
    from scope_torch import geometry as geo
    from scope_torch.point_index import PointClusters

    if not fast.available():
        pytest.skip("scope_torch.fast kernels unavailable (no compiler)")
    tool, poker = objs["wrench"], objs["poker"]
    pts = poker.surface_points.to(dtype)
    g = torch.Generator().manual_seed(5)
    xzt = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.3, 0.3, 6.0], dtype=torch.float64
    )
    T = (geo.se2_to_matrix(xzt)).to(dtype)
    clusters = PointClusters(pts)
    with fast.use_fast(False):
        v0, i0 = tool.min_sdf(T, pts)
    with fast.use_fast(True):
        v1, i1 = tool.min_sdf(T, pts)
        v2, i2 = tool.min_sdf(T, pts, clusters)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert bool((v0 < 0).any()) and bool((v0 > 0.01).any())  # inside and far placements
    for v, i in ((v1, i1), (v2, i2)):
        assert torch.allclose(v, v0, atol=tol, rtol=0)
        if dtype == torch.float64:
            assert torch.equal(i, i0)
    with pytest.raises(ValueError, match="T must have shape"):
        tool.min_sdf(T[:, :3], pts)
    with pytest.raises(ValueError, match="points must have shape"):
        tool.min_sdf(T, pts[None])
