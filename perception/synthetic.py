"""Synthetic overhead photographs drawn with OpenCV: the hard cases of real floors, with truth.

Rendered sim scenes are clean; real overhead photographs are not. :class:`SyntheticScene`
draws, in pixel coordinates, what a ceiling camera sees in a lab or a living room:

* a **textured floor** — ``tiles`` (slightly varying tiles with darker grout lines), ``wood``
  (streaky planks) or ``speckle`` (terrazzo-like noise);
* **uneven lighting** — a smooth gain field (a bright window side, a lamp hot spot, vignetting)
  varying over 0.6–1.25;
* **shadows** — each object casts a soft, offset shadow, and a large soft shadow (a person or
  a shelf out of view) darkens part of the floor;
* **objects close together** — some pairs only a few pixels apart;
* sensor noise.

Objects are convex polygons with a top-face shading gradient. The ground truth is the pixel
polygons (:attr:`SyntheticScene.polygons_px`) and their masks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SyntheticScene", "OBJECT_COLOURS_BGR"]

OBJECT_COLOURS_BGR = (
    (40, 40, 200),  # red box
    (190, 90, 30),  # blue bin
    (60, 160, 60),  # green crate
    (30, 200, 230),  # yellow
    (60, 100, 150),  # cardboard brown
    (45, 45, 45),  # dark grey case
    (150, 60, 150),  # purple
)


@dataclass(eq=False)
class SyntheticScene:
    """A drawable scene (see the module docstring).

    Attributes:
        size: ``(width, height)`` pixels.
        polygons_px: ``(k, 2)`` float64 pixel ``(u, v)`` vertices of each object.
        colours_bgr: BGR colour of each object.
        floor: ``(H, W, 3)`` float32 floor albedo in [0, 1].
        shadow_offset_px: ``(du, dv)`` of the objects' cast shadows.
        seed: Noise seed.
    """

    size: tuple[int, int]
    polygons_px: list[np.ndarray]
    colours_bgr: list[tuple[int, int, int]]
    floor: np.ndarray
    shadow_offset_px: tuple[float, float]
    big_shadow: tuple[float, float, float, float]  # centre u, v, radii
    lamp: tuple[float, float]
    seed: int = 0

    @classmethod
    def random(
        cls,
        size: tuple[int, int],
        n_objects: int,
        *,
        seed: int = 0,
        floor: str | None = None,
        close_pairs: int = 1,
        min_delta_e: float = 25.0,
    ) -> "SyntheticScene":
        """A random scene: ``n_objects`` non-overlapping convex polygons (radius 18–55 px),
        ``close_pairs`` of them placed 4–8 px from a neighbour."""
        rng = np.random.default_rng(seed)
        w, h = size
        kind = floor or str(rng.choice(["tiles", "wood", "speckle"]))
        polys: list[np.ndarray] = []
        centres: list[tuple[float, float, float]] = []
        tries = 0
        while len(polys) < n_objects and tries < 5000:
            tries += 1
            r = float(rng.uniform(18, 55) * min(w, h) / 480)
            k = int(rng.integers(3, 7))
            ang = (
                rng.uniform(0, 2 * math.pi)
                + 2 * math.pi * (np.arange(k) + rng.uniform(-0.2, 0.2, k)) / k
            )
            shape = r * np.c_[np.cos(ang), np.sin(ang)]
            if centres and len(polys) <= close_pairs * 2 and len(polys) % 2 == 1:
                # next to the previous object, a few pixels apart along a random direction
                prev = polys[-1]
                d = rng.uniform(0, 2 * math.pi)
                dirv = np.array([math.cos(d), math.sin(d)])
                gap = rng.uniform(4, 8)
                c = prev.mean(axis=0) + dirv * (
                    np.max(prev @ dirv - prev.mean(axis=0) @ dirv) + np.max(-(shape @ dirv)) + gap
                )
                cand = shape + c
                ok = _separated(cand, polys, gap * 0.8)
            else:
                c = rng.uniform([r + 8, r + 8], [w - r - 8, h - r - 8])
                cand = shape + c
                ok = all(math.hypot(c[0] - cx, c[1] - cy) > r + cr + 14 for cx, cy, cr in centres)
            inside = (
                (cand[:, 0] > 4).all()
                and (cand[:, 0] < w - 5).all()
                and (cand[:, 1] > 4).all()
                and (cand[:, 1] < h - 5).all()
            )
            if ok and inside:
                polys.append(cand)
                centres.append((float(c[0]), float(c[1]), r))
        floor_img = _floor(kind, w, h, rng)
        # Objects must differ from the floor: drop palette colours too close to its mean
        # (cardboard on a wood floor is a job for background subtraction, not a floor model).
        mean = floor_img.reshape(-1, 3).mean(axis=0) * 255.0
        palette = [
            col
            for col in OBJECT_COLOURS_BGR
            if _delta_e(np.array(col, np.float32), mean) >= min_delta_e
        ]
        cols = [palette[int(i)] for i in rng.permutation(len(palette))]
        cols = [cols[i % len(cols)] for i in range(len(polys))]
        return cls(
            size=(w, h),
            polygons_px=polys,
            colours_bgr=cols,
            floor=floor_img,
            shadow_offset_px=(float(rng.uniform(3, 8)), float(rng.uniform(2, 7))),
            big_shadow=(
                float(rng.uniform(0, w)),
                float(rng.uniform(0, h)),
                float(rng.uniform(0.2, 0.4) * w),
                float(rng.uniform(0.2, 0.4) * h),
            ),
            lamp=(float(rng.uniform(0.2, 0.8) * w), float(rng.uniform(0.2, 0.8) * h)),
            seed=seed,
        )

    def masks(self) -> list[np.ndarray]:
        """``(H, W)`` bool ground-truth mask of each object."""
        import cv2

        w, h = self.size
        out = []
        for p in self.polygons_px:
            m = np.zeros((h, w), np.uint8)
            cv2.fillPoly(m, [np.round(p * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
            out.append(m.astype(bool))
        return out

    def draw(self, light_phase: float = 0.0) -> np.ndarray:
        """The photograph: ``(H, W, 3)`` uint8 BGR.

        Args:
            light_phase: Moves the lamp and changes the overall exposure a little (lighting
                changes between frames).
        """
        import cv2

        w, h = self.size
        rng = np.random.default_rng(self.seed * 7919 + int(light_phase * 1000))
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        lu = self.lamp[0] + 40 * math.sin(light_phase)
        lv = self.lamp[1] + 30 * math.cos(light_phase)
        window = 0.25 * (xx / w)  # brighter towards one side
        lamp = 0.35 * np.exp(-((xx - lu) ** 2 + (yy - lv) ** 2) / (2 * (0.3 * w) ** 2))
        vign = -0.25 * (((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2) * 2
        gain = (0.75 + window + lamp + vign) * (1.0 + 0.08 * math.sin(2 * light_phase))
        # shadows: a large soft one and each object's offset one
        shadow = np.ones((h, w), np.float32)
        bu, bv, bru, brv = self.big_shadow
        big = np.zeros((h, w), np.float32)
        cv2.ellipse(big, (int(bu), int(bv)), (int(bru), int(brv)), 0, 0, 360, 1.0, -1)
        shadow *= 1.0 - 0.35 * cv2.GaussianBlur(big, (0, 0), 25)
        cast = np.zeros((h, w), np.float32)
        du, dv = self.shadow_offset_px
        for p in self.polygons_px:
            cv2.fillPoly(
                cast, [np.round((p + (du, dv)) * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4
            )
        shadow *= 1.0 - 0.4 * cv2.GaussianBlur(cast, (0, 0), 2.5)
        img = self.floor * (gain * shadow)[:, :, None]
        gain = gain * (1.0 - 0.35 * big)  # objects under the big occluder are shadowed too
        # objects (drawn anti-aliased at 4x, top face with a gentle gradient)
        for p, col in zip(self.polygons_px, self.colours_bgr):
            m = np.zeros((h, w), np.float32)
            cv2.fillPoly(m, [np.round(p * 16).astype(np.int32)], 1.0, cv2.LINE_AA, shift=4)
            c = p.mean(axis=0)
            grad = 1.0 + 0.12 * ((xx - c[0]) + (yy - c[1])) / (np.ptp(p) + 1)
            obj = (np.array(col, np.float32) / 255.0)[None, None, :] * (gain * grad)[:, :, None]
            img = img * (1 - m[:, :, None]) + obj * m[:, :, None]
        img = img + rng.normal(0, 0.012, img.shape).astype(np.float32)
        return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def _delta_e(bgr1: np.ndarray, bgr2: np.ndarray) -> float:
    import cv2

    lab = cv2.cvtColor(np.array([[bgr1, bgr2]], np.float32) / 255.0, cv2.COLOR_BGR2Lab)[0]
    return float(np.linalg.norm(lab[0] - lab[1]))


def _separated(cand: np.ndarray, polys: list[np.ndarray], gap: float) -> bool:
    from polyhop.perception.geometry import point_polygon_distance

    for p in polys:
        if (
            point_polygon_distance(cand, p).min() < gap
            or point_polygon_distance(p, cand).min() < gap
        ):
            return False
    return True


def _floor(kind: str, w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    import cv2

    base = np.array(
        rng.choice([[0.62, 0.64, 0.66], [0.55, 0.62, 0.70], [0.66, 0.66, 0.62]]), np.float32
    )
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == "tiles":
        t = int(rng.integers(50, 90))
        tile = rng.uniform(0.93, 1.07, ((h // t) + 2, (w // t) + 2)).astype(np.float32)
        f = tile[(yy // t).astype(int), (xx // t).astype(int)]
        grout = ((xx % t) < 2) | ((yy % t) < 2)
        f = np.where(grout, 0.72, f)
        img = base[None, None, :] * f[:, :, None]
    elif kind == "wood":
        plank = int(rng.integers(35, 60))
        idx = (yy // plank).astype(int)
        shade = rng.uniform(0.9, 1.1, idx.max() + 2).astype(np.float32)[idx]
        streak = 1.0 + 0.05 * np.sin(xx / rng.uniform(6, 14) + 3 * np.sin(yy / 23.0) + idx * 1.7)
        wood = np.array([0.35, 0.52, 0.70], np.float32)
        img = wood[None, None, :] * (shade * streak)[:, :, None]
    else:
        noise = rng.normal(0, 1, (h, w)).astype(np.float32)
        # (cv2's stub types the result as any int or float array: it is float32, as given)
        noise = np.asarray(cv2.GaussianBlur(noise, (0, 0), 1.5), dtype=np.float32)
        noise /= noise.std() + 1e-6
        img = base[None, None, :] * (1.0 + 0.06 * noise)[:, :, None]
    return np.clip(img, 0, 1).astype(np.float32)
