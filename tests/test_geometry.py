"""Geometry checked against definitions, in float64."""

import math

import pytest
import torch
from helpers import random_rotations

from scope_torch import geometry as g

D = torch.float64


def random_transforms(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return g.make_transform(random_rotations(n, gen), torch.randn(n, 3, dtype=D, generator=gen))


def test_skew_is_cross_product():
    gen = torch.Generator().manual_seed(1)
    a, b = torch.randn(2, 100, 3, dtype=D, generator=gen)
    assert torch.allclose((g.skew(a) @ b[..., None])[..., 0], torch.linalg.cross(a, b))
    assert torch.allclose(g.skew(a), -g.skew(a).transpose(-1, -2))


def test_compose_invert_and_points():
    T1, T2 = random_transforms(50, 1), random_transforms(50, 2)
    pts = torch.randn(50, 7, 3, dtype=D, generator=torch.Generator().manual_seed(3))
    # composition acts as successive application
    a = g.transform_points(g.compose(T1, T2), pts)
    b = g.transform_points(T1, g.transform_points(T2, pts))
    assert torch.allclose(a, b, atol=1e-12)
    # inverse
    eye = torch.eye(4, dtype=D).expand(50, 4, 4)
    assert torch.allclose(g.compose(T1, g.invert(T1)), eye, atol=1e-12)
    assert torch.allclose(g.transform_points(g.invert(T1), g.transform_points(T1, pts)), pts)
    # against the homogeneous definition
    hom = torch.cat((pts, torch.ones_like(pts[..., :1])), -1)
    ref = (T1[:, None] @ hom[..., None])[..., :3, 0]
    assert torch.allclose(g.transform_points(T1, pts), ref, atol=1e-12)
    # broadcasting: one transform, many point sets
    assert g.transform_points(T1[0], pts).shape == (50, 7, 3)


def test_se2_round_trip_and_definition():
    gen = torch.Generator().manual_seed(4)
    xzt = torch.rand(200, 3, dtype=D, generator=gen) * 2 - 1
    xzt[:, 2] *= math.pi
    T = g.se2_to_matrix(xzt)
    assert torch.allclose(g.matrix_to_se2(T), xzt, atol=1e-12)
    # rotation about y keeps y fixed, translation has no y component
    y = torch.tensor([0.0, 1.0, 0.0], dtype=D)
    assert torch.allclose(T[:, :3, :3] @ y, y.expand(200, 3))
    assert torch.all(T[:, 1, 3] == 0)
    # theta is the angle of the rotated x axis measured from x towards -z (right hand about y)
    x_axis = T[:, :3, 0]
    assert torch.allclose(torch.atan2(-x_axis[:, 2], x_axis[:, 0]), xzt[:, 2], atol=1e-12)
    # composition of planar rotations adds angles
    a, b = g.se2_to_matrix(xzt[:100]), g.se2_to_matrix(xzt[100:])
    th = g.matrix_to_se2(a @ b)[:, 2]
    assert torch.allclose(g.wrap_angle(th - xzt[:100, 2] - xzt[100:, 2]), torch.zeros(100, dtype=D))


def test_wrench_adjoint_power_invariance():
    """twist_a . wrench_a == twist_b . wrench_b for the same rigid motion and force."""
    T = random_transforms(100, 5)
    gen = torch.Generator().manual_seed(6)
    twist_b, wrench_b = torch.randn(2, 100, 6, dtype=D, generator=gen)
    twist_a = (g.twist_adjoint(T) @ twist_b[..., None])[..., 0]
    wrench_a = (g.wrench_adjoint(T) @ wrench_b[..., None])[..., 0]
    assert torch.allclose((twist_a * wrench_a).sum(-1), (twist_b * wrench_b).sum(-1), atol=1e-10)
    assert torch.allclose(g.transform_wrench(T, wrench_b), wrench_a, atol=1e-12)
    # wrench adjoint is the inverse transpose of the twist adjoint
    eye = torch.eye(6, dtype=D).expand(100, 6, 6)
    assert torch.allclose(
        g.wrench_adjoint(T) @ g.twist_adjoint(T).transpose(-1, -2), eye, atol=1e-10
    )
    # composition: Ad(T1 T2) = Ad(T1) Ad(T2)
    T2 = random_transforms(100, 7)
    assert torch.allclose(
        g.wrench_adjoint(T @ T2), g.wrench_adjoint(T) @ g.wrench_adjoint(T2), atol=1e-10
    )


def test_wrench_adjoint_is_force_and_moment_about_origin():
    """A pure force f at point c (in b) becomes f_a = R f and m_a = (T c) x f_a."""
    T = random_transforms(20, 8)
    gen = torch.Generator().manual_seed(9)
    f_b, c_b = torch.randn(2, 20, 3, dtype=D, generator=gen)
    w_b = torch.cat((f_b, torch.linalg.cross(c_b, f_b)), -1)
    w_a = g.transform_wrench(T, w_b)
    c_a = g.transform_points(T, c_b[:, None])[:, 0]
    f_a = (T[:, :3, :3] @ f_b[..., None])[..., 0]
    assert torch.allclose(w_a[:, :3], f_a, atol=1e-12)
    assert torch.allclose(w_a[:, 3:], torch.linalg.cross(c_a, f_a), atol=1e-12)


def test_paper_adjoint_matches_inverse_transform():
    T = random_transforms(30, 10)
    R, p = T[:, :3, :3], T[:, :3, 3]
    assert torch.allclose(g.paper_adjoint(R, p), g.wrench_adjoint(g.invert(T)), atol=1e-12)


@pytest.mark.parametrize(
    "n",
    [
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [1e-18, 0.0, -1.0],
        [0.0, -1e-18, -1.0],
        [1.0, 0.0, 0.0],
        [0.3, -0.2, -0.9],
    ],
)
def test_rotation_from_z_special(n):
    n = torch.tensor(n, dtype=D)
    R = g.rotation_from_z(n)
    assert torch.isfinite(R).all()
    assert torch.allclose(R.T @ R, torch.eye(3, dtype=D), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.tensor(1.0, dtype=D))
    assert torch.allclose(R[:, 2], n / n.norm(), atol=1e-12)


def test_rotation_from_z_random_batch_and_errors():
    n = torch.randn(5, 40, 3, dtype=D, generator=torch.Generator().manual_seed(11))
    R = g.rotation_from_z(n)
    assert R.shape == (5, 40, 3, 3)
    assert torch.allclose(R[..., 2], n / n.norm(dim=-1, keepdim=True))
    assert torch.allclose(torch.linalg.det(R), torch.ones(5, 40, dtype=D))
    with pytest.raises(ValueError, match="zero-length"):
        g.rotation_from_z(torch.zeros(3, dtype=D))


def test_gradients_flow():
    xzt = torch.tensor([0.01, -0.02, 0.3], dtype=D, requires_grad=True)
    pts = torch.randn(5, 3, dtype=D)
    assert torch.autograd.gradcheck(lambda v: g.transform_points(g.se2_to_matrix(v), pts), (xzt,))
    n = torch.tensor([0.2, -0.1, -0.95], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(g.rotation_from_z, (n,))


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        g.skew(torch.zeros(4))
    with pytest.raises(ValueError, match="points"):
        g.transform_points(torch.eye(4), torch.zeros(5, 2))
    with pytest.raises(ValueError, match="T_a_b"):
        g.wrench_adjoint(torch.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        g.check_transform(torch.full((4, 4), float("nan")))
    bad = torch.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="not a rigid transform"):
        g.check_transform(bad)


def test_se2_weighted_mean_circular():
    xzt = torch.tensor([[0.0, 0.0, math.pi - 0.1], [0.02, 0.04, -math.pi + 0.1]], dtype=D)
    m = g.se2_weighted_mean(xzt, torch.tensor([1.0, 1.0], dtype=D))
    assert m[:2].tolist() == pytest.approx([0.01, 0.02])
    assert abs(abs(float(m[2])) - math.pi) < 1e-12  # wraps through pi, not 0
    m = g.se2_weighted_mean(xzt[:, [0, 1, 2]] * torch.tensor([1, 1, 0.0]), torch.tensor([3.0, 1.0]))
    assert m[:2].tolist() == pytest.approx([0.005, 0.01])
