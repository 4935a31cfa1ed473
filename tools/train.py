"""``polyhop perception train``: the promptable model, trained on randomised rendered scenes
and on composites over real-texture floors, through a camera model.

Data, two pools drawn from equally:

* ``scenes`` rendered bench scenes (:func:`polyhop.perception.scene.bench_scene`) with a random
  workspace size (so obstacles span 15–120 px), 4–11 convex prisms of random size, height and
  colour on random floors under random lights (shadows included), rendered at 640×480 with
  their ground-truth obstacle-index images; the network sees them at half resolution;
* ``composites`` 2-D composites at the network's resolution (:mod:`polyhop.tools.composite`):
  ellipses, rounded boxes, polygons, bars and propeller-like shapes, light or dark, on floors
  cut from CC0 photographs of brick, grass and gravel (``textures/``) or flat, with cast
  shadows, rims, highlights and sometimes a dark frame along the edges.

Held-out scenes use render seeds the training never sees.

Training: each sample is one object of one scene in a ``crop``-square crop around it, turned
and flipped (an overhead view has no up), lens-distorted and put through the camera effects of
:class:`~polyhop.tools.camera_augment.CameraAugment` (exposure, white balance, tone curve,
contrast, light ramp, vignetting, blur, noise, JPEG, greyscale); then a click inside the object
(away from its edge; sometimes a second positive click or a negative click on a neighbour).
Loss: binary cross-entropy + Dice on the logits upsampled to the input. AdamW with a one-cycle
schedule; about 12 minutes on two CPU threads (CUDA not measured).

The report (held-out IoU at full resolution, one click per object at its most interior point;
and, in a checkout, recall and false positives on the real photographs of ``tests/data/real``
with one click per object) is stored in the weights file next to the state dict.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polyhop.progress import progress

__all__ = ["TrainOptions", "train", "render_scenes", "evaluate", "new_weights_path"]

log = logging.getLogger(__name__)


def new_weights_path(folder: Path = Path(".")) -> Path:
    """``promptable-YYYYmmdd-HHMMSS.pt`` in ``folder`` (a suffix ``-N`` if that exists): where a
    training run writes when it is not told where, so it never replaces other weights."""
    stem = time.strftime("promptable-%Y%m%d-%H%M%S")
    path, n = folder / f"{stem}.pt", 1
    while path.exists():
        n += 1
        path = folder / f"{stem}-{n}.pt"
    return path


TRAIN_SEED_BASE = 10_000
HELDOUT_SEED_BASE = 900_000
COMPOSITE_SEED_BASE = 50_000


@dataclass(frozen=True, kw_only=True)
class TrainOptions:
    # weights file; None: a new file in the current folder (new_weights_path), never the shipped
    # weights (point the promptable segmenter's `weights` at the result to use it)
    out: Path | None = None
    scenes: int = 160  # training scenes
    heldout: int = 8  # held-out scenes for the report
    steps: int = 4000  # optimiser steps
    batch: int = 16
    lr: float = 2e-3
    # training crop side at the network's input resolution (320 x 240); 160 and 192 (with larger
    # and longer composite shapes) were tried and did worse on the real photographs
    crop: int = 128
    threads: int = 2
    device: str | None = None  # None: cuda when present
    seed: int = 0
    cache: Path | None = None  # keep the rendered data set here (npz)
    # composite scenes on real-texture floors (polyhop.tools.composite), drawn from as often as
    # the renders; 0: renders only
    composites: int = 600
    augment: bool = True  # camera effects (polyhop.tools.camera_augment); False: light jitter


def _random_scene(seed: int):
    """A random bench scene and its polygons (see the module docstring)."""
    import dataclasses

    from polyhop.perception.scene import bench_scene, random_style
    from polyhop.planning import generators

    rng = np.random.default_rng(seed)
    size = float(rng.uniform(2.0, 5.0))
    n = int(rng.integers(4, 12))
    r_hi = float(rng.uniform(0.18, 0.35)) * size / 3.0
    for _ in range(10):
        try:
            sc = generators.forest(
                n,
                seed=seed,
                size_m=size,
                radius_m=(0.35 * r_hi, r_hi),
                min_gap_m=float(rng.uniform(0.01, 0.08)),
                clearance_m=0.0,
            )
            break
        except ValueError:
            n = max(2, n - 2)
    inset = 0.08 * size
    polys = [inset + p * (1 - 2 * inset / size) for p in sc.obstacles]
    heights = rng.uniform(0.04, 0.45, len(polys))
    style = random_style(rng, len(polys))
    scene = bench_scene(
        (0.0, 0.0, size, size),
        polys,
        heights_m=heights,
        style=style,
        markers=bool(rng.random() < 0.5),
    )
    return dataclasses.replace(scene)


def render_scenes(seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Renders scenes; returns ``images (N, 480, 640, 3) uint8 RGB`` and ``labels (N, 480,
    640) int16`` (obstacle index, -1 floor)."""
    from polyhop.perception.scene import SceneRenderer

    imgs, labs = [], []
    for s in progress(seeds, "rendering scenes", unit="scene"):
        with SceneRenderer(_random_scene(s)) as r:
            imgs.append(r.render())
            labs.append(r.render_labels().astype(np.int16))
    return np.stack(imgs), np.stack(labs)


