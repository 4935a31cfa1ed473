"""The default segmenter: a floor model and colour cues in OpenCV, no learning, no GPU.

An overhead camera mostly sees floor. Each frame:

1. **Features.** The image is lightly blurred (``blur_px``, against sensor noise and fine floor
   texture) and converted to CIELAB: lightness ``L`` and chroma ``(a, b)``.
2. **Floor model.** Either a per-pixel reference (``background``: an image of the empty floor,
   e.g. taken at calibration) or, by default, a *global* model fitted to the frame itself:
   smooth polynomial surfaces (degree ``floor_degree``) for ``log L``, ``a`` and ``b`` over the
   image, fitted by trimmed least squares on a sample grid so that obstacles (up to about half
   the image) do not bend them. The lightness fit starts from the samples nearest a local
   median and clips at ``light_clip`` robust sigmas, so that objects chroma cannot tell from
   the floor (a grey photograph, white or grey objects) do not bend it either. The lightness
   surface absorbs uneven lighting (vignetting, a window on one side, a lamp's hot spot); a
   local correction then follows what the polynomial misses, learning only from pixels that
   are floor beyond doubt (``local_margin``). The robust spread of the floor residuals sets
   the chroma tolerance, so a textured floor widens its own tolerance.
3. **Classification.** A pixel is obstacle when its chroma is far from the floor's
   (``chroma_sigma`` robust standard deviations, and at least ``min_chroma``), or its lightness
   ratio to the floor surface is outside ``[dark_ratio, bright_ratio]`` — on an even floor the
   bright bound comes down to ``light_sigma`` spreads of the floor's lightness (at least
   ``min_bright_ratio``: a white object on a light floor). Shadows keep the floor's chroma and
   are darker by at most ``1 / dark_ratio``: they stay floor.
4. **Morphology.** An opening removes specks and thin lines (tile grout, cracks), holes inside
   a blob are filled (labels, highlights), and connected components become instances. Objects
   that touch are split where the floor shows between them, or where the blob narrows to a
   neck (``split_neck_px``, ``split_neck_frac`` of its widest part: round objects side by
   side, objects joined by a shadow); a thin seam of floor is kept by using no closing across
   blobs.
5. **Not objects.** A strip along the frame's edge (``border_strip_ratio``), a sliver within
   ``border_sliver`` of it (a dark or bright corner of the photograph) and a blob whose colour
   hardly differs from the floor just around it (``min_contrast``: vignetting, a bright
   corner, where a threshold crosses a smooth ramp of light) are dropped.
6. **Prompts and ids.** Positive clicks select the blobs under them (the nearest within
   ``prompt_radius_px``), negative clicks exclude blobs; ids come from the
   :class:`~polyhop.perception.tracking.InstanceTracker`.

Everything is vectorised OpenCV/numpy (no per-pixel Python), the floor model at ``work_scale``
and the edges at full resolution (640×480 in ≈20 ms on one core of a loaded machine; see
``docs/benchmarks.md``). ``docs/perception.md`` ("Real photographs") has its figures on real
photographs labelled by hand.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from polyhop.perception.errors import SegmenterError
from polyhop.perception.segmenter import Instance, Prompt, Segmenter, SegmenterConfig
from polyhop.perception.tracking import InstanceTracker

__all__ = ["OpenCVSegmenterConfig", "OpenCVSegmenter", "FloorModel"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class OpenCVSegmenterConfig(SegmenterConfig):
    """Settings of the floor-model segmenter (defaults suit 640×480 overhead views)."""

    type: Literal["opencv"] = "opencv"
    blur_px: float = 0.0  # Gaussian sigma of a pre-blur against noise, pixels (0: none)
    work_scale: float = 0.5  # floor model and classification at this fraction of the size
    background: Path | None = None  # image of the empty floor (None: global floor model)
    floor_degree: int = 4  # polynomial degree of the floor's lightness surface (chroma: <= 2)
    sample_step_px: int = 12  # sample grid step of the floor fit, pixels (full resolution)
    trim_fraction: float = 0.5  # fraction of samples (closest to the surface) kept per refit
    light_keep: float = 0.8  # fraction of floor-chroma samples kept for the lightness fit
    light_clip: float = 3.0  # ... and only those within this many robust sigmas of the surface
    local_refine: bool = True  # follow lighting the polynomial misses, from the floor around
    local_sigma: float = 0.06  # scale of that local correction, fraction of the image height
    local_passes: int = 4  # rounds of local correction (each reclaims floor next to floor)
    # ... learning only from pixels within this fraction of every obstacle threshold (chroma;
    # lightness in log ratio, the same on both sides): an object just below a threshold is
    # not learnt as floor
    local_margin: float = 0.8
    chroma_sigma: float = 5.0  # obstacle: chroma beyond this many robust sigmas of the floor
    min_chroma: float = 9.0  # ... and beyond this CIELAB distance in (a, b)
    dark_ratio: float = 0.45  # obstacle: darker than this fraction of the floor (shadows: above)
    bright_ratio: float = 1.35  # obstacle: brighter than this multiple of the floor
    # ... or, on a floor whose lightness varies little, brighter than this many robust sigmas
    # of its (log) lightness, but at least min_bright_ratio (a white object on a light floor)
    light_sigma: float = 4.0
    min_bright_ratio: float = 1.12  # the lowest brightness ratio that light_sigma may give
    open_px: int = 3  # opening kernel side, pixels (odd; 1: none)
    fill_holes: bool = True  # fill holes inside blobs
    refine_edges: bool = True  # re-decide edge pixels by their mix of object and floor colour
    edge_band_px: int = 2  # half-width of the re-decided band along blob edges, pixels
    min_area_px: int = 30  # smallest blob, pixels
    split_neck_px: float = 3.0  # split a blob whose parts meet in a neck narrower than 2x this
    # ... or narrower than this fraction of the widest part (touching round objects, objects
    # joined by a cast shadow); 0: only split_neck_px
    split_neck_frac: float = 0.6
    # drop a blob whose mean colour is within this CIELAB distance of the floor just around
    # it: a lighting feature (vignetting, a bright corner), not an object's edge
    min_contrast: float = 5.0
    # drop a strip along the frame's edge: a blob touching the image border over at least this
    # many times its depth into the image (a wall, a frame, a dark margin); 0: keep them
    border_strip_ratio: float = 6.0
    # ... and a sliver: a blob touching the border that lies wholly within this fraction of the
    # image's smaller side from it (at least 4 px; a dark or bright corner of the photograph)
    border_sliver: float = 0.03
    prompt_radius_px: float = 15.0  # a click this close to a blob selects it
    max_missed: int = 10  # frames a track survives unseen
    max_jump_px: float = 40.0  # largest centroid move per frame that keeps an id

    def __post_init__(self) -> None:
        if not 0.1 <= self.work_scale <= 1.0:
            raise ValueError(f"work_scale must be in [0.1, 1], got {self.work_scale!r}")
        if not 0 <= self.floor_degree <= 4:
            raise ValueError(f"floor_degree must be in 0..4, got {self.floor_degree!r}")
        if self.sample_step_px < 1:
            raise ValueError(f"sample_step_px must be >= 1, got {self.sample_step_px!r}")
        if not 0.1 <= self.trim_fraction <= 1.0:
            raise ValueError(f"trim_fraction must be in [0.1, 1], got {self.trim_fraction!r}")
        if not 0 < self.dark_ratio < 1 < self.bright_ratio:
            raise ValueError(
                f"need 0 < dark_ratio < 1 < bright_ratio, got {self.dark_ratio!r}, "
                f"{self.bright_ratio!r}"
            )
        if self.open_px < 1 or self.open_px % 2 == 0:
            raise ValueError(f"open_px must be odd and >= 1, got {self.open_px!r}")
        for name in ("blur_px", "chroma_sigma", "min_chroma", "prompt_radius_px", "max_jump_px"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


def _lab(image_bgr: np.ndarray, blur_px: float) -> np.ndarray:
    """``(H, W, 3)`` float32 CIELAB: L in [0, 100], a and b centred on 0 (8-bit conversion)."""
    import cv2

    img = image_bgr
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    lab = cv2.cvtColor(img, cv2.COLOR_BGR2Lab).astype(np.float32)
    lab -= _LAB_OFFSET
    lab *= _LAB_SCALE
    return lab


_LAB_OFFSET = np.array([0.0, 128.0, 128.0], np.float32)
_LAB_SCALE = np.array([100.0 / 255.0, 1.0, 1.0], np.float32)


class FloorModel:
    """Per-pixel expected floor appearance and the floor's spread.

    Attributes:
        l: ``(H, W)`` float32 expected lightness L of the floor (CIELAB, 0..100).
        ab: ``(H, W, 2)`` float32 expected chroma ``(a, b)`` of the floor.
        sigma_ab: Robust standard deviation of the floor's chroma residual.
        sigma_l: Robust standard deviation of the floor's ``log(1 + L)`` residual (0: unknown,
            e.g. a background image).
    """

    def __init__(
        self, l: np.ndarray, ab: np.ndarray, sigma_ab: float, sigma_l: float = 0.0
    ) -> None:
        self.l = l
        self.ab = ab
        self.sigma_ab = sigma_ab
        self.sigma_l = sigma_l

    @classmethod
    def from_background(cls, lab: np.ndarray) -> "FloorModel":
        """From a Lab image of the empty floor (per-pixel reference)."""
        return cls(lab[:, :, 0].copy(), lab[:, :, 1:3].copy(), 1.5)

    @classmethod
    def fit(
        cls,
        lab: np.ndarray,
        degree: int,
        step: int,
        trim: float,
        light_keep: float = 0.8,
        light_clip: float = 3.0,
    ) -> "FloorModel":
        """Robust global fit of smooth surfaces to the frame (module docstring, step 2).

        Chroma first: lighting and shadows change the floor's lightness much more than its
        chroma, so the chroma surfaces are fitted with ``trim`` (keeping the closest samples),
        and the samples whose chroma then looks like floor — dark corners included — carry
        the lightness fit. That fit starts from the ``trim`` samples closest to their median
        lightness with a plane, then a quadric, then ``degree``; each round keeps the samples
        within ``light_clip`` robust sigmas of the surface (and at most the closest
        ``light_keep``), so objects that chroma cannot tell from the floor (a grey image,
        white or grey objects) do not bend it even when they cover much of the frame.
        """
        import cv2

        h, w = lab.shape[:2]
        sample = lab[step // 2 :: step, step // 2 :: step]
        sh, sw = sample.shape[:2]
        gy, gx = np.mgrid[0:sh, 0:sw]
        u = ((gx.ravel() * step + step // 2) / max(w - 1, 1)) * 2 - 1
        v = ((gy.ravel() * step + step // 2) / max(h - 1, 1)) * 2 - 1
        sample = sample.reshape(-1, 3).astype(np.float64)
        ab = sample[:, 1:3]
        basis_c = _basis(u, v, min(degree, 2))
        dist = np.hypot(*(ab - np.median(ab, axis=0)).T)
        keep = dist <= np.quantile(dist, trim)
        for _ in range(3):
            coef_c = _lsq(basis_c[keep], ab[keep])
            dist = np.hypot(*(ab - basis_c @ coef_c).T)
            keep = dist <= np.quantile(dist, trim)
        sigma_ab = float(max(np.median(dist) / 1.1774, 0.5))  # Rayleigh median → sigma
        floorish = dist <= max(3.0 * sigma_ab, 4.0)
        if floorish.sum() < 3 * basis_c.shape[1]:
            floorish = keep
        basis_l = _basis(u, v, degree)
        log_l = np.log1p(sample[:, 0])
        # robust start: the samples closest to a local median of the lightness (a median over
        # windows larger than an object: floor wherever the floor is most of a window)
        grid = log_l.reshape(sh, sw)
        q = np.clip(grid * (255.0 / np.log1p(100.0)), 0, 255).astype(np.uint8)
        ksz = max(3, (min(sh, sw) // 4) | 1)
        med = cv2.medianBlur(q, ksz).astype(np.float64).ravel() * (np.log1p(100.0) / 255.0)
        r = np.abs(log_l - med)
        sel = floorish & (r <= np.quantile(r[floorish], trim))
        # a plane, a quadric and the full degree on the closest `trim` samples, then two
        # rounds on those within `light_clip` robust sigmas (at most the closest `light_keep`)
        rounds = [(min(d, degree), False) for d in (1, 2, degree)] + [(degree, True)] * 2
        for d, clip in rounds:
            k = (d + 1) * (d + 2) // 2  # _basis orders monomials by total degree
            coef_l = np.zeros(basis_l.shape[1])
            coef_l[:k] = _lsq(basis_l[sel, :k], log_l[sel])
            r = np.abs(log_l - basis_l @ coef_l)
            rs = np.sort(r[floorish])  # quantiles of the floor-chroma samples' residuals
            # the fit's sigma from the closest quarter (|r| of a normal: q25 = 0.3186 sigma),
            # so that objects covering up to half the samples do not inflate it
            sigma_fit = max(_sorted_quantile(rs, 0.25) / 0.3186, 1e-3)
            if clip:
                lim = min(_sorted_quantile(rs, light_keep), light_clip * sigma_fit)
            else:
                lim = _sorted_quantile(rs, trim)
            sel = floorish & (r <= lim)
            if sel.sum() < 2 * basis_l.shape[1]:  # too few to fit: keep the closest half
                sel = floorish & (r <= _sorted_quantile(rs, 0.5))
        # the floor's spread for the lightness threshold: the median residual, which a floor of
        # two tones (a checkerboard, tiles) or of coarse texture makes large
        sigma_l = float(max(1.4826 * np.median(r[floorish]), 1e-3))
        # Evaluate the surfaces on a coarse grid and upsample (smooth, cheap).
        ch, cw = max(h // 8, 2), max(w // 8, 2)
        gu, gv = np.meshgrid(np.linspace(-1, 1, cw), np.linspace(-1, 1, ch))
        cu, cv_ = gu.ravel(), gv.ravel()
        surf = np.empty((ch * cw, 3))
        surf[:, 0] = np.expm1(_basis(cu, cv_, degree) @ coef_l)
        surf[:, 1:3] = _basis(cu, cv_, min(degree, 2)) @ coef_c
        surf = cv2.resize(
            surf.reshape(ch, cw, 3).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR
        )
        return cls(surf[:, :, 0], surf[:, :, 1:3], sigma_ab, sigma_l)


def _local_correction(
    lab: np.ndarray,
    floor: FloorModel,
    seg: "OpenCVSegmenter",
    passes: int,
    sigma_frac: float = 0.06,
    margin: float = 0.8,
) -> FloorModel:
    """The floor model corrected by the smoothed residual of the pixels that are floor.

    Normalised convolution at a quarter of the working resolution: ``blur(residual · w) /
    blur(w)`` with ``w`` the pixels that are floor beyond doubt (within ``margin`` of every
    obstacle threshold, :meth:`OpenCVSegmenter._sure_floor`): obstacles never feed the
    correction, nor do an object only just below a threshold (it would be learnt as floor and
    vanish) or the coarse pixels on an object's edge (part object, they would pull the floor
    towards the object's colour), while the floor around a misjudged patch (a dark corner, a
    lamp's spot) pulls the model towards it. Each of ``passes`` rounds re-classifies (at that
    coarse resolution) and reclaims more floor next to floor; the correction is upsampled
    once at the end.
    """
    import cv2

    h, w = lab.shape[:2]
    sw, sh = max(w // 4, 8), max(h // 4, 8)
    small = cv2.resize(lab, (sw, sh), interpolation=cv2.INTER_AREA)
    base = FloorModel(
        cv2.resize(floor.l, (sw, sh), interpolation=cv2.INTER_AREA),
        cv2.resize(floor.ab, (sw, sh), interpolation=cv2.INTER_AREA),
        floor.sigma_ab,
        floor.sigma_l,
    )
    res = np.empty((sh, sw, 3), np.float32)
    res[:, :, 0] = np.log((small[:, :, 0] + 1.0) / (base.l + 1.0))
    res[:, :, 1:3] = small[:, :, 1:3] - base.ab
    sig = max(sigma_frac * sh, 1.0)
    corr = np.zeros((sh, sw, 3), np.float32)
    cur = base
    for _ in range(max(passes, 1)):
        wgt = seg._sure_floor(small, cur, margin).astype(np.float32)
        num = cv2.GaussianBlur(res * wgt[:, :, None], (0, 0), sig)
        den = cv2.GaussianBlur(wgt, (0, 0), sig)
        corr = np.where(den[:, :, None] > 0.05, num / np.maximum(den, 1e-6)[:, :, None], 0.0)
        corr = corr.astype(np.float32)
        cur = FloorModel(
            (base.l + 1.0) * np.exp(corr[:, :, 0]) - 1.0,
            base.ab + corr[:, :, 1:3],
            floor.sigma_ab,
            floor.sigma_l,
        )
    up = cv2.resize(corr, (w, h), interpolation=cv2.INTER_LINEAR)
    l_new = (floor.l + 1.0) * np.exp(up[:, :, 0]) - 1.0
    return FloorModel(
        l_new.astype(np.float32), floor.ab + up[:, :, 1:3], floor.sigma_ab, floor.sigma_l
    )


def _chroma2(lab: np.ndarray, floor: FloorModel) -> np.ndarray:
    """``(H, W)`` squared CIELAB distance in ``(a, b)`` between the image and the floor model."""
    dab = lab[:, :, 1:3] - floor.ab
    return dab[:, :, 0] * dab[:, :, 0] + dab[:, :, 1] * dab[:, :, 1]


def _sorted_quantile(a: np.ndarray, q: float) -> float:
    """The ``q`` quantile of the sorted 1-d array ``a`` (nearest rank; cheaper than
    ``np.quantile`` on the few thousand samples of the floor fit)."""
    return float(a[min(int(q * (len(a) - 1) + 0.5), len(a) - 1)])


def _lsq(basis: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least squares by the normal equations (tiny, well-conditioned systems)."""
    return np.linalg.solve(basis.T @ basis + 1e-9 * np.eye(basis.shape[1]), basis.T @ target)


