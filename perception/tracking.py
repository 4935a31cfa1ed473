"""Frame-to-frame identity of segmented objects: mask-overlap matching with a memory.

:class:`InstanceTracker` gives each new detection the id of the track it overlaps most
(intersection over union of the masks, assigned globally with the Hungarian method); a
detection that overlaps nothing can still take a track whose centroid is within
``max_jump_px`` and whose area is similar (a fast-moving object at a low frame rate). A track
not seen for ``max_missed`` frames is forgotten; ids are never reused.

Prompted mode: :meth:`InstanceTracker.select` marks the tracks the user clicked; with
``only_selected`` the tracker reports only those (and what they turn into).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from polyhop.perception.segmenter import Instance

__all__ = ["InstanceTracker", "mask_iou"]


def mask_iou(a: Instance, b: Instance) -> float:
    """Intersection over union of two instances' masks (pixels, same image)."""
    ax0, ay0, ax1, ay1 = a.bbox
    bx0, by0, bx1, by1 = b.bbox
    x0, y0, x1, y1 = max(ax0, bx0), max(ay0, by0), min(ax1, bx1), min(ay1, by1)
    if x0 >= x1 or y0 >= y1:
        return 0.0
    ma = a.mask[y0 - ay0 : y1 - ay0, x0 - ax0 : x1 - ax0]
    mb = b.mask[y0 - by0 : y1 - by0, x0 - bx0 : x1 - bx0]
    inter = int(np.count_nonzero(ma & mb))
    union = a.area_px + b.area_px - inter
    return inter / union if union else 0.0


@dataclass
class _Track:
    id: int
    last: Instance
    centroid: np.ndarray
    area: int
    missed: int = 0
    selected: bool = False


class InstanceTracker:
    """Assigns stable ids to per-frame detections.

    Args:
        min_iou: Smallest mask IoU that continues a track.
        max_jump_px: Farthest centroid move (pixels per frame) that continues a track
            without overlap.
        max_missed: Frames a track survives unseen.
    """

    def __init__(
        self, *, min_iou: float = 0.2, max_jump_px: float = 40.0, max_missed: int = 10
    ) -> None:
        self.min_iou = min_iou
        self.max_jump_px = max_jump_px
        self.max_missed = max_missed
        self._tracks: list[_Track] = []
        self._next_id = 0

    def reset(self) -> None:
        self._tracks = []
        self._next_id = 0

    @property
    def has_selection(self) -> bool:
        return any(t.selected for t in self._tracks)

    def update(self, detections: list[Instance], *, only_selected: bool = False) -> list[Instance]:
        """Gives ``detections`` (their ``id`` is ignored) the ids of matching tracks.

        Returns:
            The detections with ids (all of them, or only those of selected tracks).
        """
        tracks = self._tracks
        n, m = len(tracks), len(detections)
        cost = np.full((n, m), 10.0)
        if n and m:
            cents = np.array([d.centroid_px for d in detections])
            areas = np.array([d.area_px for d in detections], dtype=float)
            for i, t in enumerate(tracks):
                for j, d in enumerate(detections):
                    iou = mask_iou(t.last, d)
                    if iou >= self.min_iou:
                        cost[i, j] = 1.0 - iou
                    else:
                        jump = float(np.hypot(*(cents[j] - t.centroid)))
                        ratio = areas[j] / max(t.area, 1)
                        if jump <= self.max_jump_px and 0.5 <= ratio <= 2.0:
                            cost[i, j] = 2.0 + jump / self.max_jump_px  # worse than any overlap
        rows, cols = linear_sum_assignment(cost) if n and m else ([], [])
        assigned: dict[int, int] = {}
        for i, j in zip(rows, cols):
            if cost[i, j] < 10.0:
                assigned[int(j)] = int(i)
        out: list[Instance] = []
        seen = set()
        for j, d in enumerate(detections):
            if j in assigned:
                t = tracks[assigned[j]]
                seen.add(t.id)
            else:
                t = _Track(self._next_id, d, d.centroid_px, d.area_px)
                self._next_id += 1
                tracks.append(t)
                seen.add(t.id)
            inst = dataclasses.replace(d, id=t.id)
            t.last, t.centroid, t.area, t.missed = inst, inst.centroid_px, inst.area_px, 0
            if t.selected or not only_selected:
                out.append(inst)
        for t in tracks:
            if t.id not in seen:
                t.missed += 1
        self._tracks = [t for t in tracks if t.missed <= self.max_missed]
        return out

    def select(self, ids: set[int]) -> None:
        """Marks the tracks with these ids as selected (prompted objects)."""
        for t in self._tracks:
            if t.id in ids:
                t.selected = True

    def selected_ids(self) -> set[int]:
        """Ids of the selected tracks."""
        return {t.id for t in self._tracks if t.selected}

    def deselect(self, ids: set[int]) -> None:
        for t in self._tracks:
            if t.id in ids:
                t.selected = False
