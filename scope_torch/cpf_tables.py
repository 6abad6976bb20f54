"""CPFGrasp's surface tables: each object's contact-region samples, the nearest-sample snapper of
the motion model, and the QP cost of every sample under every pose hypothesis.

* :func:`surface_tables`: per object and region, the samples' points, normals and contact frames
  (float64, CPU, kept on the object model) with their :class:`SurfaceSnapper`;
  :func:`lockstep_tables` concatenates several objects' (SCOPE's poker and tool) with a
  :class:`MultiSnapper`, so one lookup snaps every object's particles; :func:`tables_as` casts
  them, :func:`gather_rows` gathers rows of them.
* :func:`cost_table`: the CPFGrasp QP cost ``(*batch, R_total)`` of every region sample under
  each hypothesis, from object-frame Gram constants and the closed-form cone selection
  (:func:`scope_torch.cone.cone_nnls_gram`), or one fused call per object with the fast path
  (:func:`fast_kernels_for` decides).

The filter itself (:class:`~scope_torch.cpf.CPFGrasp`) is in :mod:`scope_torch.cpf`.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from . import fast
from . import geometry as geo
from .cone import FrictionCone, cone_nnls_gram

__all__ = [
    "MultiSnapper",
    "SurfaceSnapper",
    "cost_table",
    "fast_kernels_for",
    "lockstep_tables",
    "gather_rows",
    "surface_tables",
    "tables_as",
]


class SurfaceSnapper:
    """Nearest-surface-sample lookup for the motion model, batched and loop-free.

    torch has no spatial index, so this keeps two small tables built once per object with
    ``torch.cdist``: for every cell of a 1 mm grid around the samples, the nearest sample to the
    cell centre; for every sample, its ``k`` nearest samples. A query goes to its cell's sample and
    then to the nearest of that sample's neighbours. The result is the exact nearest sample except
    near sharp features, where it can be a neighbour a fraction of a millimetre farther (tested
    against brute force in tests/test_cpf.py).
    """

    def __init__(
        self, points: torch.Tensor, cell: float = 0.001, pad: float = 0.01, k: int = 12
    ) -> None:
        pts = points.detach().to(torch.float64)
        self.points = pts
        self.cell = cell
        lo = pts.amin(0) - pad
        hi = pts.amax(0) + pad
        dims = torch.ceil((hi - lo) / cell).long() + 1
        self.lo, self.dims = lo, dims
        axes = [lo[i] + cell * torch.arange(int(dims[i]), dtype=torch.float64) for i in range(3)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        nearest = torch.empty(centres.shape[0], dtype=torch.long)
        chunk = max(1, 4_000_000 // max(1, pts.shape[0]))
        for s in range(0, centres.shape[0], chunk):  # one-off table build, not a hot path
            nearest[s : s + chunk] = torch.cdist(centres[s : s + chunk], pts).argmin(-1)
        self.cell_nearest = nearest
        k = min(k, pts.shape[0])
        knn = torch.empty(pts.shape[0], k, dtype=torch.long)
        chunk = max(1, 4_000_000 // max(1, pts.shape[0]))
        for s in range(0, pts.shape[0], chunk):
            knn[s : s + chunk] = torch.cdist(pts[s : s + chunk], pts).topk(k, largest=False).indices
        self.knn = knn
        self._cache: dict[tuple, tuple[torch.Tensor, ...]] = {}

    def _tables(self, dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, ...]:
        key = (dtype, str(device))
        if key not in self._cache:
            self._cache[key] = (
                self.points.to(dtype=dtype, device=device),
                self.lo.to(dtype=dtype, device=device),
                self.dims.to(device),
                self.cell_nearest.to(device),
                self.knn.to(device),
            )
        return self._cache[key]

    def snap(self, x: torch.Tensor) -> torch.Tensor:
        """Indices ``(...)`` of the (near-)nearest surface samples to points ``x (..., 3)``."""
        pts, lo, dims, cell_nearest, knn = self._tables(x.dtype, x.device)
        ijk = torch.round((x - lo) / self.cell).long()
        ijk = torch.minimum(ijk.clamp(min=0), dims - 1)
        flat = (ijk[..., 0] * dims[1] + ijk[..., 1]) * dims[2] + ijk[..., 2]
        cand = knn[cell_nearest[flat]]  # (..., k)
        d = (pts[cand] - x[..., None, :]).square().sum(-1)
        return torch.gather(cand, -1, d.argmin(-1, keepdim=True))[..., 0]


def _object_cache(obj: Any) -> dict:
    """The model's own table store (``ObjectModel.derived_tables``); an object model without
    one gets its tables built per call (nothing is written onto it)."""
    tables = getattr(obj, "derived_tables", None)
    return tables if isinstance(tables, dict) else {}


def surface_tables(obj: Any, use_contact_region: bool) -> dict[str, Any]:
    """Per-object, per-region tables (float64, CPU) shared by every CPFGrasp run."""
    cache = _object_cache(obj)
    key = ("region", bool(use_contact_region))
    if key not in cache:
        pts = torch.as_tensor(obj.surface_points).detach().to(torch.float64).cpu()
        nrm = torch.as_tensor(obj.surface_normals).detach().to(torch.float64).cpu()
        region = getattr(obj, "contact_region", None)
        if use_contact_region and region is not None:
            region_idx = torch.nonzero(torch.as_tensor(region).cpu(), as_tuple=False)[:, 0]
        else:
            region_idx = torch.arange(pts.shape[0])
        if region_idx.numel() == 0:
            raise ValueError(f"object {getattr(obj, 'name', '?')!r} has an empty contact region")
        cache[key] = {
            "points": pts[region_idx],
            "normals": nrm[region_idx],
            "frames": geo.rotation_from_z(nrm[region_idx]),
            "global_index": region_idx,
            "snapper": SurfaceSnapper(pts[region_idx]),
            "by_dtype": {},
        }
    return cache[key]


def tables_as(tab: dict[str, Any], dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, ...]:
    key = (dtype, str(device))
    if key not in tab["by_dtype"]:
        tab["by_dtype"][key] = tuple(
            tab[k].to(dtype=dtype, device=device) for k in ("points", "normals", "frames")
        ) + (tab["global_index"].to(device),)
    return tab["by_dtype"][key]


def gather_rows(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``table[idx]`` for a table ``(R, ...)`` and any index shape, by ``index_select``: faster
    than advanced indexing for the filter loop's rows of 3 or 12 (for a 1-D table plain indexing
    is faster; docs/results.md, "Measurements behind the code's choices")."""
    return table.index_select(0, idx.reshape(-1)).reshape(*idx.shape, *table.shape[1:])