def _basis(u: np.ndarray, v: np.ndarray, degree: int) -> np.ndarray:
    """``(n, (d+1)(d+2)/2)`` monomials ``u^i v^j`` with ``i + j <= degree``."""
    pu = [np.ones_like(u)]
    pv = [np.ones_like(v)]
    for _ in range(degree):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    cols = [pu[d - i] * pv[i] for d in range(degree + 1) for i in range(d + 1)]
    return np.stack(cols, axis=1)


class OpenCVSegmenter(Segmenter):
    """Floor-model segmentation (module docstring)."""

    CONFIG = OpenCVSegmenterConfig

    def __init__(self, config: OpenCVSegmenterConfig) -> None:
        super().__init__(config)
        self._tracker = InstanceTracker(
            max_missed=config.max_missed, max_jump_px=config.max_jump_px
        )
        self._background: FloorModel | None = None
        self._negative: list[Prompt] = []
        self.last_mask: np.ndarray | None = None
        self.last_floor: FloorModel | None = None
        self._work_lab: np.ndarray | None = None  # the last frame in CIELAB at work_scale

    def _open(self) -> None:
        c = self.config
        if c.background is not None:
            import cv2

            path = Path(c.background)
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise SegmenterError(f"background image {str(path)!r} is missing or unreadable")
            if c.work_scale < 1.0:
                img = cv2.resize(
                    img, None, fx=c.work_scale, fy=c.work_scale, interpolation=cv2.INTER_AREA
                )
            self._background = FloorModel.from_background(_lab(img, c.blur_px * c.work_scale))

    def reset(self) -> None:
        self._tracker.reset()
        self._negative = []

    # -- per frame ----------------------------------------------------------------------------
    def obstacle_mask(self, image: np.ndarray) -> np.ndarray:
        """``(H, W)`` uint8 mask (1 = obstacle) before morphology and components.

        The floor model and the classification run at ``work_scale`` of the image; the mask
        is brought back to full resolution (its edges are re-decided there by the edge
        refinement, so the coarse grid costs no accuracy).
        """
        import cv2

        c = self.config
        h, w = image.shape[:2]
        small = image
        if c.work_scale < 1.0:
            small = cv2.resize(
                image,
                (max(int(round(w * c.work_scale)), 8), max(int(round(h * c.work_scale)), 8)),
                interpolation=cv2.INTER_NEAREST,
            )  # no mixing of neighbours
        lab = _lab(small, c.blur_px * c.work_scale)
        floor = self._background
        if floor is not None and floor.l.shape != lab.shape[:2]:
            raise SegmenterError(
                f"background image is {floor.l.shape[1]}x{floor.l.shape[0]} "
                f"at work scale but the frame is {lab.shape[1]}x{lab.shape[0]}"
            )
        if floor is None:
            floor = FloorModel.fit(
                lab,
                c.floor_degree,
                max(1, int(c.sample_step_px * c.work_scale)),
                c.trim_fraction,
                c.light_keep,
                c.light_clip,
            )
        if c.local_refine and self._background is None:
            floor = _local_correction(
                lab, floor, self, c.local_passes, c.local_sigma, c.local_margin
            )
        mask = self._classify(lab, floor)
        self.last_floor = floor
        self._work_lab = lab
        mask = mask.astype(np.uint8)
        if mask.shape != (h, w):
            mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
        return mask

    def _thresholds(self, floor: FloorModel) -> tuple[float, float, float]:
        """``(chroma distance, dark ratio, bright ratio)`` beyond which a pixel is obstacle."""
        c = self.config
        thr = max(c.min_chroma, c.chroma_sigma * floor.sigma_ab)
        bright = c.bright_ratio
        if floor.sigma_l > 0:
            bright = min(bright, max(c.min_bright_ratio, math.exp(c.light_sigma * floor.sigma_l)))
        return thr, c.dark_ratio, bright

    def _classify(self, lab: np.ndarray, floor: FloorModel) -> np.ndarray:
        """Obstacle pixels (module docstring, step 3)."""
        thr, dark, bright = self._thresholds(floor)
        light = lab[:, :, 0]
        chroma2 = _chroma2(lab, floor)
        return (chroma2 > thr * thr) | (light < dark * floor.l) | (light > bright * floor.l)

    def _sure_floor(self, lab: np.ndarray, floor: FloorModel, margin: float) -> np.ndarray:
        """Pixels that are floor beyond doubt: chroma within ``margin`` of the obstacle
        threshold, lightness within ``margin`` of the nearer lightness threshold on *both*
        sides (log ratio), so that the mean over them is not biased by the asymmetric
        thresholds."""
        thr, dark, bright = self._thresholds(floor)
        t = margin * min(math.log(bright), -math.log(dark))
        lr = np.abs(np.log((lab[:, :, 0] + 1.0) / (floor.l + 1.0)))
        return (_chroma2(lab, floor) <= (margin * thr) ** 2) & (lr <= t)

    def _drop_artefacts(self, mask: np.ndarray, dets: list[Instance]) -> list[Instance]:
        """Drops the blobs that are not objects (module docstring, step 5): strips and slivers
        along the frame's edge (:func:`_border_artefact`) and blobs within ``min_contrast`` of
        the floor around them (:func:`_contrasts`)."""
        c = self.config
        size = (mask.shape[1], mask.shape[0])
        dets = [d for d in dets if not _border_artefact(d, size, c)]
        if c.min_contrast > 0 and dets and self._work_lab is not None:
            contrast = _contrasts(self._work_lab, mask, dets)
            dets = [d for d, k in zip(dets, contrast) if not k < c.min_contrast]
        return dets

    def _segment(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        import cv2

        c = self.config
        mask = self.obstacle_mask(image)
        if c.open_px > 1:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (c.open_px, c.open_px))
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
        if c.fill_holes:
            mask = _fill_holes(mask)
        if c.refine_edges:
            mask = _refine_edges(image, mask, c.edge_band_px)
            if c.fill_holes:
                mask = _fill_holes(mask)
        self.last_mask = mask
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
        dets: list[Instance] = []
        for j in range(1, n):
            x, y, w, h, a = (int(v) for v in stats[j])
            if a < c.min_area_px:
                continue
            crop = labels[y : y + h, x : x + w] == j
            parts = [crop]
            if c.split_neck_px > 0 and a >= 2 * c.min_area_px and _solidity(crop) < 0.92:
                parts = _split_necks(crop, c.split_neck_px, c.min_area_px, c.split_neck_frac)
            for part in parts:
                inst = Instance.from_full_mask(-1, part)
                if inst is not None:
                    x0, y0, x1, y1 = inst.bbox
                    dets.append(Instance(-1, inst.mask, (x0 + x, y0 + y, x1 + x, y1 + y)))
        dets = self._drop_artefacts(mask, dets)
        positive = [p for p in prompts if p.label == 1]
        self._negative += [p for p in prompts if p.label == 0]
        dets = [d for d in dets if not any(_hits(d, p, c.prompt_radius_px) for p in self._negative)]
        only = self._tracker.has_selection or bool(positive)
        out = self._tracker.update(dets, only_selected=False)
        if positive:
            chosen = set()
            for p in positive:
                best = _closest(out, p, c.prompt_radius_px)
                if best is None:
                    log.warning(
                        "prompt (%.0f, %.0f) is on no obstacle blob (nearest farther than %.0f px)",
                        p.u_px,
                        p.v_px,
                        c.prompt_radius_px,
                    )
                else:
                    chosen.add(best.id)
            self._tracker.select(chosen)
        if only:
            selected = self._tracker.selected_ids()
            out = [d for d in out if d.id in selected]
        return out


