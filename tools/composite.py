"""Composite training scenes: shapes of many kinds laid on real-texture floors, with labels.

The renders (:mod:`polyhop.tools.train`) show convex prisms on light grey or beige floors. Real
overhead views also have dark floors, textured ones (brick, grass, gravel, wood, cloth), objects
that are round, elongated or not convex at all (coins, sweets, pencils, propellers), objects of
nearly the floor's grey, and a frame's dark border. A composite is drawn directly at the
network's input resolution (``320 × 240``):

* **floor**: a real texture (``textures/``: CC0 photographs of brick, grass and gravel, see
  ``textures/README.md``) cropped, scaled, turned and tinted, its contrast anywhere from faint
  to full; or a flat colour; plus a smooth light ramp. Light or dark;
* **objects** (2–12, drawn in turn, a later one may cover part of an earlier one): ellipses,
  rounded rectangles, convex polygons, thin bars, and star or propeller shapes
  ``r(θ) = r0 (1 + a cos(kθ + φ))``; each a flat colour (sometimes close to the floor's
  lightness, sometimes its grey), shaded by a gradient, sometimes with a texture of its own, a
  dark rim or a highlight; a soft cast shadow on the floor (the floor's label);
* **border**: sometimes a dark or light band along some image edges (floor, not an object).

Edges are anti-aliased (each shape is drawn at 4× and area-averaged). Labels: ``int16``
object index per pixel, -1 floor, the visible part of each object.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["composite_scene", "composite_scenes", "load_textures", "TEXTURES"]

TEXTURES = Path(__file__).with_name("textures")
W, H = 320, 240
SS = 4  # supersampling of the shape masks


def load_textures(folder: Path = TEXTURES) -> list[np.ndarray]:
    """The greyscale textures, ``float32 (h, w)`` in [0, 1], zero mean-free (as photographed)."""
    import cv2

    out = []
    for p in sorted(folder.glob("*.png")):
        im = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if im is None:
            raise FileNotFoundError(f"{p}: cannot read the texture")
        out.append(im.astype(np.float32) / 255.0)
    if not out:
        raise FileNotFoundError(f"{folder}: no *.png textures")
    return out


def _texture_patch(rng, textures, h: int, w: int) -> np.ndarray:
    """A random crop of a random texture, scaled and turned, normalised to mean 0, sd 1."""
    import cv2

    t = textures[int(rng.integers(len(textures)))]
    scale = float(rng.uniform(0.35, 1.6))
    rot = cv2.getRotationMatrix2D((t.shape[1] / 2, t.shape[0] / 2), rng.uniform(0, 360), scale)
    rot[:, 2] += (np.array([w, h]) - np.array(t.shape[::-1])) / 2 + rng.uniform(-60, 60, 2)
    p = cv2.warpAffine(t, rot, (w, h), borderMode=cv2.BORDER_REFLECT)
    return (p - p.mean()) / max(float(p.std()), 1e-3)


def _colour(rng, *, lightness: float | None = None) -> np.ndarray:
    """A random RGB colour in [0, 1]; ``lightness`` fixes its mean roughly."""
    if rng.random() < 0.35:  # grey
        c = np.full(3, rng.uniform(0.05, 0.95))
    else:
        c = rng.uniform(0, 1, 3) ** rng.uniform(0.5, 2.0)
    if lightness is not None:
        c = np.clip(c - c.mean() + lightness, 0, 1)
    return c.astype(np.float32)


def _shape(rng, cx: float, cy: float, r: float) -> np.ndarray:
    """Polygon vertices (pixels of the supersampled image) of a random shape around (cx, cy)."""
    import cv2

    kind = rng.choice(["ellipse", "rrect", "convex", "bar", "star"], p=[0.3, 0.15, 0.25, 0.1, 0.2])
    th = rng.uniform(0, np.pi)
    if kind == "ellipse":
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        ax = np.c_[np.cos(a), rng.uniform(0.55, 1.0) * np.sin(a)] * r
    elif kind == "rrect":
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        e = 2.0 / rng.uniform(0.15, 0.6)  # superellipse exponent: rounded corners
        c, s = np.cos(a), np.sin(a)
        ax = (
            np.c_[
                np.sign(c) * np.abs(c) ** (2 / e),
                rng.uniform(0.4, 1.0) * np.sign(s) * np.abs(s) ** (2 / e),
            ]
            * r
        )
    elif kind == "convex":
        a = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 9))))
        ax = np.c_[np.cos(a), np.sin(a)] * r * rng.uniform(0.6, 1.0, (len(a), 1))
        ax = cv2.convexHull(ax.astype(np.float32))[:, 0]
    elif kind == "bar":  # a pencil, a ruler
        L, t = r, r * rng.uniform(0.06, 0.2)
        ax = np.array([[-L, -t], [L, -t], [L, t], [-L, t]])
    else:
        a = np.linspace(0, 2 * np.pi, 96, endpoint=False)
        k = int(rng.integers(2, 7))
        rr = 1 + rng.uniform(0.2, 0.55) * np.cos(k * a + rng.uniform(0, 6.3))
        ax = np.c_[np.cos(a), np.sin(a)] * (r * rr / rr.max())[:, None]
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return ((ax @ rot.T) + [cx, cy]) * SS


def _mask(poly: np.ndarray) -> np.ndarray:
    """Anti-aliased coverage ``float32 (H, W)`` of a supersampled polygon."""
    import cv2

    big = np.zeros((H * SS, W * SS), np.uint8)
    cv2.fillPoly(big, [np.round(poly).astype(np.int32)], 255)
    return cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def composite_scene(rng: np.random.Generator, textures: list[np.ndarray]):
    """One composite (module docstring): ``image (240, 320, 3) uint8`` RGB and ``labels
    (240, 320) int16``."""
    import cv2

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    floor_l = float(rng.choice([rng.uniform(0.05, 0.35), rng.uniform(0.35, 0.95)], p=[0.35, 0.65]))
    fc = _colour(rng, lightness=floor_l)
    fc = fc.mean() + (fc - fc.mean()) * np.float32(rng.uniform(0.0, 0.6))  # floors are muted
    img = np.broadcast_to(fc, (H, W, 3)).copy()
    if rng.random() < 0.75:
        amp = float(rng.uniform(0.02, 0.25)) * max(floor_l, 0.15)
        img += (amp * _texture_patch(rng, textures, H, W))[:, :, None] * rng.uniform(0.8, 1.2, 3)
    a = rng.uniform(0, 2 * np.pi)
    ramp = 1 + rng.uniform(0, 0.4) * (np.cos(a) * (xx - W / 2) + np.sin(a) * (yy - H / 2)) / W
    labels = np.full((H, W), -1, np.int16)
    n = int(rng.integers(2, 13))
    r_hi = float(rng.uniform(14, 60))
    centres: list[tuple[float, float, float]] = []
    k = 0
    for _ in range(n * 4):
        if k >= n:
            break
        r = float(rng.uniform(0.3, 1.0)) * r_hi
        cx, cy = (
            float(rng.uniform(-0.2 * r, W + 0.2 * r)),
            float(rng.uniform(-0.2 * r, H + 0.2 * r)),
        )
        gap = float(rng.uniform(-0.15, 0.3))  # negative: may overlap a little
        if any(np.hypot(cx - x, cy - y) < (r + q) * (1 + gap) for x, y, q in centres):
            continue
        poly = _shape(rng, cx, cy, r)
        cov = _mask(poly)
        if (cov > 0.5).sum() < 12:
            continue
        # cast shadow: the shape offset away from a light, blurred, darkening the floor
        if rng.random() < 0.6:
            off = rng.uniform(0, 0.35 * r, 2) * rng.choice([-1, 1], 2)
            sh = _mask(poly + off * SS)
            sh = cv2.GaussianBlur(sh, (0, 0), float(rng.uniform(1.0, 0.25 * r + 1.5)))
            # on what lies below (the floor and earlier objects), never on the object itself:
            # it is drawn over its own shadow just below
            img = img * (1 - float(rng.uniform(0.15, 0.55)) * sh)[:, :, None]
        # appearance
        if rng.random() < 0.25:  # close to the floor's lightness (a grey coin on grey cloth)
            col = _colour(
                rng,
                lightness=float(
                    np.clip(floor_l + rng.choice([-1, 1]) * rng.uniform(0.08, 0.2), 0, 1)
                ),
            )
        else:
            col = _colour(rng)
        g = rng.uniform(0, 2 * np.pi)
        shade = 1 + rng.uniform(0, 0.35) * (np.cos(g) * (xx - cx) + np.sin(g) * (yy - cy)) / max(
            r, 1
        )
        obj = col[None, None, :] * shade[:, :, None]
        if rng.random() < 0.35:
            obj = obj + (rng.uniform(0.03, 0.15) * _texture_patch(rng, textures, H, W))[:, :, None]
        if rng.random() < 0.3:  # a dark or light rim
            ring = cov - cv2.erode(
                cov, np.ones((3, 3), np.uint8), iterations=int(rng.integers(1, 3))
            )
            obj = obj * (1 - rng.uniform(-0.3, 0.5) * np.clip(ring, 0, 1))[:, :, None]
        if rng.random() < 0.3:  # a specular highlight
            hx, hy = cx + rng.uniform(-0.5, 0.5) * r, cy + rng.uniform(-0.5, 0.5) * r
            hs = float(rng.uniform(0.1, 0.3)) * r
            hl = np.exp(-((xx - hx) ** 2 + (yy - hy) ** 2) / (2 * hs * hs))
            obj = obj + (rng.uniform(0.2, 0.6) * hl)[:, :, None]
        img = img * (1 - cov[:, :, None]) + obj * cov[:, :, None]
        labels[cov >= 0.5] = k
        centres.append((cx, cy, r))
        k += 1
    img = img * ramp[:, :, None]
    if rng.random() < 0.2:  # a frame's band along some edges: floor, not an object
        band = np.zeros((H, W), np.float32)
        for side in range(4):
            if rng.random() < 0.6:
                d = int(rng.integers(2, 14))
                if side == 0:
                    band[:d] = 1
                elif side == 1:
                    band[-d:] = 1
                elif side == 2:
                    band[:, :d] = 1
                else:
                    band[:, -d:] = 1
        bc = _colour(rng, lightness=float(rng.uniform(0.02, 0.3)))
        img = img * (1 - band[:, :, None]) + bc * band[:, :, None]
        labels[band > 0] = -1
    out = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    # keep the objects whose visible part is still a usable sample
    for j in range(k):
        if (labels == j).sum() < 12:
            labels[labels == j] = -1
    return out, labels


def composite_scenes(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` composites: ``images (n, 240, 320, 3) uint8`` RGB, ``labels (n, 240, 320) int16``."""
    rng = np.random.default_rng(seed)
    tex = load_textures()
    pairs = [composite_scene(rng, tex) for _ in range(n)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
