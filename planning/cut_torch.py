"""The exact graph cut of :mod:`polyhop.planning.cut` on torch (CPU or CUDA), float64 throughout.

Same pipeline and the same float64 operations in the same order as the numpy backend (every
product and sum is a separate, correctly rounded IEEE operation in both), so the ``keep`` masks
are identical: the certain-hit raster only ever declares hits that the exact test would also
declare, and the separating-axis test is bit-for-bit the same arithmetic.

The edge geometry is uploaded once at construction; per tick only the obstacle rows travel to the
device (one transfer) and the ``keep`` mask comes back. Index sizes need a few device-to-host
synchronisations per tick (``nonzero``, ``repeat_interleave``).

torch is optional: this module imports it only when a :class:`TorchExactCutter` is built.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.cut import CutResult, EdgeGeometry
from polyhop.planning.obstacles import ObstacleSet

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = ["TorchExactCutter", "require_torch"]

logger = logging.getLogger(__name__)


def require_torch() -> Any:
    """Import torch or raise an ImportError that says how to get it."""
    try:
        import torch
    except ImportError as exc:
        raise ImportError(
            "backend='torch' needs PyTorch, which is not installed; install the optional "
            "dependency with `pip install -e .[gpu]` (torch==2.13.0) or use backend='numpy'"
        ) from exc
    return torch


class TorchExactCutter:
    """Exact separating-axis cut on a torch device.

    Args:
        geometry: the edge geometry (built with ``build_index=True``).
        device: torch device string (``"cpu"``, ``"cuda"``, ``"cuda:1"``); default ``"cpu"``.

    Raises:
        ImportError: torch is not installed.
        ValueError: the device is unknown or unavailable, or the geometry has no index.
    """

    def __init__(self, geometry: EdgeGeometry, device: str | None = None):
        # the torch module (Any: imported here only, so that torch stays optional)
        tm = self._t = require_torch()
        try:
            self.device = tm.device(device or "cpu")
            tm.zeros(1, device=self.device)
        except (RuntimeError, AssertionError) as exc:
            raise ValueError(f"device {device!r} is not available to torch: {exc}") from exc
        if geometry.num_edges and (geometry.grid is None or geometry.raster is None):
            raise ValueError("geometry has no index: build it with build_index=True")
        self.geometry = geometry
        dev = self.device

        def up(a: NDArray[Any]) -> torch.Tensor:
            tensor: torch.Tensor = tm.from_numpy(np.ascontiguousarray(a)).to(dev)
            return tensor

        self._points = up(geometry.point_record)  # (E, 8)
        self._hull_base = up(np.concatenate([geometry.hull_ax, geometry.hull_ay]))  # (8, E)
        self._hull_c, self._hull_l1 = up(geometry.hull_c), up(geometry.hull_l1)
        self._hull_cache: dict[float, torch.Tensor] = {}
        g, r = geometry.grid, geometry.raster
        if g is not None and r is not None:
            self._bounds, self._entry_edge = up(g.bounds), up(g.entry_edge)
            self._entry_box = up(g.entry_box)  # (N, 4)
            self._point_cells = up(r.point_cells)  # (5, E)

    # ------------------------------------------------------------------ helpers
    def _hull(self, margin_m: float) -> torch.Tensor:
        """``(12, E)``: hull normal x, y and inflated offset (same arithmetic as numpy)."""
        key = float(margin_m)
        out = self._hull_cache.get(key)
        if out is None:
            new: torch.Tensor = self._t.cat([self._hull_base, self._hull_c + key * self._hull_l1])
            self._hull_cache = {key: new}
            return new
        return out

    def _full_cells(self, o: dict[str, Any], k: int) -> torch.Tensor:
        """Torch twin of :meth:`CoverRaster.full_cells`."""
        t, rs = self._t, self.geometry.raster
        assert rs is not None  # the constructor refused a geometry with edges but no index
        r, tol, inv = rs.cell_m, o["guard_m"], 1.0 / rs.cell_m
        half = 0.5 * r
        full: torch.Tensor = t.zeros(rs.nx * rs.ny + 1, dtype=t.bool, device=self.device)
        j0 = t.clamp(t.ceil((o["ymin"] + tol - rs.y0_m) * inv), 0, rs.ny)
        j1 = t.clamp(t.floor((o["ymax"] - tol - rs.y0_m) * inv) - 1.0, -1, rs.ny - 1)
        nrow = t.clamp(j1 - j0 + 1.0, min=0.0).to(t.int64)
        n_rows = int(nrow.sum())
        if n_rows == 0:
            return full
        nx, ny, h = o["nx"], o["ny"], o["h"]
        l1 = t.abs(nx) + t.abs(ny)
        zero, inf = t.zeros_like(nx), t.full_like(nx, float("inf"))
        rec = t.cat(
            [
                nx + 0.0,
                ny,
                h - (half + tol) * l1 - tol,
                t.where(nx < 0.0, inf, zero),
                t.where(nx >= 0.0, inf, zero),
                (o["xmin"] + (half + tol))[None],
                (o["xmax"] - (half + tol))[None],
            ]
        )
        ends = t.cumsum(nrow, 0)
        rows = t.repeat_interleave(rec, nrow, dim=1, output_size=n_rows)
        row = t.arange(n_rows, device=self.device) + t.repeat_interleave(
            j0.to(t.int64) - (ends - nrow), nrow, output_size=n_rows
        )
        # (int64 tensor + python float would be float32 in torch: convert first.)
        rhs = rows[2 * k : 3 * k] - rows[k : 2 * k] * (rs.y0_m + (row.to(t.float64) + 0.5) * r)
        bound = rhs / rows[:k]
        hi = t.fmin(
            rows[5 * k + 1],
            t.nan_to_num(
                bound + rows[3 * k : 4 * k],
                nan=float("inf"),
                posinf=float("inf"),
                neginf=-float("inf"),
            ).amin(0),
        )
        lo = t.fmax(
            rows[5 * k],
            t.nan_to_num(
                bound - rows[4 * k : 5 * k],
                nan=-float("inf"),
                posinf=float("inf"),
                neginf=-float("inf"),
            ).amax(0),
        )
        i0 = t.clamp(t.ceil((lo - rs.x0_m - half) * inv), 0, rs.nx)
        i1 = t.clamp(t.floor((hi - rs.x0_m - half) * inv), -1, rs.nx - 1)
        ncol = t.clamp(i1 - i0 + 1.0, min=0.0).to(t.int64)
        n_cells = int(ncol.sum())
        if n_cells:
            cs = t.cumsum(ncol, 0)
            first = row * rs.nx + i0.to(t.int64)
            full[
                t.arange(n_cells, device=self.device)
                + t.repeat_interleave(first - (cs - ncol), ncol, output_size=n_cells)
            ] = True
        return full

    def _pairs(
        self, o: dict[str, torch.Tensor], skip: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """Torch twin of :meth:`EdgeGrid.candidate_rows` + :meth:`EdgeGrid.block_pairs`."""
        t, g, dev = self._t, self.geometry.grid, self.device
        assert g is not None  # the constructor refused a geometry with edges but no index
        m = o["xmin"].shape[0]
        inv = g.inv_cell

        def cell(v: torch.Tensor, x0: float, lo: int, hi: int) -> torch.Tensor:
            c: torch.Tensor = t.clamp(t.floor((v - x0) * inv), lo, hi).to(t.int64)
            return c

        gx0 = cell(o["xmin"], g.x0_m, 0, g.nx)
        gy0 = cell(o["ymin"], g.y0_m, 0, g.ny)
        gx1 = cell(o["xmax"], g.x0_m, -1, g.nx - 1)
        gy1 = cell(o["ymax"], g.y0_m, -1, g.ny - 1)
        ncx = t.clamp(gx1 - gx0 + 1, min=0)
        ncell = ncx * t.clamp(gy1 - gy0 + 1, min=0)
        n_rows = int(ncell.sum())
        empty = t.zeros(0, dtype=t.int64, device=dev)
        if n_rows == 0:
            return empty, empty, 0
        ends = t.cumsum(ncell, 0)
        local = t.arange(n_rows, device=dev) - t.repeat_interleave(
            ends - ncell, ncell, output_size=n_rows
        )
        rx = t.repeat_interleave(ncx, ncell, output_size=n_rows)
        ly = t.div(local, rx, rounding_mode="floor")
        lx = local - ly * rx
        base = (
            (t.repeat_interleave(gy0, ncell, output_size=n_rows) + ly) * g.nx
            + t.repeat_interleave(gx0, ncell, output_size=n_rows)
            + lx
        ) * 4
        fx, fy = (lx == 0).to(t.int64), (ly == 0).to(t.int64)
        start = self._bounds[base + 1 - fy]
        length = self._bounds[base + 2 + fx * (1 + fy)] - start
        n_cand = int(length.sum())
        if n_cand == 0:
            return empty, empty, 0
        csum = t.cumsum(length, 0)
        entry = t.arange(n_cand, device=dev) + t.repeat_interleave(
            start - (csum - length), length, output_size=n_cand
        )
        obs = t.repeat_interleave(
            t.repeat_interleave(t.arange(m, device=dev), ncell, output_size=n_rows),
            length,
            output_size=n_cand,
        )
        edge = self._entry_edge[entry]
        alive = t.nonzero(~skip[edge]).squeeze(1)
        entry, edge, obs = entry[alive], edge[alive], obs[alive]
        eb = self._entry_box[entry]
        ok = t.nonzero(
            (eb[:, 2] >= o["xmin"][obs])
            & (eb[:, 0] <= o["xmax"][obs])
            & (eb[:, 3] >= o["ymin"][obs])
            & (eb[:, 1] <= o["ymax"][obs])
        ).squeeze(1)
        return edge[ok], obs[ok], n_cand

    def _sat_hit(
        self, ie: torch.Tensor, io: torch.Tensor, o: dict[str, torch.Tensor], hull: torch.Tensor
    ) -> torch.Tensor:
        """Torch twin of :func:`polyhop.planning.cut.sat_hit` (same operation order)."""
        t = self._t
        p = self._points[ie].T  # (8, P)
        nx, ny, h = o["nx"][:, io], o["ny"][:, io], o["h"][:, io]
        lo = nx * p[0] + ny * p[4]
        for j in range(1, 4):
            lo = t.minimum(lo, nx * p[j] + ny * p[4 + j])
        hit: torch.Tensor = ~(lo > h).any(0)
        idx = t.nonzero(hit).squeeze(1)
        if idx.numel():
            a = hull[:, ie[idx]]
            vx, vy = o["vx"][:, io[idx]], o["vy"][:, io[idx]]
            sep = t.zeros(idx.numel(), dtype=t.bool, device=self.device)
            for i in range(4):
                sep |= (vx * a[i] + vy * a[4 + i]).amin(0) > a[8 + i]
            hit[idx] = ~sep
        return hit

    # ------------------------------------------------------------------ public
    def cut(self, obstacles: ObstacleSet) -> CutResult:
        """Decide every edge against this tick's obstacles (see :meth:`Cutter.cut`)."""
        t = self._t
        t0 = time.perf_counter()
        e, m, k = self.geometry.num_edges, len(obstacles), obstacles.num_slots
        if m == 0 or e == 0:
            return CutResult(
                keep=np.ones(e, dtype=bool),
                n_candidates=0,
                n_certain_edges=0,
                n_narrow=0,
                n_qp=0,
                stage_ms={"total": (time.perf_counter() - t0) * 1e3},
                method="exact",
                backend="torch",
            )
        host = np.concatenate(
            [
                obstacles.nx,
                obstacles.ny,
                obstacles.h,
                obstacles.vx,
                obstacles.vy,
                np.stack([obstacles.xmin, obstacles.ymin, obstacles.xmax, obstacles.ymax]),
            ]
        )
        dev = t.from_numpy(host).to(self.device)
        o = {name: dev[i * k : (i + 1) * k] for i, name in enumerate(("nx", "ny", "h", "vx", "vy"))}
        o.update(xmin=dev[5 * k], ymin=dev[5 * k + 1], xmax=dev[5 * k + 2], ymax=dev[5 * k + 3])
        raster = self.geometry.raster
        assert raster is not None  # the constructor refused a geometry with edges but no index
        o["guard_m"] = raster.guard_m(obstacles)  # a float, same as numpy
        full = self._full_cells(o, k)
        pc = self._point_cells
        certain = full[pc[0]] | full[pc[1]] | full[pc[2]] | full[pc[3]] | full[pc[4]]
        t1 = time.perf_counter()
        ie, io, n_cand = self._pairs(o, certain)
        t2 = time.perf_counter()
        cut = certain.clone()
        if ie.numel():
            hit = self._sat_hit(ie, io, o, self._hull(obstacles.margin_m))
            cut[ie[hit]] = True
        keep = (~cut).cpu().numpy()
        t3 = time.perf_counter()
        return CutResult(
            keep=keep,
            n_candidates=n_cand,
            n_certain_edges=int(certain.sum()),
            n_narrow=int(ie.numel()),
            n_qp=0,
            stage_ms={
                "certain": (t1 - t0) * 1e3,
                "broad": (t2 - t1) * 1e3,
                "narrow": (t3 - t2) * 1e3,
                "total": (t3 - t0) * 1e3,
            },
            method="exact",
            backend="torch",
        )
