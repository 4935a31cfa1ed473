"""Accuracy of detected obstacles against ground truth (world frame, metres).

:func:`match_obstacles` pairs detections with ground-truth polygons (Hungarian on 1 − IoU) and
reports, per ground-truth obstacle, the IoU, the *vertex error* — the Hausdorff distance
between the two polygons, i.e. the farthest any vertex of either lies from the other polygon —
and the centroid error; detections that overlap no ground truth are false obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from polyhop.perception.geometry import centroid, convex_iou, hausdorff_convex

__all__ = ["MatchReport", "match_obstacles"]


@dataclass
class MatchReport:
    """Result of :func:`match_obstacles`.

    Attributes:
        iou: ``(G,)`` IoU of each ground-truth obstacle with its detection (0 if missed).
        vertex_error_m: ``(G,)`` Hausdorff distance (inf if missed), m.
        centroid_error_m: ``(G,)`` area-centroid distance (inf if missed), m.
        matched: ``(G,)`` index of the detection of each ground truth (-1 missed).
        false_positives: Indices of detections matched to no ground truth.
    """

    iou: np.ndarray
    vertex_error_m: np.ndarray
    centroid_error_m: np.ndarray
    matched: np.ndarray
    false_positives: list[int] = field(default_factory=list)

    @property
    def missed(self) -> int:
        return int(np.count_nonzero(self.matched < 0))

    def summary(self) -> dict[str, float]:
        ok = self.matched >= 0
        return {
            "ground_truth": int(len(self.iou)),
            "missed": self.missed,
            "false_positives": len(self.false_positives),
            "iou_min": float(self.iou.min()) if len(self.iou) else 1.0,
            "iou_mean": float(self.iou.mean()) if len(self.iou) else 1.0,
            "vertex_error_max_m": float(self.vertex_error_m[ok].max()) if ok.any() else 0.0,
            "centroid_error_max_m": float(self.centroid_error_m[ok].max()) if ok.any() else 0.0,
        }


def match_obstacles(
    detected: list[np.ndarray], truth: list[np.ndarray], *, min_iou: float = 0.1
) -> MatchReport:
    """Matches detected polygons to ground-truth polygons (both ``(k, 2)`` m, world frame).

    Args:
        detected: Detections.
        truth: Ground truth.
        min_iou: A pair with less overlap does not count as a match.
    """
    g, d = len(truth), len(detected)
    iou = np.zeros((g, d))
    for i, t in enumerate(truth):
        ct = np.asarray(t).mean(axis=0)
        rt = np.ptp(np.asarray(t), axis=0).max()
        for j, p in enumerate(detected):
            if np.hypot(*(np.asarray(p).mean(axis=0) - ct)) > 2 * rt + np.ptp(p, axis=0).max():
                continue
            iou[i, j] = convex_iou(np.asarray(p), np.asarray(t))
    matched = np.full(g, -1)
    if g and d:
        rows, cols = linear_sum_assignment(-iou)
        for i, j in zip(rows, cols):
            if iou[i, j] >= min_iou:
                matched[i] = j
    out_iou = np.array([iou[i, j] if j >= 0 else 0.0 for i, j in enumerate(matched)])
    verr = np.array(
        [
            hausdorff_convex(np.asarray(detected[j]), np.asarray(truth[i])) if j >= 0 else np.inf
            for i, j in enumerate(matched)
        ]
    )
    cerr = np.array(
        [
            float(np.hypot(*(centroid(np.asarray(detected[j])) - centroid(np.asarray(truth[i])))))
            if j >= 0
            else np.inf
            for i, j in enumerate(matched)
        ]
    )
    used = set(int(j) for j in matched if j >= 0)
    fps = [j for j in range(d) if j not in used]
    return MatchReport(out_iou, verr, cerr, matched, fps)