class MultiSnapper:
    """Several objects' :class:`SurfaceSnapper` tables side by side, so that one lookup snaps
    the particles of every object (each to its own object's samples) in the same few ops.

    Indices are global: object ``o``'s samples occupy ``[start_o, start_o + R_o)``. A query
    ``x (..., n_obj, N, 3)`` holds object ``o``'s particles at position ``o`` of the object
    axis. The result equals each object's own ``SurfaceSnapper.snap`` plus ``start_o``
    (the same cell and candidate tables, indexed through global offsets).
    """

    def __init__(self, snappers: list[SurfaceSnapper], starts: list[int]) -> None:
        k = max(s.knn.shape[1] for s in snappers)
        knn, cells, cell_start = [], [], []
        n_cells = 0
        for s, st in zip(snappers, starts, strict=True):
            kk = s.knn
            if kk.shape[1] < k:  # pad with the sample itself (never nearer than itself)
                kk = torch.cat((kk, kk[:, :1].expand(-1, k - kk.shape[1])), 1)
            knn.append(kk + st)
            cells.append(s.cell_nearest + st)
            cell_start.append(n_cells)
            n_cells += s.cell_nearest.numel()
        self.cell = snappers[0].cell
        if any(s.cell != self.cell for s in snappers):
            raise ValueError("snappers must share one cell size")
        lo = torch.stack([s.lo for s in snappers])[:, None, :]  # (n_obj, 1, 3)
        dims = torch.stack([s.dims for s in snappers])[:, None, :]
        strides = torch.stack(
            (dims[..., 1] * dims[..., 2], dims[..., 2], torch.ones_like(dims[..., 2])), -1
        )
        self._f64 = {
            "points": torch.cat([s.points for s in snappers], 0),
            "neg_lo": -lo / self.cell,  # grid coordinate u = x / cell - lo / cell
            "top": (dims - 1).to(torch.float64),
            "strides": strides.to(torch.float64)[:, 0, :, None],  # (n_obj, 3, 1)
            "cell_start": torch.tensor(cell_start, dtype=torch.float64)[:, None, None],
        }
        self._long = {"cell_nearest": torch.cat(cells), "knn": torch.cat(knn, 0)}
        self._cache: dict[tuple, tuple[torch.Tensor, ...]] = {}

    def kernel_tables(self, dtype: torch.dtype) -> tuple[Any, ...]:
        """The lookup tables in the fast kernel's layout (CPU): ``(neg_lo (n_obj, 3), top
        (n_obj, 3), strides (n_obj, 3) float64, cell_start (n_obj,) float64, cell_nearest, knn,
        1 / cell)``, the same numbers :meth:`snap` uses."""
        key = ("kernel", dtype)
        if key not in self._cache:
            f = self._f64
            self._cache[key] = (
                f["neg_lo"][:, 0, :].to(dtype).contiguous(),
                f["top"][:, 0, :].to(dtype).contiguous(),
                f["strides"][:, :, 0].contiguous(),
                f["cell_start"][:, 0, 0].contiguous(),
                self._long["cell_nearest"].contiguous(),
                self._long["knn"].contiguous(),
                1.0 / self.cell,
            )
        return self._cache[key]

    def snap(self, x: torch.Tensor) -> torch.Tensor:
        key = (x.dtype, str(x.device))
        if key not in self._cache:
            f = {k: v.to(dtype=x.dtype, device=x.device) for k, v in self._f64.items()}
            if x.dtype != torch.float64:  # cell indices must stay exact integers
                f["strides"] = self._f64["strides"].to(x.device)
                f["cell_start"] = self._f64["cell_start"].to(x.device)
            self._cache[key] = (
                f["points"],
                f["neg_lo"],
                torch.zeros_like(f["top"]),
                f["top"],
                f["strides"],
                f["cell_start"],
                self._long["cell_nearest"].to(x.device),
                self._long["knn"].to(x.device),
                torch.ones(3, dtype=x.dtype, device=x.device),
            )
        pts, neg_lo, zero, top, strides, cstart, cell_nearest, knn, ones3 = self._cache[key]
        u = torch.round(torch.add(neg_lo, x, alpha=1.0 / self.cell))  # nearest grid node
        u = torch.clamp(u, zero, top)
        # (reductions over a trailing dimension of size 3 are slow in eager torch on the CPU;
        # the dot products go through matmul instead: docs/results.md, "Measurements behind the
        # code's choices")
        flat = (u.to(strides.dtype) @ strides + cstart).long()[..., 0]
        cand = gather_rows(knn, cell_nearest[flat])  # (..., n_obj, N, k) global
        d = (gather_rows(pts, cand) - x[..., None, :]).square() @ ones3
        return torch.gather(cand, -1, d.argmin(-1, keepdim=True))[..., 0]


