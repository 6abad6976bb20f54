"""A point set at many rigid placements: clusters with bounding spheres, so that an object's
SDF is looked up only where a point can be inside (penetration areas, counts, depths, and the
deepest point), with the fused kernels of :mod:`scope_torch.fast` on the CPU."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from . import fast
from . import geometry as geo

__all__ = ["PointClusters", "point_clusters", "derived_table", "surface_clusters"]


class PointClusters:
    """A point set (the poker's surface samples), optionally with a weight (area) per point, in
    small clusters with bounding spheres, to evaluate an object's SDF at many rigid placements of
    it without querying the points that cannot be inside.

    For placements ``T_rel (..., 4, 4)`` (points into the object's frame) a cluster is placed
    only if its sphere comes within one SDF grid cell (plus the threshold asked for) of the
    object mesh's bounding box, and only its points within that padded box are looked up. A
    point farther than one grid cell plus ``threshold`` outside the box sits in a cell whose
    eight nodes are all farther than ``threshold`` from the mesh, where the trilinear SDF
    exceeds ``threshold``: counts, areas and depths below the threshold are exactly those of a
    query of every point (tested). Objects without ``bounds`` and ``resolution`` get every point
    queried.
    """

    def __init__(
        self, pts: torch.Tensor, cell: float = 0.01, weights: torch.Tensor | None = None
    ) -> None:
        pts = pts.detach()
        self.points = pts
        self.weights = (
            torch.ones(pts.shape[0], dtype=pts.dtype)
            if weights is None
            else weights.detach().to(pts.dtype).reshape(pts.shape[0])
        )
        key = torch.floor((pts - pts.amin(0)) / cell).long()
        _, cid = torch.unique(key, dim=0, return_inverse=True)
        n_c = int(cid.max()) + 1
        order = torch.argsort(cid, stable=True)
        counts = torch.bincount(cid, minlength=n_c)
        slot = torch.arange(pts.shape[0]) - torch.repeat_interleave(
            torch.cumsum(counts, 0) - counts, counts
        )
        p_max = int(counts.max())
        self.members = torch.zeros(n_c, p_max, dtype=torch.long)
        self.mask = torch.zeros(n_c, p_max, dtype=torch.bool)
        self.members[cid[order], slot] = order
        self.mask[cid[order], slot] = True
        self.centres = torch.zeros(n_c, 3, dtype=pts.dtype).index_add_(0, cid, pts) / counts[
            :, None
        ].to(pts.dtype)
        self.radii = torch.zeros(n_c, dtype=pts.dtype).scatter_reduce_(
            0, cid, (pts - self.centres[cid]).norm(dim=-1), reduce="amax"
        )
        self._fast: dict[torch.dtype, tuple[torch.Tensor, ...]] = {}  # the kernel's layout

    def sdf_where_below_possible(
        self,
        T_rel: torch.Tensor,
        obj: Any,
        mask: torch.Tensor | None = None,
        threshold: float = 0.0,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[int, ...]]:
        """``(placement (n,), point (n,), sdf (n,), batch)``: the SDF values of the placed points
        that can be below ``threshold`` (m, >= 0 for the pruning to be exact; a negative one is
        treated as 0), with the flat index of their placement in ``batch`` (``T_rel``'s batch
        shape broadcast with ``mask``'s) and the index of the point; placements where ``mask``
        is False are skipped."""
        batch = tuple(T_rel.shape[:-2]) if mask is None else tuple(mask.shape)
        T_flat = T_rel.expand(*batch, 4, 4).reshape(-1, 4, 4)
        pts = self.points.to(T_rel)
        bounds = getattr(obj, "bounds", None)
        res = getattr(obj, "resolution", None)
        if bounds is None or res is None:
            d, _ = obj.sdf(geo.transform_points(T_flat, pts), compute_grad=False)
            place = torch.arange(T_flat.shape[0], device=T_rel.device)[:, None].expand_as(d)
            point = torch.arange(pts.shape[0], device=T_rel.device)[None, :].expand_as(d)
            if mask is not None:
                keep = mask.reshape(-1)
                d, place, point = d[keep], place[keep], point[keep]
            return place.reshape(-1), point.reshape(-1), d.reshape(-1), batch
        b = torch.as_tensor(bounds).to(T_rel)
        pad = 1.001 * float(res) + max(float(threshold), 0.0)
        lo, hi = b[0] - pad, b[1] + pad
        c = geo.transform_points(T_flat, self.centres.to(T_rel))  # (S, C, 3)
        gap = (lo - c).clamp(min=0) + (c - hi).clamp(min=0)
        near = gap.square().sum(-1) <= self.radii.to(T_rel).square()  # (S, C)
        if mask is not None:
            near = near & mask.reshape(-1, 1)
        hit = near.nonzero()  # (K, 2): placement, cluster
        empty = torch.zeros(0, dtype=T_rel.dtype, device=T_rel.device)
        if hit.shape[0] == 0:
            return hit[:, 0], hit[:, 1], empty, batch
        members = self.members.to(T_rel.device)[hit[:, 1]]  # (K, P)
        valid = self.mask.to(T_rel.device)[hit[:, 1]]
        q = geo.transform_points(T_flat[hit[:, 0]], pts[members])  # (K, P, 3)
        k_idx, p_idx = (valid & ((q >= lo) & (q <= hi)).all(-1)).nonzero(as_tuple=True)
        if k_idx.numel() == 0:
            return hit[:0, 0], hit[:0, 1], empty, batch
        d, _ = obj.sdf(q[k_idx, p_idx], compute_grad=False)
        return hit[k_idx, 0], members[k_idx, p_idx], d, batch

    def sdf_where_negative_possible(
        self, T_rel: torch.Tensor, obj: Any, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...]]:
        """``(placement (n,), sdf (n,), batch)``: :meth:`sdf_where_below_possible` at 0."""
        place, _, d, batch = self.sdf_where_below_possible(T_rel, obj, mask)
        return place, d, batch

    def area_below(
        self,
        T_rel: torch.Tensor,
        obj: Any,
        threshold: float = 0.0,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(...)``: the summed weights (areas) of the points whose SDF in ``obj`` is below
        ``threshold`` (m) per placement (0 where ``mask`` is False). On the CPU this is one
        fused kernel call (:mod:`scope_torch.fast`) where it is available: the same clusters,
        box test and trilinear SDF, point by point."""
        fast_out = self._area_below_fast(T_rel, obj, threshold, mask)
        if fast_out is not None:
            return fast_out
        place, point, d, batch = self.sdf_where_below_possible(T_rel, obj, mask, threshold)
        w = self.weights.to(device=T_rel.device, dtype=T_rel.dtype)[point]
        n = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return n.index_add_(0, place, (d < threshold).to(T_rel.dtype) * w).reshape(batch)

    def _area_below_fast(
        self, T_rel: torch.Tensor, obj: Any, threshold: float, mask: torch.Tensor | None
    ) -> torch.Tensor | None:
        grid = getattr(obj, "_grid_flat", None)
        bounds = getattr(obj, "bounds", None)
        if (
            grid is None
            or bounds is None
            or T_rel.device.type != "cpu"
            or grid.device.type != "cpu"
            or T_rel.dtype not in (torch.float32, torch.float64)
        ):
            return None
        if not fast.enabled():
            return None
        batch = tuple(T_rel.shape[:-2]) if mask is None else tuple(mask.shape)
        dt = T_rel.dtype
        consts = self._fast.get(dt)
        if consts is None:
            consts = self._fast[dt] = (
                self.points.to(dt).contiguous(),
                self.weights.to(dt).contiguous(),
                self.centres.to(dt).contiguous(),
                self.radii.to(dt).contiguous(),
                self.members.contiguous(),
                self.mask.sum(1).contiguous(),
            )
        lo, hi, _, top, _ = obj._consts(dt)
        b = torch.as_tensor(bounds).to(dt)
        pad = 1.001 * float(obj.resolution) + max(float(threshold), 0.0)
        T_flat = T_rel.detach().expand(*batch, 4, 4).reshape(-1, 4, 4).contiguous()
        pm = (
            torch.empty(0, dtype=torch.bool)
            if mask is None
            else mask.reshape(-1).to(torch.bool).contiguous()
        )
        out = fast.call(
            "area_below",
            T_flat,
            *consts,
            pm,
            grid,
            lo.contiguous(),
            hi.contiguous(),
            top.contiguous(),
            list(obj._strides),
            1.0 / float(obj.resolution),
            (b[0] - pad).contiguous(),
            (b[1] + pad).contiguous(),
            float(threshold),
            float(getattr(obj, "sdf_lipschitz", 0.0)),
        )
        return out.reshape(batch)

    def count_inside(self, T_rel: torch.Tensor, obj: Any) -> torch.Tensor:
        """``(...)``: how many points lie inside ``obj`` (SDF < 0) per placement."""
        place, d, batch = self.sdf_where_negative_possible(T_rel, obj)
        n = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return n.index_add_(0, place, (d < 0).to(T_rel.dtype)).reshape(batch)

    def deepest(
        self, T_rel: torch.Tensor, obj: Any, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(...)`` depth (m, >= 0) of the deepest point inside ``obj`` per placement (0 where
        ``mask`` is False)."""
        place, d, batch = self.sdf_where_negative_possible(T_rel, obj, mask)
        depth = torch.zeros(math.prod(batch), dtype=T_rel.dtype, device=T_rel.device)
        return depth.scatter_reduce(0, place, (-d).clamp(min=0), reduce="amax").reshape(batch)


def point_clusters(pts: torch.Tensor, weights: torch.Tensor | None = None) -> PointClusters:
    """A :class:`PointClusters` of ``pts (P, 3)`` with optional per-point ``weights (P,)``, built
    on the CPU (the clustering is integer work; the queries follow the placements' device).
    Nothing is cached here: an estimator that queries one point set many times builds it once
    and passes the object (as SCOPE does for N_PP)."""
    p = pts.detach()
    w = None if weights is None else weights.detach().to(p.dtype).reshape(-1)
    return PointClusters(p.cpu(), weights=None if w is None else w.cpu())


def derived_table(obj: Any, key: tuple, build: Callable[[], Any]) -> Any:
    """``build()`` once per ``key`` in the object model's ``derived_tables``: point clusters
    and other tables derived from an object's geometry alone; an object without that store
    gets them built per call."""
    tables = getattr(obj, "derived_tables", None)
    if isinstance(tables, dict) and key in tables:
        return tables[key]
    out = build()
    if isinstance(tables, dict):
        tables[key] = out
    return out


def surface_clusters(obj: Any, dtype: torch.dtype) -> PointClusters:
    """:class:`PointClusters` of ``obj.surface_points`` in ``dtype``, kept on the model."""
    return derived_table(
        obj,
        ("surface_clusters", dtype),
        lambda: point_clusters(torch.as_tensor(obj.surface_points).to(dtype)),
    )
