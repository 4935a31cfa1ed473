"""Incremental graph cut: re-decide only the edges that the changed obstacles can affect.

In the running stack consecutive obstacle sets differ a little (one obstacle moved, one appeared)
while the graph is fixed. Every (edge, obstacle) decision of the exact cut is a pure function of
that edge and that obstacle, so after a change from ``old`` to ``new`` (``R`` removed from ``old``,
``A`` added in ``new``, the rest identical):

1. an edge kept before stays kept unless some obstacle of ``A`` hits it;
2. an edge cut before stays cut unless it was hit by an obstacle of ``R``: those edges (``E_R``)
   are re-decided against the whole new set;
3. every other cut edge is still hit by the unchanged obstacle that hit it.

Step 2 is local: the edges of ``E_R`` hit by removed obstacle ``j`` lie inside the union ``B_j``
of their boxes, so only the new obstacles whose boxes meet ``B_j`` can hit them. Each pair goes
through the same box test and :func:`~polyhop.planning.cut.sat_hit` as the full cut, so the mask
is bit-identical to a full cut of ``new`` (the full cut's raster only ever marks edges the
separating-axis test would also cut). With nothing changed there is no cut at all; when more than
``max_changed_fraction`` of the obstacles changed, or the margin did, it falls back to the full
cut, whose answer becomes the base of the next update.

Obstacles are matched by content (bit-for-bit equal canonical vertices and count): position by
position when the lengths agree and few differ, else as multisets by sorting a row hash (all
vectorised; equal hashes are confirmed by comparing the rows).
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.cut import CutResult, Cutter, boxes_separate, obstacle_records, sat_hit
from polyhop.planning.obstacles import ObstacleSet

__all__ = ["IncrementalCutter", "obstacle_diff"]

_I64 = NDArray[np.int64]
# odd multipliers of a row hash (wrapping uint64 arithmetic), repeated for wider rows
_HASH = np.random.default_rng(0x9E3779B9).integers(1, 2**63, 129, dtype=np.uint64) | np.uint64(1)


def _rows(obs: ObstacleSet, k: int) -> NDArray[np.int64]:
    """``(M, 2k + 1)`` int64 bit patterns of each obstacle: count, then its canonical vertices
    padded to ``k >= K`` slots by repeating the last one (equal rows <=> equal obstacles)."""
    v = obs.vertices
    if v.shape[1] < k:
        v = v[:, np.minimum(np.arange(k), v.shape[1] - 1)]
    out = np.empty((len(obs), 2 * k + 1), dtype=np.int64)
    out[:, 0] = obs.counts
    out[:, 1:] = np.ascontiguousarray(v, dtype=np.float64).reshape(len(obs), 2 * k).view(np.int64)
    return out


def obstacle_diff(
    old: ObstacleSet, new: ObstacleSet, positional_up_to: int = 1
) -> tuple[_I64, _I64]:
    """Which obstacles of ``old`` are gone and which of ``new`` are new (as multisets).

    Args:
        old, new: obstacle sets (their margins are not compared here).
        positional_up_to: with equal lengths, a position-by-position difference of at most this
            many obstacles is returned as is (obstacles replaced in place) without looking for
            them elsewhere in the list.

    Returns:
        ``(removed, added)``: ``(r,)`` int64 indices into ``old`` and ``(a,)`` int64 indices into
        ``new``, sorted; ``new`` is ``old`` without ``removed`` plus ``added``, obstacle by
        obstacle bit-for-bit.
    """
    m0, m1 = len(old), len(new)
    if m0 == 0 or m1 == 0:
        return np.arange(m0, dtype=np.int64), np.arange(m1, dtype=np.int64)
    k = max(old.num_slots, new.num_slots)
    a, b = _rows(old, k), _rows(new, k)
    if m0 == m1:
        changed = np.flatnonzero((a != b).any(axis=1))
        if changed.size <= max(positional_up_to, 0):  # obstacles replaced in place
            return changed, changed.copy()
    # Match by content: sort both by a hash of the row, pair the r-th old row of a hash value
    # with the r-th new one, and keep a pair only if the rows are equal (hash collisions).
    w = np.resize(_HASH, a.shape[1])
    ha, hb = a.view(np.uint64) @ w, b.view(np.uint64) @ w
    oa, ob = np.argsort(ha, kind="stable"), np.argsort(hb, kind="stable")
    sa, sb = ha[oa], hb[ob]
    first = np.flatnonzero(np.concatenate([[True], sa[1:] != sa[:-1]]))
    rank = np.arange(m0) - np.repeat(first, np.diff(np.append(first, m0)))
    cand = np.searchsorted(sb, sa) + rank
    ok = cand < m1
    ok[ok] = sb[cand[ok]] == sa[ok]
    io, jn = oa[ok], ob[cand[ok]]
    same = (a[io] == b[jn]).all(axis=1)
    kept_old = np.zeros(m0, dtype=bool)
    kept_new = np.zeros(m1, dtype=bool)
    kept_old[io[same]] = True
    kept_new[jn[same]] = True
    return np.flatnonzero(~kept_old), np.flatnonzero(~kept_new)


class IncrementalCutter:
    """A :class:`~polyhop.planning.cut.Cutter` that remembers its last answer and updates it.

    Args:
        cutter: the full cutter (exact method; any backend, they agree bit for bit). It also
            does every fallback cut.
        max_changed_fraction: above this share of changed obstacles (removed + added, over the
            larger set) the update falls back to the full cut. Measured on forest-500 (2-core
            VM, 500 obstacles): one obstacle moved (two changes) 0.6-0.7 ms, ten moved 1.7 ms,
            fifty moved 3.6 ms, against about 5 ms for the full cut.

    Raises:
        ValueError: a cutter with the paper method (its pair decisions come from a QP, which
            is not a function of the pair alone), or a fraction outside ``[0, 1]``.
    """

    def __init__(self, cutter: Cutter, max_changed_fraction: float = 0.05) -> None:
        if cutter.method != "exact":
            raise ValueError(f"incremental cut needs method='exact', got {cutter.method!r}")
        if not 0.0 <= float(max_changed_fraction) <= 1.0:
            raise ValueError(
                f"max_changed_fraction must be in [0, 1], got {max_changed_fraction!r}"
            )
        self.cutter = cutter
        self.geometry = cutter.geometry
        self.max_changed_fraction = float(max_changed_fraction)
        self._obs: Optional[ObstacleSet] = None
        self._cut: Optional[NDArray[np.bool_]] = None  # (E,) the last answer's cut edges

    @property
    def method(self) -> str:
        return self.cutter.method

    @property
    def backend(self) -> str:
        return self.cutter.backend

    def reset(self) -> None:
        """Forget the last answer (the next call is a full cut)."""
        self._obs, self._cut = None, None

    def cut(self, obstacles: ObstacleSet) -> CutResult:
        """Decide every edge against ``obstacles``; equal to ``cutter.cut(obstacles)``.

        Returns:
            The :class:`~polyhop.planning.cut.CutResult`; its ``update`` says how it was got
            (``"full"``, ``"incremental"`` or ``"unchanged"``); ``keep`` is a fresh array.
        """
        t0 = time.perf_counter()
        old, last_cut = self._obs, self._cut  # set together
        if (
            old is not None
            and last_cut is not None
            and old.margin_m == obstacles.margin_m
            and self.geometry.num_edges
        ):
            limit = self.max_changed_fraction * max(len(old), len(obstacles))
            if obstacles is old:
                removed = added = np.empty(0, np.int64)
            else:
                removed, added = obstacle_diff(old, obstacles, int(limit // 2))
            n_changed = removed.size + added.size
            if n_changed == 0:
                self._obs = obstacles
                ms = (time.perf_counter() - t0) * 1e3
                return CutResult(
                    keep=~last_cut,
                    n_candidates=0,
                    n_certain_edges=0,
                    n_narrow=0,
                    n_qp=0,
                    stage_ms={"diff": ms, "total": ms},
                    method="exact",
                    backend=self.cutter.backend,
                    update="unchanged",
                )
            if n_changed <= limit:
                return self._update(old, obstacles, last_cut, removed, added, t0)
        res = self.cutter.cut(obstacles)
        self._obs, self._cut = obstacles, ~res.keep
        return res

    # ------------------------------------------------------------------ the update
    def _hit_pairs(
        self, obs: ObstacleSet, idx: _I64, skip: NDArray[np.bool_], hull: NDArray[np.float64]
    ) -> tuple[_I64, _I64, int, int]:
        """Exact hits of obstacles ``obs[idx]`` with the edges not in ``skip`` (``hull``: the
        edges' hull records for the obstacles' margin).

        Returns:
            ``(ie, io, n_candidates, n_tested)``: hit pairs (``io`` indexes ``idx``, sorted),
            grid candidates, pairs through the narrow phase.
        """
        geom = self.geometry
        assert geom.grid is not None  # the Cutter refuses a geometry with edges but no index
        k = int(obs.counts[idx].max())
        box, rec = obstacle_records(obs, idx, k)
        rows = geom.grid.candidate_rows(box)
        ie, io = geom.grid.block_pairs(rows, 0, idx.size, box, skip)
        n_cand = int(rows.per_obstacle.sum())
        if ie.size == 0:
            return ie, io, n_cand, 0
        nrm = np.repeat(rec[: 3 * k], np.bincount(io, minlength=idx.size), axis=1)
        hit = sat_hit(ie, io, geom.point_record, hull, nrm, rec[3 * k :], k)
        return ie[hit], io[hit], n_cand, int(ie.size)

    def _retest(
        self, ie: _I64, group: _I64, obs: ObstacleSet, hull: NDArray[np.float64]
    ) -> tuple[_I64, int]:
        """Edges ``ie`` (grouped by the sorted ``group``) that some obstacle of ``obs`` hits.

        Only obstacles whose boxes meet the union of a group's edge boxes are paired with that
        group's edges.

        Returns:
            ``(hit_edges, n_pairs)``: edges hit (possibly repeated), pairs tested.
        """
        geom = self.geometry
        starts = np.flatnonzero(np.concatenate([[True], group[1:] != group[:-1]]))
        eb = np.take(geom.box, ie, axis=1)
        gb = np.stack(
            [
                np.minimum.reduceat(eb[0], starts),
                np.minimum.reduceat(eb[1], starts),
                np.maximum.reduceat(eb[2], starts),
                np.maximum.reduceat(eb[3], starts),
            ]
        )
        ov = (
            (gb[2][:, None] >= obs.xmin[None])
            & (gb[0][:, None] <= obs.xmax[None])
            & (gb[3][:, None] >= obs.ymin[None])
            & (gb[1][:, None] <= obs.ymax[None])
        )
        g_obs, o_idx = np.nonzero(ov)  # row-major: each group's obstacles contiguous
        a = np.diff(np.append(starts, ie.size))  # edges per group
        b = np.bincount(g_obs, minlength=starts.size)  # obstacles per group
        n = a * b
        total = int(n.sum())
        if total == 0:
            return np.empty(0, np.int64), 0
        gid = np.repeat(np.arange(starts.size), n)
        t = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        bg = b[gid]
        pe = ie[starts[gid] + t // bg]
        po = o_idx[(np.cumsum(b) - b)[gid] + t % bg]
        box, rec = obstacle_records(obs)
        sel = np.flatnonzero(
            ~boxes_separate(np.take(geom.box, pe, axis=1), np.take(box, po, axis=1))
        )
        pe, po = pe[sel], po[sel]
        if pe.size == 0:
            return pe, 0
        k = obs.num_slots
        hit = sat_hit(
            pe,
            po,
            geom.point_record,
            hull,
            np.take(rec[: 3 * k], po, axis=1),
            rec[3 * k :],
            k,
        )
        return pe[hit], int(pe.size)

    def _update(
        self,
        old: ObstacleSet,
        new: ObstacleSet,
        last_cut: NDArray[np.bool_],
        removed: _I64,
        added: _I64,
        t0: float,
    ) -> CutResult:
        hull = self.geometry.hull_record(new.margin_m)
        cut = last_cut.copy()
        t1 = time.perf_counter()
        n_cand = n_narrow = 0
        if removed.size:
            # edges the removed obstacles hit (only cut edges can be), re-decided from scratch
            ie, io, c, n = self._hit_pairs(old, removed, ~cut, hull)
            n_cand += c
            n_narrow += n
            cut[ie] = False
            if ie.size and len(new):
                again, n = self._retest(ie, io, new, hull)
                cut[again] = True
                n_narrow += n
        t2 = time.perf_counter()
        if added.size:
            ie, _, c, n = self._hit_pairs(new, added, cut, hull)
            n_cand += c
            n_narrow += n
            cut[ie] = True
        t3 = time.perf_counter()
        self._obs, self._cut = new, cut
        ms = {
            "diff": (t1 - t0) * 1e3,
            "removed": (t2 - t1) * 1e3,
            "added": (t3 - t2) * 1e3,
            "total": (time.perf_counter() - t0) * 1e3,
        }
        return CutResult(
            keep=~cut,
            n_candidates=n_cand,
            n_certain_edges=0,
            n_narrow=n_narrow,
            n_qp=0,
            stage_ms=ms,
            method="exact",
            backend="numpy",
            update="incremental",
            n_changed=int(removed.size + added.size),
        )