def lockstep_tables(objs: list[Any], use_contact_region: bool) -> dict[str, Any]:
    """The region tables of several objects concatenated (cached on the first object)."""
    cache = _object_cache(objs[0])
    key = ("lockstep", bool(use_contact_region), tuple(id(o) for o in objs))
    hit = cache.get(key)
    if hit is not None and all(a is b for a, b in zip(hit["objs"], objs, strict=True)):
        return hit
    tabs = [surface_tables(o, use_contact_region) for o in objs]
    sizes = [t["points"].shape[0] for t in tabs]
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    out = {
        "objs": tuple(objs),
        "sizes": sizes,
        "starts": starts,
        "points": torch.cat([t["points"] for t in tabs]),
        "normals": torch.cat([t["normals"] for t in tabs]),
        "frames": torch.cat([t["frames"] for t in tabs]),
        "global_index": torch.cat([t["global_index"] for t in tabs]),
        "object_of": torch.cat(
            [torch.full((n,), i, dtype=torch.long) for i, n in enumerate(sizes)]
        ),
        "snapper": MultiSnapper([t["snapper"] for t in tabs], starts),
        "by_dtype": {},
    }
    cache[key] = out
    return out


def fast_kernels_for(w: torch.Tensor, weight: torch.Tensor, T: torch.Tensor, history: bool) -> Any:
    """The fast kernels (:mod:`scope_torch.fast`) if they serve this run, else None (eager):
    CPU float32/float64, a diagonal wrench weight, no per-step history, no gradients."""
    if history or w.device.type != "cpu" or weight.dim() != w.dim():
        return None
    if w.dtype not in (torch.float32, torch.float64):
        return None
    if torch.is_grad_enabled() and any(t.requires_grad for t in (w, weight, T)):
        return None
    return fast.kernels() if fast.enabled() else None


_IA = (0, 0, 0, 1, 1, 2)
_IB = (0, 1, 2, 1, 2, 2)