def _refine_edges(image: np.ndarray, mask: np.ndarray, band: int) -> np.ndarray:
    """Re-decides the pixels near blob edges by their colour mix (sub-pixel-honest edges).

    A threshold on "different from the floor" puts an anti-aliased or blurred edge where the
    pixel is only slightly object-coloured, i.e. outside the true edge. Here each pixel of the
    band ``dilate(mask) − erode(mask)`` is compared with the *local* object colour ``o`` (mean of
    the eroded blob within a small window) and the *local* floor colour ``f`` (mean of the
    floor outside the dilated blob, shadows included); its object fraction is
    ``α = (c − f)·(o − f) / |o − f|²`` and it is object when ``α >= 0.5`` — the edge lands where
    the image is half object, half floor, on either side of a one-sided threshold. Work is
    done per blob, in its bounding box.
    """
    import cv2

    k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * band + 1, 2 * band + 1))
    inner = cv2.erode(mask, k)
    outer = cv2.dilate(mask, k)
    n, _, stats, _ = cv2.connectedComponentsWithStats(outer, connectivity=8)
    out = mask.copy()
    h, w = mask.shape
    r = 2 * band + 1
    win = (2 * r + 1, 2 * r + 1)
    for j in range(1, n):
        x, y, bw, bh, _ = (int(v) for v in stats[j])
        x0, y0 = max(x - r - 1, 0), max(y - r - 1, 0)
        x1, y1 = min(x + bw + r + 1, w), min(y + bh + r + 1, h)
        inn, out_m = inner[y0:y1, x0:x1], outer[y0:y1, x0:x1]
        ring = out_m > inn
        if not ring.any():
            continue
        img = image[y0:y1, x0:x1].astype(np.float32)
        fin = inn.astype(np.float32)
        fout = (1 - out_m).astype(np.float32)
        o_w = cv2.boxFilter(fin, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
        f_w = cv2.boxFilter(fout, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
        o = cv2.boxFilter(
            img * fin[:, :, None], -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT
        )
        f = cv2.boxFilter(
            img * fout[:, :, None], -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT
        )
        ys, xs = np.nonzero(ring)
        ow, fw = o_w[ys, xs], f_w[ys, xs]
        oc = o[ys, xs] / np.maximum(ow, 1e-6)[:, None]
        fc = f[ys, xs] / np.maximum(fw, 1e-6)[:, None]
        d = oc - fc
        dd = (d * d).sum(axis=1)
        alpha = ((img[ys, xs] - fc) * d).sum(axis=1) / np.maximum(dd, 1e-6)
        sel = (ow > 0.5) & (fw > 0.5) & (dd > 25.0)  # object and floor must differ to decide
        out[ys[sel] + y0, xs[sel] + x0] = (alpha[sel] >= 0.5).astype(np.uint8)
    return out


def _solidity(blob: np.ndarray) -> float:
    """Area over convex-hull area of a blob (1 for a convex one; two touching objects: less)."""
    import cv2

    contours, _ = cv2.findContours(blob.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    pts = np.concatenate([c.reshape(-1, 2) for c in contours])
    hull = cv2.convexHull(pts)
    ha = cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True) + 1.0  # pixel-square hull
    return float(np.count_nonzero(blob)) / ha


def _split_necks(
    blob: np.ndarray, neck_px: float, min_area: int, neck_frac: float = 0.0
) -> list[np.ndarray]:
    """Splits a blob made of parts joined by narrow necks (objects close together).

    The blob's *cores* are its pixels farther than a depth ``t`` from its edge; two or more
    cores of at least ``min_area / 4`` pixels mean two or more objects touching through a neck
    (a seam of shadow, a reflection, two round objects side by side). ``t`` is first
    ``neck_frac`` of the blob's greatest depth (the half-width of its widest part) — a neck
    narrower than that fraction of the widest part — and, when that finds fewer than two
    cores, ``neck_px``. Every pixel of the blob goes to its nearest core, so no pixel is
    dropped (the neck is shared out, a conservative choice).
    """
    import cv2

    padded = np.pad(blob.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 3)
    tries = [neck_px]
    if neck_frac > 0 and neck_frac * float(dist.max()) > neck_px:
        tries.insert(0, neck_frac * float(dist.max()))
    for t in tries:
        core = (dist > t).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        big = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= max(min_area // 4, 4)]
        if len(big) >= 2:
            break
    else:
        return [blob]
    seeds = np.isin(lab, big)
    _, nearest = cv2.distanceTransformWithLabels(
        (~seeds).astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_CCOMP
    )
    # nearest: label of the nearest seed component (numbered by distanceTransformWithLabels);
    # map each back through one seed pixel.
    inside = padded > 0
    out = []
    for k in big:
        ys, xs = np.nonzero(lab == k)
        tag = nearest[ys[0], xs[0]]
        part = inside & (nearest == tag)
        out.append(part[1:-1, 1:-1])
    return out


def _border_artefact(inst: Instance, size: tuple[int, int], c: OpenCVSegmenterConfig) -> bool:
    """Whether a blob is a strip or a sliver along the frame's edge (not an object).

    *Strip*: it touches the image border over at least ``border_strip_ratio`` times its depth
    into the image (the most any of its pixels lies from the border) — a wall, a dark margin,
    the rim of a light panel. *Sliver*: it touches the border and lies wholly within
    ``border_sliver`` of the image's smaller side from it — a dark or bright corner of the
    photograph. An object cut by the frame is kept: its depth is a good part of its width
    along the edge.
    """
    ww, hh = size
    x, y, x1, y1 = inst.bbox
    if not (x == 0 or y == 0 or x1 == ww or y1 == hh):
        return False
    ys, xs = np.nonzero(inst.mask)
    gx, gy = xs + x, ys + y
    depth = int(np.minimum(np.minimum(gx, ww - 1 - gx), np.minimum(gy, hh - 1 - gy)).max()) + 1
    contact = int(
        np.count_nonzero(gx == 0)
        + np.count_nonzero(gx == ww - 1)
        + np.count_nonzero(gy == 0)
        + np.count_nonzero(gy == hh - 1)
    )
    if c.border_strip_ratio > 0 and contact >= c.border_strip_ratio * depth:
        return True
    return c.border_sliver > 0 and depth <= max(4, round(c.border_sliver * min(hh, ww)))


def _contrasts(lab: np.ndarray, mask: np.ndarray, dets: list[Instance]) -> np.ndarray:
    """Per blob, the CIELAB distance between its mean colour and the mean colour of the floor
    just around it (the pixels 2–4 px outside it that are in no blob); NaN where no such
    floor is seen. At the working resolution of ``lab``, vectorised over the blobs
    (``np.bincount``)."""
    import cv2

    hh, ww = mask.shape
    sh, sw = lab.shape[:2]
    rows = np.minimum(((np.arange(sh) + 0.5) * hh / sh).astype(int), hh - 1)
    cols = np.minimum(((np.arange(sw) + 0.5) * ww / sw).astype(int), ww - 1)
    lbl = np.zeros((sh, sw), np.uint16)
    for k, d in enumerate(dets):  # each blob sampled at the rows and columns of this scale
        x0, y0, x1, y1 = d.bbox
        r0, r1 = np.searchsorted(rows, [y0, y1])
        c0, c1 = np.searchsorted(cols, [x0, x1])
        if r0 < r1 and c0 < c1:
            sub = d.mask[rows[r0:r1] - y0][:, cols[c0:c1] - x0]
            lbl[r0:r1, c0:c1][sub] = k + 1
    blobs = mask[rows][:, cols] > 0
    r = max(1, int(round(2 * sh / hh)))  # 2 px of the full image at this scale
    near = cv2.dilate(lbl, np.ones((4 * r + 1, 4 * r + 1), np.uint8))
    touch = cv2.dilate(blobs.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    ring = (near > 0) & ~touch & ~blobs
    n = len(dets) + 1
    # only the blobs' and rings' pixels (a few per cent of the image): blob k is key k, its
    # ring key n + k, one bincount per channel over both
    lbl_f = lbl.ravel()
    ring_f = np.where(ring, near, 0).ravel()
    sel_in, sel_ring = np.flatnonzero(lbl_f), np.flatnonzero(ring_f)
    keys = np.concatenate([lbl_f[sel_in], n + ring_f[sel_ring]]).astype(np.intp)
    vals = lab.reshape(-1, 3)[np.concatenate([sel_in, sel_ring])].astype(np.float64)
    counts = np.bincount(keys, minlength=2 * n).astype(float)
    sums = np.stack([np.bincount(keys, weights=vals[:, ch], minlength=2 * n) for ch in range(3)], 1)
    inner_n, ring_n = counts[:n], counts[n:]
    out = sums[:n] / np.maximum(inner_n, 1)[:, None] - sums[n:] / np.maximum(ring_n, 1)[:, None]
    dist = np.linalg.norm(out, axis=1)
    dist[(ring_n < 4) | (inner_n < 1)] = np.nan
    return dist[1:]


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    import cv2

    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(mask)
    cv2.drawContours(out, contours, -1, 1, thickness=cv2.FILLED)
    return out


def _hits(d: Instance, p: Prompt, radius: float) -> bool:
    return _distance(d, p) <= radius


def _distance(d: Instance, p: Prompt) -> float:
    x0, y0, x1, y1 = d.bbox
    u, v = int(round(p.u_px)), int(round(p.v_px))
    if x0 <= u < x1 and y0 <= v < y1 and d.mask[v - y0, u - x0]:
        return 0.0
    if u < x0 - 100 or u > x1 + 100 or v < y0 - 100 or v > y1 + 100:
        return math.inf
    ys, xs = np.nonzero(d.mask)
    return float(np.min(np.hypot(xs + x0 - p.u_px, ys + y0 - p.v_px)))


def _closest(dets: list[Instance], p: Prompt, radius: float) -> Instance | None:
    best, bd = None, math.inf
    for d in dets:
        dist = _distance(d, p)
        if dist < bd:
            best, bd = d, dist
    return best if bd <= radius else None
