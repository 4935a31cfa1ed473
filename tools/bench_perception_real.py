"""``polyhop bench perception --real``: the segmenters on real photographs labelled by hand.

The set is a folder (default ``tests/data/real/`` of the checkout) of real overhead-style
photographs, a ``labels.json`` with every object's outline and a ``LICENSES.md`` naming each
file's source and licence (``docs/perception.md``, "Real photographs"). The photographs have no
calibration, so everything is measured in pixels, on the masks that the segmenter's
``segment()`` returns:

* each labelled object's mask is rasterised from its outline (:func:`shape_mask`: a pixel
  belongs to the object when its centre lies inside the outline);
* detections and labels are matched one-to-one by the Hungarian method on mask IoU over the
  pairs with IoU >= 0.5 (:func:`match`, ``scipy.optimize.linear_sum_assignment``);
* per image: detections, matches, false positives (detections left unmatched), misses (labels
  left unmatched), recall, the median IoU of the matches, and for every false positive
  whether it touches the image's border and whether it is mostly border (at least half its
  pixels within :func:`border_band_px` of the border: a frame edge, vignetting).

Segmenters: ``opencv`` with its default config (no prompts); ``promptable`` with one click per
labelled object at the object's most interior point (the maximum of its mask's distance
transform, :func:`polyhop.perception.promptable.interior_point`); ``sam2`` likewise, only where
the package and a checkpoint (``POLYHOP_SAM2_CHECKPOINT``) are available, otherwise reported
skipped with the reason. Each image is segmented as a fresh video (``reset()`` first).

:data:`TARGETS` are the default (``opencv``) segmenter's: recall, false positives per image and
median IoU over the set; :func:`meets_targets` checks a report row against them.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from polyhop.machine import machine_info

__all__ = [
    "DEFAULT_SET",
    "LABELS_FORMAT",
    "MATCH_IOU",
    "TARGETS",
    "LabelError",
    "LabelledObject",
    "LabelledImage",
    "load_labels",
    "shape_mask",
    "border_band_px",
    "iou_matrix",
    "match",
    "evaluate",
    "bench_perception_real",
    "meets_targets",
    "format_table",
]

#: the set in the checkout (an installed wheel has no tests/: pass the folder)
DEFAULT_SET = Path(__file__).resolve().parents[1] / "tests" / "data" / "real"

#: ``labels.json``'s ``format``
LABELS_FORMAT = "polyhop-real-labels/1"

#: a detection and a label match at this mask IoU or more
MATCH_IOU = 0.5

#: the default segmenter's targets on the set (issue #17): recall over every labelled object,
#: false positives on any one image, median IoU over every match
TARGETS = {"recall": 0.95, "max_false_positives_per_image": 1, "median_iou": 0.85}

SEGMENTERS = ("opencv", "promptable", "sam2")


class LabelError(ValueError):
    """A malformed ``labels.json`` (the message names the file, image and object)."""


@dataclass(frozen=True)
class LabelledObject:
    """One object's outline in image pixels (``u`` right, ``v`` down, 0 = a pixel's centre).

    Attributes:
        name: Unique within its image.
        kind: ``"ellipse"`` (``params = (cu, cv, ru, rv, angle_deg)``: centre, semi-axes, the
            first axis turned by ``angle_deg`` from +u towards +v; a circle is ``ru == rv``) or
            ``"polygon"`` (``params``: its vertices ``((u, v), ...)``, either orientation, not
            self-intersecting).
    """

    name: str
    kind: str
    params: tuple

    def mask(self, size: tuple[int, int]) -> np.ndarray:
        """``(H, W)`` bool mask in an image of ``size = (width, height)`` (:func:`shape_mask`)."""
        return shape_mask(self, size)


@dataclass(frozen=True)
class LabelledImage:
    """One photograph of the set and its labelled objects."""

    file: str
    path: Path
    size: tuple[int, int]  # (width, height)
    objects: tuple[LabelledObject, ...]
    conditions: str = ""

    def image(self) -> np.ndarray:
        """The photograph as ``(H, W, 3)`` uint8 BGR (a grey file is expanded to three channels)."""
        import cv2

        img = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if img is None:
            raise LabelError(f"{self.path}: missing or not an image OpenCV can read")
        return img

    def masks(self) -> np.ndarray:
        """``(K, H, W)`` bool, one mask per labelled object, in label order."""
        w, h = self.size
        if not self.objects:
            return np.zeros((0, h, w), bool)
        return np.stack([o.mask(self.size) for o in self.objects])


def shape_mask(obj: LabelledObject, size: tuple[int, int]) -> np.ndarray:
    """The pixels whose centres lie inside ``obj``'s outline, ``(H, W)`` bool.

    Pixel ``(u, v)`` has its centre at ``(u, v)``. Ellipse: ``(d·e1)²/ru² + (d·e2)²/rv² <= 1``
    with ``d`` the offset from the centre and ``e1, e2`` the turned axes. Polygon: the even-odd
    rule (a ray from the centre crosses the outline an odd number of times). Parts outside the
    image are cut off. Vectorised over the outline's bounding box.
    """
    w, h = size
    out = np.zeros((h, w), bool)
    if obj.kind == "ellipse":
        cu, cv, ru, rv, ang = (float(x) for x in obj.params)
        r = max(ru, rv)
        box = (cu - r, cv - r, cu + r, cv + r)
    else:
        pts = np.asarray(obj.params, float)
        box = (*pts.min(axis=0), *pts.max(axis=0))
    u0, v0 = max(int(math.floor(box[0])), 0), max(int(math.floor(box[1])), 0)
    u1, v1 = min(int(math.ceil(box[2])) + 1, w), min(int(math.ceil(box[3])) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return out
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(float)
    if obj.kind == "ellipse":
        c, s = math.cos(math.radians(ang)), math.sin(math.radians(ang))
        du, dv = uu - cu, vv - cv
        a = (du * c + dv * s) / ru
        b = (-du * s + dv * c) / rv
        inside = a * a + b * b <= 1.0
    else:
        inside = np.zeros(uu.shape, bool)
        n = len(pts)
        for i in range(n):  # per edge (a few dozen), vectorised over the pixels
            (ua, va), (ub, vb) = pts[i], pts[(i + 1) % n]
            if va == vb:
                continue
            straddles = (va > vv) != (vb > vv)
            u_cross = ua + (vv - va) * (ub - ua) / (vb - va)
            inside ^= straddles & (uu < u_cross)
    out[v0:v1, u0:u1] = inside
    return out


def _fail(where: str, what: str) -> LabelError:
    return LabelError(f"{where}: {what}")


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _parse_object(where: str, data: Any, size: tuple[int, int]) -> LabelledObject:
    if not isinstance(data, dict):
        raise _fail(where, f"expected a mapping, got {data!r}")
    unknown = set(data) - {"name", "ellipse", "polygon", "note"}
    if unknown:
        raise _fail(where, f"unknown key(s) {sorted(unknown)} (name, ellipse | polygon, note)")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise _fail(where, "needs a non-empty 'name'")
    where = f"{where} ({name})"
    kinds = [k for k in ("ellipse", "polygon") if k in data]
    if len(kinds) != 1:
        raise _fail(where, "needs exactly one of 'ellipse' or 'polygon'")
    kind = kinds[0]
    raw = data[kind]
    if kind == "ellipse":
        if not (isinstance(raw, list) and len(raw) == 5 and all(_number(x) for x in raw)):
            raise _fail(where, f"ellipse must be [cu, cv, ru, rv, angle_deg], got {raw!r}")
        if raw[2] <= 0 or raw[3] <= 0:
            raise _fail(where, f"ellipse semi-axes must be > 0, got {raw[2]!r}, {raw[3]!r}")
        params: tuple = tuple(float(x) for x in raw)
    else:
        if not (
            isinstance(raw, list)
            and len(raw) >= 3
            and all(isinstance(p, list) and len(p) == 2 and all(_number(x) for x in p) for p in raw)
        ):
            raise _fail(
                where, f"polygon must be [[u, v], ...] with 3 or more vertices, got {raw!r}"
            )
        params = tuple((float(p[0]), float(p[1])) for p in raw)
    obj = LabelledObject(name, kind, params)
    w, h = size
    if kind == "ellipse":
        cu, cv = params[0], params[1]
        if not (-0.5 <= cu < w - 0.5 and -0.5 <= cv < h - 0.5):
            raise _fail(where, f"centre ({cu:g}, {cv:g}) is outside the {w}x{h} image")
    m = obj.mask(size)
    if not m.any():
        raise _fail(where, f"covers no pixel of the {w}x{h} image")
    return obj


def load_labels(folder: str | Path = DEFAULT_SET) -> list[LabelledImage]:
    """Reads and checks ``folder/labels.json``.

    Raises:
        LabelError: No such file, not JSON, a wrong ``format``, an unknown key, an image file
            that is missing or whose size differs from its entry, an object with a malformed
            outline, a duplicate name, or an outline that covers no pixel of its image.
    """
    import cv2

    folder = Path(folder)
    path = folder / "labels.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise LabelError(f"{path}: no such file (the real-image set's labels)") from None
    except (OSError, ValueError) as e:
        raise LabelError(f"{path}: {e}") from None
    if not isinstance(data, dict) or data.get("format") != LABELS_FORMAT:
        raise LabelError(f"{path}: 'format' must be {LABELS_FORMAT!r}")
    unknown = set(data) - {"format", "about", "images"}
    if unknown:
        raise LabelError(f"{path}: unknown key(s) {sorted(unknown)} (format, about, images)")
    images = data.get("images")
    if not isinstance(images, list) or not images:
        raise LabelError(f"{path}: 'images' must be a non-empty list")
    out: list[LabelledImage] = []
    seen_files: set[str] = set()
    for i, entry in enumerate(images):
        where = f"{path}: images[{i}]"
        if not isinstance(entry, dict):
            raise _fail(where, f"expected a mapping, got {entry!r}")
        unknown = set(entry) - {"file", "size", "conditions", "objects"}
        if unknown:
            raise _fail(
                where, f"unknown key(s) {sorted(unknown)} (file, size, conditions, objects)"
            )
        file = entry.get("file")
        if not isinstance(file, str) or "/" in file or file in seen_files:
            raise _fail(where, f"'file' must be a unique file name in the folder, got {file!r}")
        seen_files.add(file)
        where = f"{path}: {file}"
        size = entry.get("size")
        if not (
            isinstance(size, list) and len(size) == 2 and all(isinstance(x, int) for x in size)
        ):
            raise _fail(where, f"'size' must be [width, height] in pixels, got {size!r}")
        img = cv2.imread(str(folder / file), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise _fail(where, "the image is missing or unreadable")
        if (img.shape[1], img.shape[0]) != tuple(size):
            raise _fail(where, f"size {size} but the image is {img.shape[1]}x{img.shape[0]}")
        objects = entry.get("objects")
        if not isinstance(objects, list):
            raise _fail(where, "'objects' must be a list")
        objs = [
            _parse_object(f"{where}: objects[{k}]", o, (size[0], size[1]))
            for k, o in enumerate(objects)
        ]
        names = [o.name for o in objs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise _fail(where, f"duplicate object name(s) {dup}")
        cond = entry.get("conditions", "")
        if not isinstance(cond, str):
            raise _fail(where, "'conditions' must be a string")
        out.append(LabelledImage(file, folder / file, (size[0], size[1]), tuple(objs), cond))
    return out


# ------------------------------------------------------------------------------- metrics


def border_band_px(size: tuple[int, int]) -> int:
    """Width of the band along the image's border that "mostly border" looks at: 3 % of the
    smaller side, at least 4 px (9 px at 384×303, 14 px at 640×480)."""
    return max(4, int(round(0.03 * min(size))))


def iou_matrix(labels: np.ndarray, dets: np.ndarray) -> np.ndarray:
    """``(K, N)`` IoU of ``labels (K, H, W)`` and ``dets (N, H, W)`` bool masks (0 where both
    are empty)."""
    k, n = len(labels), len(dets)
    if k == 0 or n == 0:
        return np.zeros((k, n))
    lf = labels.reshape(k, -1).astype(np.float32)
    df = dets.reshape(n, -1).astype(np.float32)
    inter = lf @ df.T
    union = lf.sum(1)[:, None] + df.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1.0), 0.0).astype(float)


def match(iou: np.ndarray, min_iou: float = MATCH_IOU) -> list[tuple[int, int, float]]:
    """One-to-one matches ``(label, detection, iou)``: the Hungarian assignment that maximises
    the summed IoU over the pairs with IoU >= ``min_iou`` (the others are not candidates: left
    in, two poor pairs could outweigh one good match and lose it)."""
    from scipy.optimize import linear_sum_assignment

    if iou.size == 0:
        return []
    eligible = np.where(iou >= min_iou, iou, 0.0)
    rows, cols = linear_sum_assignment(eligible, maximize=True)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]


def evaluate(
    labels: np.ndarray,
    dets: np.ndarray,
    names: Sequence[str] | None = None,
    min_iou: float = MATCH_IOU,
) -> dict:
    """The counts of one image: ``labels (K, H, W)`` against ``dets (N, H, W)`` bool masks.

    Returns a dict with ``labelled``, ``detections``, ``matched``, ``false_positives``,
    ``missed``, ``recall``, ``median_iou`` (None without a match), ``fp_touching_border``,
    ``fp_mostly_border``, ``missed_names`` and per detection its ``bbox``, ``area_px``,
    ``label`` (matched label's name or None), ``iou``, ``touches_border`` and
    ``border_fraction``.
    """
    k, n = len(labels), len(dets)
    names = list(names) if names is not None else [str(i) for i in range(k)]
    iou = iou_matrix(labels, dets)
    pairs = match(iou, min_iou)
    by_det = {j: (i, v) for i, j, v in pairs}
    h, w = (labels.shape[1:] if k else dets.shape[1:]) if (k or n) else (0, 0)
    band = border_band_px((w, h)) if (k or n) else 0
    ring = np.zeros((h, w), bool)
    near = np.zeros((h, w), bool)
    if h and w:
        ring[[0, -1], :] = ring[:, [0, -1]] = True
        near[:band, :] = near[-band:, :] = near[:, :band] = near[:, -band:] = True
    det_rows: list[dict[str, Any]] = []
    for j in range(n):
        m = dets[j]
        area = int(m.sum())
        ys, xs = np.nonzero(m)
        bbox = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1] if area else []
        i, v = by_det.get(j, (None, None))
        best = float(iou[:, j].max()) if k else 0.0
        det_rows.append(
            {
                "bbox": bbox,
                "area_px": area,
                "label": names[i] if i is not None else None,
                "iou": round(v if v is not None else best, 4),
                "touches_border": bool((m & ring).any()),
                "border_fraction": round(float((m & near).sum()) / max(area, 1), 4),
            }
        )
    fps = [d for d in det_rows if d["label"] is None]
    ious = sorted(v for _, _, v in pairs)
    matched = {i for i, _, _ in pairs}
    return {
        "labelled": k,
        "detections": n,
        "matched": len(pairs),
        "false_positives": len(fps),
        "missed": k - len(pairs),
        "recall": len(pairs) / k if k else None,
        "median_iou": float(np.median(ious)) if ious else None,
        "ious": [round(v, 4) for v in ious],
        "fp_touching_border": sum(d["touches_border"] for d in fps),
        "fp_mostly_border": sum(d["border_fraction"] >= 0.5 for d in fps),
        "missed_names": [names[i] for i in range(k) if i not in matched],
        "border_band_px": band,
        "detection_list": det_rows,
    }


# -------------------------------------------------------------------------------- bench


def _clicks(img: LabelledImage, masks: np.ndarray) -> list:
    """One positive click per labelled object at its most interior point (ids = label order)."""
    from polyhop.perception.promptable import interior_point
    from polyhop.perception.segmenter import Prompt

    out = []
    for i, m in enumerate(masks):
        u, v = interior_point(m)
        out.append(Prompt(u, v, 1, obj_id=i))
    return out


def _run(name: str, seg: Any, images: list[LabelledImage], prompted: bool) -> dict:
    rows = []
    for img in images:
        bgr = img.image()
        gt = img.masks()
        prompts = _clicks(img, gt) if prompted else []
        seg.reset()
        t0 = time.perf_counter()
        insts = seg.segment(bgr, prompts)
        ms = 1e3 * (time.perf_counter() - t0)
        size = (bgr.shape[1], bgr.shape[0])
        dets = (
            np.stack([d.full_mask(size) for d in insts])
            if insts
            else np.zeros((0, size[1], size[0]), bool)
        )
        row = {"image": img.file, **evaluate(gt, dets, [o.name for o in img.objects])}
        row["segment_ms"] = round(ms, 1)
        if prompted:
            row["clicks"] = [[round(p.u_px, 1), round(p.v_px, 1)] for p in prompts]
        rows.append(row)
    return {
        "segmenter": name,
        "device": getattr(seg, "device", "cpu"),
        **_totals(rows),
        "images": rows,
    }


def _totals(rows: list[dict]) -> dict:
    labelled = sum(r["labelled"] for r in rows)
    matched = sum(r["matched"] for r in rows)
    ious = [v for r in rows for v in r["ious"]]
    return {
        "labelled": labelled,
        "detections": sum(r["detections"] for r in rows),
        "matched": matched,
        "false_positives": sum(r["false_positives"] for r in rows),
        "missed": labelled - matched,
        "recall": matched / labelled if labelled else None,
        "max_false_positives_per_image": max((r["false_positives"] for r in rows), default=0),
        "fp_mostly_border": sum(r["fp_mostly_border"] for r in rows),
        "median_iou": float(np.median(ious)) if ious else None,
    }


def meets_targets(row: dict) -> list[str]:
    """The :data:`TARGETS` that a segmenter's row misses, in words (empty: all met)."""
    t = TARGETS
    out = []
    if row.get("recall") is None or row["recall"] < t["recall"]:
        out.append(f"recall {_pct(row.get('recall'))} < {_pct(t['recall'])}")
    if row["max_false_positives_per_image"] > t["max_false_positives_per_image"]:
        out.append(
            f"{row['max_false_positives_per_image']} false positives on one image "
            f"> {t['max_false_positives_per_image']}"
        )
    if row.get("median_iou") is None or row["median_iou"] < t["median_iou"]:
        out.append(f"median IoU {_num(row.get('median_iou'))} < {t['median_iou']}")
    if row.get("fp_mostly_border", 0):
        out.append(f"{row['fp_mostly_border']} detection(s) mostly frame border")
    return out


def bench_perception_real(
    which: Sequence[str] | None = None,
    folder: str | Path = DEFAULT_SET,
    *,
    promptable_weights: Path | None = None,
) -> dict:
    """Runs the real-image bench (module docstring) and returns its report.

    ``promptable_weights``: the promptable model's weights file (None: the shipped ones).

    Raises:
        LabelError: The set's ``labels.json`` is missing or malformed.
    """
    from polyhop.perception.errors import SegmenterError
    from polyhop.perception.opencv_segmenter import OpenCVSegmenter, OpenCVSegmenterConfig

    images = load_labels(folder)
    which = list(which or SEGMENTERS)
    report: dict = {
        "machine": machine_info(),
        "set": str(Path(folder)),
        "match_iou": MATCH_IOU,
        "targets": TARGETS,
        "images": [
            {
                "file": i.file,
                "size": list(i.size),
                "objects": len(i.objects),
                "conditions": i.conditions,
            }
            for i in images
        ],
        "segmenters": [],
    }
    for name in which:
        if name == "opencv":
            with OpenCVSegmenter(OpenCVSegmenterConfig()) as seg:
                row = _run("opencv", seg, images, prompted=False)
            row["misses_targets"] = meets_targets(row)
            report["segmenters"].append(row)
        elif name == "promptable":
            why = _promptable_problem(promptable_weights)
            if why:
                report["segmenters"].append({"segmenter": name, "skipped": why})
                continue
            from polyhop.perception.promptable import PromptableSegmenter, PromptableSegmenterConfig

            cfg = PromptableSegmenterConfig(
                weights=promptable_weights, device="cpu", auto_prompt="none"
            )
            try:
                with PromptableSegmenter(cfg) as pseg:
                    report["segmenters"].append(_run(name, pseg, images, prompted=True))
            except SegmenterError as e:
                report["segmenters"].append({"segmenter": name, "skipped": str(e)})
        elif name == "sam2":
            report["segmenters"].append(_sam2(images))
        else:
            raise ValueError(f"unknown segmenter {name!r} ({', '.join(SEGMENTERS)})")
    return report


def _promptable_problem(weights: Path | None = None) -> str:
    import importlib.util

    from polyhop.perception.promptable import DEFAULT_WEIGHTS

    if importlib.util.find_spec("torch") is None:
        return "torch is not installed (the stack extra)"
    path = DEFAULT_WEIGHTS if weights is None else Path(weights)
    if not path.is_file():
        return f"no weights at {path}"
    return ""


def _sam2(images: list[LabelledImage]) -> dict:
    from polyhop.perception.errors import SegmenterError
    from polyhop.perception.sam2_adapter import Sam2Segmenter, Sam2SegmenterConfig, sam2_available

    ckpt = os.environ.get("POLYHOP_SAM2_CHECKPOINT")
    if not sam2_available():
        return {"segmenter": "sam2", "skipped": "sam2 not installed"}
    if not ckpt:
        return {"segmenter": "sam2", "skipped": "POLYHOP_SAM2_CHECKPOINT not set"}
    cfg = Sam2SegmenterConfig(
        checkpoint=Path(ckpt),
        mode="image",
        model_cfg=os.environ.get("POLYHOP_SAM2_MODEL_CFG", "configs/sam2.1/sam2.1_hiera_s.yaml"),
    )
    try:
        with Sam2Segmenter(cfg) as seg:
            return _run("sam2", seg, images, prompted=True)
    except SegmenterError as e:
        return {"segmenter": "sam2", "skipped": str(e)}


# ------------------------------------------------------------------------------- output


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def format_table(report: dict) -> str:
    """The report as a plain-text table: one line per image and segmenter, then totals."""
    head = (
        f"{'image':<16} {'segmenter':<11} {'labelled':>8} {'detected':>8} {'matched':>7} "
        f"{'false pos (border)':>18} {'missed':>6} {'median IoU':>10}"
    )
    lines = [head, "-" * len(head)]
    done = [s for s in report["segmenters"] if not s.get("skipped")]
    for img in report["images"]:
        for s in done:
            r = next(x for x in s["images"] if x["image"] == img["file"])
            fp = f"{r['false_positives']} ({r['fp_touching_border']})"
            lines.append(
                f"{img['file']:<16} {s['segmenter']:<11} {r['labelled']:>8} {r['detections']:>8} "
                f"{r['matched']:>7} {fp:>18} {r['missed']:>6} {_num(r['median_iou']):>10}"
            )
    lines.append("-" * len(head))
    for s in report["segmenters"]:
        if s.get("skipped"):
            lines.append(f"{s['segmenter']}: skipped ({s['skipped']})")
            continue
        lines.append(
            f"{s['segmenter']} on {s['device']}: {s['matched']}/{s['labelled']} matched "
            f"(recall {_pct(s['recall'])}), {s['false_positives']} false positives "
            f"(at most {s['max_false_positives_per_image']} on one image, "
            f"{s['fp_mostly_border']} mostly frame border), median IoU {_num(s['median_iou'])}"
        )
        if "misses_targets" in s:
            miss = s["misses_targets"]
            lines.append(
                f"  targets (recall >= {_pct(TARGETS['recall'])}, <= "
                f"{TARGETS['max_false_positives_per_image']} false positive per image, median "
                f"IoU >= {TARGETS['median_iou']}, none mostly border): "
                + ("met" if not miss else "NOT met: " + "; ".join(miss))
            )
    lines.append("(false pos (border): false positives, of which touching the image border)")
    return "\n".join(lines)
