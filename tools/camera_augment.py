"""What a real camera does to an image that the renderer does not, as training augmentations.

The promptable model learns from renders (:mod:`polyhop.tools.train`) and from composites on
real textures (:mod:`polyhop.tools.composite`); both are clean, evenly exposed, sharp and
noise-free. A real overhead camera adds the effects below. They are applied in this order, a
simplified pipeline on display-encoded values (not linear light: an exposure of ±1 "stop" here
is a factor 2 on the encoded value, about 2.2 stops of light, and noise comes after the tone
curve rather than before it) — good enough for augmentation, not a sensor simulation:

* **lighting** across the view: a smooth ramp (a window, one lamp) and **vignetting** (a radial
  fall-off towards the corners, centred anywhere near the middle);
* **lens distortion**: radial barrel or pincushion (``k1``, ``k2``, :func:`distort`) —
  geometric, so the mask and the label image follow the image;
* **exposure** (over- and under-exposure, highlights clipped), **white balance** (per-channel
  gains), a **tone curve** (gamma) and **contrast**;
* **blur**: defocus (Gaussian) or motion (a line kernel at a random angle);
* **sensor noise**: shot noise (its variance proportional to the signal) plus read noise, in
  colour;
* **JPEG** compression at a random quality (block artefacts, chroma subsampling), and
  sometimes a **greyscale** camera.

Every effect is drawn independently with its probability in :class:`CameraAugment`; each
takes and returns ``float32 (H, W, 3)`` RGB in ``[0, 1]``. Why not a library: torchvision's
transforms need torchvision (it does not import beside the pinned CPU torch) and albumentations
pulls in a second OpenCV and scikit-image; the effects here are a few lines of NumPy and cv2
each, written as the physics they model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CameraAugment", "distort"]


@dataclass(frozen=True, kw_only=True)
class CameraAugment:
    """Probabilities and ranges of the camera effects (module docstring). Ranges are
    ``(low, high)`` of a uniform draw."""

    p_ramp: float = 0.5
    ramp: tuple[float, float] = (0.0, 0.5)  # peak-to-peak light change across the crop
    p_vignette: float = 0.4
    vignette: tuple[float, float] = (0.1, 0.6)  # light lost at the crop's corners
    p_exposure: float = 0.8
    exposure_ev: tuple[float, float] = (-1.3, 1.0)  # stops
    p_white_balance: float = 0.7
    white_balance: tuple[float, float] = (0.75, 1.3)  # per-channel gain
    p_gamma: float = 0.5
    gamma: tuple[float, float] = (0.7, 1.5)
    p_contrast: float = 0.5
    contrast: tuple[float, float] = (0.6, 1.3)
    p_blur: float = 0.4
    blur_sigma_px: tuple[float, float] = (0.4, 1.4)
    p_motion: float = 0.1
    motion_px: tuple[int, int] = (3, 7)  # kernel length, odd values in this range
    p_noise: float = 0.7
    shot: tuple[float, float] = (0.0, 0.02)  # shot-noise sd at full signal (var = shot² I)
    read: tuple[float, float] = (0.0, 0.02)  # signal-independent sd (var = read²)
    p_jpeg: float = 0.5
    jpeg_quality: tuple[int, int] = (25, 95)
    p_grey: float = 0.15

    def __call__(self, rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
        """``img (H, W, 3) float32`` RGB in [0, 1] with the drawn effects, the same shape."""
        import cv2

        h, w = img.shape[:2]
        x: np.ndarray = img.astype(np.float32, copy=True)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        if rng.random() < self.p_ramp:
            a = rng.uniform(0, 2 * np.pi)
            d = (np.cos(a) * (xx - w / 2) + np.sin(a) * (yy - h / 2)) / max(h, w)
            x *= (1.0 + rng.uniform(*self.ramp) * d)[:, :, None]
        if rng.random() < self.p_vignette:
            cx, cy = w * rng.uniform(0.3, 0.7), h * rng.uniform(0.3, 0.7)
            r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (0.25 * (h * h + w * w))
            x *= (1.0 - rng.uniform(*self.vignette) * np.clip(r2, 0, 1.5))[:, :, None]
        if rng.random() < self.p_exposure:
            x *= np.float32(2.0 ** rng.uniform(*self.exposure_ev))
        if rng.random() < self.p_white_balance:
            g = rng.uniform(*self.white_balance, 3).astype(np.float32)
            x *= g / g.mean()
        x = np.clip(x, 0, 1)  # the sensor saturates
        if rng.random() < self.p_gamma:
            x = x ** np.float32(rng.uniform(*self.gamma))
        if rng.random() < self.p_contrast:
            m = x.mean()
            x = (x - m) * np.float32(rng.uniform(*self.contrast)) + m
        if rng.random() < self.p_blur:
            x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*self.blur_sigma_px)))
        if rng.random() < self.p_motion:
            # an odd length: the kernel's centre is its anchor (an even one shifts the image
            # half a pixel against its labels)
            n = 2 * int(rng.integers(self.motion_px[0] // 2, (self.motion_px[1] - 1) // 2 + 1)) + 1
            k: np.ndarray = np.zeros((n, n), np.float32)
            k[n // 2, :] = 1.0 / n
            rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), rng.uniform(0, 180), 1.0)
            k = cv2.warpAffine(k, rot, (n, n))
            k = (k / max(float(k.sum()), 1e-6)).astype(np.float32)
            x = cv2.filter2D(x, -1, k)
        if rng.random() < self.p_noise:
            # independent shot and read noise: their variances add
            shot, read = rng.uniform(*self.shot), rng.uniform(*self.read)
            sd = np.sqrt(shot * shot * np.clip(x, 0, 1) + read * read)
            x = x + sd * rng.standard_normal(x.shape).astype(np.float32)
        x = np.clip(x, 0, 1)
        if rng.random() < self.p_jpeg:
            q = int(rng.integers(self.jpeg_quality[0], self.jpeg_quality[1] + 1))
            bgr = (x[:, :, ::-1] * 255 + 0.5).astype(np.uint8)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q])
            dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
            if dec is not None:
                x = dec[:, :, ::-1].astype(np.float32) / 255.0
        if rng.random() < self.p_grey:
            x = np.repeat(x @ np.array([0.299, 0.587, 0.114], np.float32), 3).reshape(x.shape)
        return np.ascontiguousarray(x, np.float32)


def distort(
    rng: np.random.Generator,
    img: np.ndarray,
    labels: np.ndarray,
    *,
    k1: tuple[float, float] = (-0.25, 0.2),
    k2: tuple[float, float] = (-0.05, 0.05),
) -> tuple[np.ndarray, np.ndarray]:
    """Radial lens distortion of an image and its label image, the same map for both.

    The output pixel at normalised radius ``r`` (1 at the crop's half-diagonal, from its
    centre) shows the input at ``r (1 + k1 r² + k2 r⁴)`` — the inverse of the Brown model's
    forward map, so ``k1 > 0`` is barrel (the middle shrinks, straight lines bow outwards) and
    ``k1 < 0`` pincushion (the middle is magnified).

    Args:
        rng: Random generator (draws ``k1``, ``k2``).
        img: ``(H, W, C)`` float32 image; bilinear.
        labels: ``(H, W)`` integer labels; nearest (a label is never blended).

    Returns:
        The distorted image and labels, the input shapes; pixels read from outside the input
        repeat its edge.
    """
    import cv2

    h, w = labels.shape
    a, b = float(rng.uniform(*k1)), float(rng.uniform(*k2))
    cx, cy, rn = (w - 1) / 2, (h - 1) / 2, 0.5 * float(np.hypot(w, h))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = (xx - cx) / rn, (yy - cy) / rn
    r2 = dx * dx + dy * dy
    s = 1.0 + a * r2 + b * r2 * r2
    mx, my = (cx + dx * s * rn).astype(np.float32), (cy + dy * s * rn).astype(np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lab = cv2.remap(
        labels.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(img.shape), lab.astype(labels.dtype)