def _half(images: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    hi = np.stack([cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA) for im in images])
    hl = labels[:, ::2, ::2].copy()  # nearest: the label of the top-left sub-pixel
    return hi, hl


def _samples(labels: np.ndarray, min_area: int = 12) -> list[tuple[int, int]]:
    out = []
    for i, lab in enumerate(labels):
        ids, counts = np.unique(lab[lab >= 0], return_counts=True)
        out += [(i, int(k)) for k, c in zip(ids, counts) if c >= min_area]
    return out


def _crop_origin(rng, lo: int, hi: int, size: int, crop: int) -> int:
    """A crop start along one axis that keeps ``[lo, hi]`` (an object's extent) inside the crop
    with an 8-pixel margin where it fits, else centres it."""
    a, b = max(hi - crop + 8, 0), min(lo - 8, size - crop)
    start = int(rng.integers(a, b + 1)) if a <= b else (lo + hi) // 2 - crop // 2
    return int(np.clip(start, 0, size - crop))


def _make_batch(rng, images, labels, samples, batch: int, crop: int, augment=None):
    """A training batch: for each of ``batch`` samples (``(image index, object index)`` drawn
    from ``samples``, a list of such lists drawn from with equal weight) a ``crop``-square crop
    around the object, turned and flipped (an overhead view has no up), lens-distorted and
    camera-augmented (``augment``, a :class:`~polyhop.tools.camera_augment.CameraAugment`;
    None: a light brightness, colour and noise jitter only), then clicks drawn on the
    transformed mask: one inside, sometimes a second inside or one on a neighbour
    (negative)."""
    import cv2

    from polyhop.tools.camera_augment import distort

    xs: list[np.ndarray] = []
    ms: list[np.ndarray] = []
    pts: list[np.ndarray] = []
    lbs: list[list[int]] = []
    h, w = labels.shape[1:]
    while len(xs) < batch:
        pool = samples[int(rng.integers(len(samples)))]
        i, k = pool[int(rng.integers(len(pool)))]
        lab = labels[i]
        ys, xx = np.nonzero(lab == k)
        cy = _crop_origin(rng, int(ys.min()), int(ys.max()), h, crop)
        cx = _crop_origin(rng, int(xx.min()), int(xx.max()), w, crop)
        img = images[i, cy : cy + crop, cx : cx + crop].astype(np.float32) / 255.0
        lab_c = lab[cy : cy + crop, cx : cx + crop]
        for _ in range(int(rng.integers(4))):
            img, lab_c = np.rot90(img), np.rot90(lab_c)
        if rng.random() < 0.5:
            img, lab_c = img[:, ::-1], lab_c[:, ::-1]
        img, lab_c = np.ascontiguousarray(img), np.ascontiguousarray(lab_c)
        if augment is not None and rng.random() < 0.4:
            img, lab_c = distort(rng, img, lab_c)
        m = lab_c == k
        if not m.any():  # none of it in the crop (distorted out, or a ring round the centre)
            continue
        d = cv2.distanceTransform(np.pad(m.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        cand = np.argwhere(d >= max(0.35 * d.max(), 1.0))
        if not len(cand):
            cand = np.argwhere(m)
        p = cand[int(rng.integers(len(cand)))]
        clicks = [(float(p[1]), float(p[0]), 1)]
        if rng.random() < 0.25:
            q = cand[int(rng.integers(len(cand)))]
            clicks.append((float(q[1]), float(q[0]), 1))
        if rng.random() < 0.25:
            other = np.argwhere((lab_c != k) & (lab_c >= 0))
            if len(other):
                q = other[int(rng.integers(len(other)))]
                clicks.append((float(q[1]), float(q[0]), 0))
        if augment is not None:
            img = augment(rng, img)
        else:
            img = img * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3)
            img = (img - img.mean()) * rng.uniform(0.8, 1.2) + img.mean()
            img = img + rng.normal(0, rng.uniform(0, 0.02), img.shape)
        xs.append(np.clip(img, 0, 1).transpose(2, 0, 1))
        ms.append(m.astype(np.float32))
        pts.append(np.array([(u, v) for u, v, _ in clicks], np.float32))
        lbs.append([c[2] for c in clicks])
    n = max(len(p) for p in pts)
    P = np.zeros((batch, n, 2), np.float32)
    L = np.full((batch, n), 2, np.int64)
    for b, (p, l_) in enumerate(zip(pts, lbs)):
        P[b, : len(p)] = p
        L[b, : len(l_)] = l_
    return (np.ascontiguousarray(np.stack(xs), np.float32), np.stack(ms)[:, None], P, L)


def evaluate(
    segmenter, images: np.ndarray, labels: np.ndarray, *, min_area_px: int = 150
) -> np.ndarray:
    """IoU of each object of each scene at full resolution, one click at its interior point.

    Args:
        segmenter: An open :class:`~polyhop.perception.promptable.PromptableSegmenter`.
        images: ``(N, H, W, 3)`` RGB; labels: ``(N, H, W)`` obstacle indices.
        min_area_px: Objects smaller than this (e.g. cut by the border) are skipped.

    Returns:
        ``(M,)`` float64 IoUs.
    """
    from polyhop.perception.promptable import interior_point
    from polyhop.perception.segmenter import Prompt

    ious = []
    for img, lab in zip(images, labels):
        bgr = np.ascontiguousarray(img[:, :, ::-1])
        ids = [k for k in np.unique(lab[lab >= 0]) if (lab == k).sum() >= min_area_px]
        sets = [[Prompt(*interior_point(lab == k), 1)] for k in ids]
        logits = segmenter.predict(bgr, sets)
        for k, lg, ps in zip(ids, logits, sets):
            from polyhop.perception.promptable import _component_at

            m = _component_at(lg > 0, (ps[0].u_px, ps[0].v_px))
            if m is not None and segmenter.config.refine_edges:
                from polyhop.perception.opencv_segmenter import _refine_edges

                m = _refine_edges(bgr, m.astype(np.uint8), 2).astype(bool)
            gt = lab == k
            if m is None:
                ious.append(0.0)
                continue
            ious.append(float((m & gt).sum() / max((m | gt).sum(), 1)))
    return np.array(ious)


def _real_set_report(weights: Path) -> dict:
    """The new weights on the real photographs of the checkout (``tests/data/real``), one click
    per object: ``real_recall`` (matches at IoU >= 0.5), ``real_false_positives``,
    ``real_median_iou``; empty where the set is not there (an installed package)."""
    from polyhop.tools.bench_perception_real import DEFAULT_SET, bench_perception_real

    if not (DEFAULT_SET / "labels.json").is_file():
        return {}
    row = bench_perception_real(["promptable"], promptable_weights=weights)["segmenters"][0]
    if "skipped" in row:
        return {}
    return {
        "real_objects": row["labelled"],
        "real_recall": row["recall"],
        "real_false_positives": row["false_positives"],
        "real_median_iou": row["median_iou"],
    }


def train(opts: TrainOptions) -> dict:
    """Renders the data, trains, evaluates on held-out scenes, writes the weights.

    Returns:
        The training report (also stored in the weights file).
    """
    import torch
    from torch.nn import functional as F

    from polyhop.perception.promptable import (
        PromptableSegmenter,
        PromptableSegmenterConfig,
    )
    from polyhop.perception.promptable_model import MODEL_CONFIG, PromptableNet

    out = Path(opts.out) if opts.out is not None else new_weights_path()
    torch.manual_seed(opts.seed)
    torch.set_num_threads(opts.threads)
    dev = torch.device(opts.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    t0 = time.perf_counter()
    cache = Path(opts.cache) if opts.cache else None
    if cache is not None and (cache / "train.npz").is_file():
        z = np.load(cache / "train.npz")
        images, labels = z["images"], z["labels"]
        zh = np.load(cache / "heldout.npz")
        h_images, h_labels = zh["images"], zh["labels"]
    else:
        images, labels = render_scenes(
            [TRAIN_SEED_BASE + opts.seed * 1000 + i for i in range(opts.scenes)]
        )
        h_images, h_labels = render_scenes([HELDOUT_SEED_BASE + i for i in range(opts.heldout)])
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(cache / "train.npz", images=images, labels=labels)
            np.savez_compressed(cache / "heldout.npz", images=h_images, labels=h_labels)
    render_s = time.perf_counter() - t0
    log.info("rendered %d + %d scenes in %.0f s", len(images), len(h_images), render_s)
    small, small_lab = _half(images, labels)
    pools = [_samples(small_lab)]
    if opts.composites:
        from polyhop.tools.composite import composite_scenes

        c_img, c_lab = composite_scenes(opts.composites, COMPOSITE_SEED_BASE + opts.seed)
        pools.append([(i + len(small), k) for i, k in _samples(c_lab)])
        small, small_lab = np.concatenate([small, c_img]), np.concatenate([small_lab, c_lab])
    from polyhop.tools.camera_augment import CameraAugment

    augment = CameraAugment() if opts.augment else None
    net = PromptableNet(**MODEL_CONFIG).to(dev)
    optim = torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        optim, max_lr=opts.lr, total_steps=opts.steps, pct_start=0.1
    )
    rng = np.random.default_rng(opts.seed)
    t1 = time.perf_counter()
    net.train()
    losses = []
    for step in progress(range(opts.steps), "training", unit="step"):
        x, m, p, lb = _make_batch(rng, small, small_lab, pools, opts.batch, opts.crop, augment)
        x, m = torch.from_numpy(x).to(dev), torch.from_numpy(m).to(dev)
        p, lb = torch.from_numpy(p).to(dev), torch.from_numpy(lb).to(dev)
        logits = net.decode(net.encode(x), p, lb, (opts.crop, opts.crop))
        logits = F.interpolate(logits, size=m.shape[-2:], mode="bilinear", align_corners=False)
        bce = F.binary_cross_entropy_with_logits(logits, m)
        prob = torch.sigmoid(logits)
        dice = 1 - (2 * (prob * m).sum((1, 2, 3)) + 1) / (
            prob.sum((1, 2, 3)) + m.sum((1, 2, 3)) + 1
        )
        loss = bce + dice.mean()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == opts.steps - 1:
            log.info(
                "step %d/%d loss %.4f (%.0f s)",
                step,
                opts.steps,
                float(np.mean(losses[-100:])),
                time.perf_counter() - t1,
            )
    train_s = time.perf_counter() - t1
    net.eval().cpu()
    blob = {
        "model_config": dict(MODEL_CONFIG),
        "state_dict": net.state_dict(),
        "input_size": [320, 240],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, out)
    with PromptableSegmenter(
        PromptableSegmenterConfig(
            weights=out, device="cpu", threads=opts.threads, auto_prompt="none"
        )
    ) as seg:
        ious = evaluate(seg, h_images, h_labels)
    real = _real_set_report(out)
    report = {
        "steps": opts.steps,
        "batch": opts.batch,
        "scenes": len(images),
        "heldout_scenes": len(h_images),
        "heldout_objects": int(len(ious)),
        "heldout_iou_mean": float(ious.mean()),
        "heldout_iou_min": float(ious.min()),
        "heldout_iou_p10": float(np.percentile(ious, 10)),
        **real,
        "composites": opts.composites,
        "crop": opts.crop,
        "augment": opts.augment,
        "final_loss": float(np.mean(losses[-100:])),
        "render_s": render_s,
        "train_s": train_s,
        "device": str(dev),
        "threads": opts.threads,
        "params": int(sum(v.numel() for v in net.parameters())),
        "weights": str(out),
    }
    blob["train_report"] = {k: v for k, v in report.items() if k != "weights"}
    torch.save(blob, out)
    report["weights_bytes"] = out.stat().st_size
    (out.with_suffix(".json")).write_text(json.dumps(report, indent=1) + "\n")
    return report