def _gram_consts(tab: dict[str, Any], dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, ...]:
    """Constants of every region sample's wrench basis in the object frame,
    ``G_s = [F_s; [q_s]x F_s] (6, 3)``: ``Kq (6, R, 36)`` with ``Kq[t, s, 6i+j] = G_s[i, a_t]
    G_s[j, b_t]`` (so ``M6 = Kq . vec(W')``) and ``Gc (3, R, 6) = G_s^T``."""
    key = ("gram", dtype, str(device))
    if key not in tab["by_dtype"]:
        F = tab["frames"]  # float64, CPU
        G = torch.cat((F, geo.skew(tab["points"]) @ F), -2)  # (R, 6, 3)
        Ga, Gb = G[:, :, list(_IA)], G[:, :, list(_IB)]  # (R, 6, 6)
        Kq = (Ga[:, :, None, :] * Gb[:, None, :, :]).reshape(G.shape[0], 36, 6).permute(2, 0, 1)
        tab["by_dtype"][key] = (
            Kq.contiguous().to(dtype=dtype, device=device),
            G.permute(2, 0, 1).contiguous().to(dtype=dtype, device=device),
        )
    return tab["by_dtype"][key]


def cost_table(
    tab: dict[str, Any],
    T: torch.Tensor,
    w: torch.Tensor,
    weight: torch.Tensor,
    edges: torch.Tensor,
    nb: int,
) -> torch.Tensor:
    """The CPFGrasp QP cost of every region sample of every object under each of its own pose
    hypotheses: ``(*batch, R_total)``.

    In the object frame a sample's wrench basis ``G_s`` is a constant, and the hypothesis only
    moves the measurement: with ``A = wrench_adjoint(T_ee_obj)`` the QP's Gram matrices are
    ``M = G_s^T (A^T W A) G_s`` and ``c = G_s^T A^T W w``, so every (hypothesis, sample) pair
    costs two small matrix products and the closed-form cone selection
    (:func:`~scope_torch.cone.cone_nnls_gram`).
    """
    batch = T.shape[:nb]
    H = math.prod(batch)
    if fast_kernels_for(w, weight, T, False) is not None:  # one fused call per object
        pts, _, frames, _ = tables_as(tab, T.dtype, T.device)
        cone = edges if isinstance(edges, FrictionCone) else FrictionCone.of(edges)
        K = cone.consts(T.dtype)
        cols = []
        for o, (st, sz) in enumerate(zip(tab["starts"], tab["sizes"], strict=True)):
            To = T.select(nb, o).reshape(H, 4, 4)
            cols.append(
                fast.call(
                    "cost_table",
                    pts[st : st + sz].contiguous(),
                    frames[st : st + sz].reshape(sz, 9).contiguous(),
                    K["E"].contiguous(),
                    K["nrm"].contiguous(),
                    To[:, :3, :3].reshape(H, 9).contiguous(),
                    To[:, :3, 3].contiguous(),
                    w.select(nb, o).reshape(H, 6).contiguous(),
                    weight.select(nb, o).reshape(H, 6).contiguous(),
                )
            )
        return torch.cat(cols, 1).reshape(*batch, -1)
    Kq, Gc = _gram_consts(tab, T.dtype, T.device)
    Xs, c0s, blocks = [], [], []
    for o, (st, sz) in enumerate(zip(tab["starts"], tab["sizes"], strict=True)):  # objects
        A = geo.wrench_adjoint(T.select(nb, o).reshape(H, 4, 4))  # (H, 6, 6)
        Wt = weight.select(nb, o).reshape(H, *weight.shape[nb + 1 :])
        wo = w.select(nb, o).reshape(H, 6)
        if Wt.dim() == 2:  # diagonal
            WA = Wt[:, :, None] * A
            Ww = Wt * wo
        else:
            WA = Wt @ A
            Ww = (Wt @ wo[:, :, None])[:, :, 0]
        Wp = A.transpose(-1, -2) @ WA  # (H, 6, 6)
        v = (A.transpose(-1, -2) @ Ww[:, :, None])[:, :, 0]  # (H, 6)
        M6 = torch.einsum("tsk,hk->ths", Kq[:, st : st + sz], Wp.reshape(H, 36))
        cc = torch.einsum("asi,hi->ahs", Gc[:, st : st + sz], v)
        Xs.append(torch.cat((M6, cc), 0).reshape(9, H * sz))
        c0s.append((wo * Ww).sum(-1)[:, None].expand(H, sz).reshape(-1))
        blocks.append(sz)
    sel = torch.float32 if T.dtype == torch.float64 else None  # see cone_nnls_gram
    _, _, cost = cone_nnls_gram(torch.cat(Xs, 1), torch.cat(c0s), edges, select_dtype=sel)
    parts = cost.split([H * sz for sz in blocks])
    return torch.cat([p.reshape(H, sz) for p, sz in zip(parts, blocks, strict=True)], 1).reshape(
        *batch, -1
    )
