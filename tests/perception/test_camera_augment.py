"""The camera effects used in training (polyhop.tools.camera_augment) and the composite scenes
on real-texture floors (polyhop.tools.composite): each effect does what its docstring says."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.tools.camera_augment import CameraAugment, distort
from polyhop.tools.composite import TEXTURES, composite_scene, composite_scenes, load_textures

NONE = CameraAugment(
    p_ramp=0, p_vignette=0, p_exposure=0, p_white_balance=0, p_gamma=0, p_contrast=0,
    p_blur=0, p_motion=0, p_noise=0, p_jpeg=0, p_grey=0,
)  # fmt: skip


def _only(**kw) -> CameraAugment:
    return dataclasses.replace(NONE, **kw)


def _scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0.1, 0.8, (64, 80, 3)).astype(np.float32)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_every_draw_keeps_shape_type_and_range(seed) -> None:
    rng = np.random.default_rng(seed)
    x = _scene(seed)
    y = CameraAugment()(rng, x)
    assert y.shape == x.shape and y.dtype == np.float32
    assert np.isfinite(y).all() and y.min() >= 0 and y.max() <= 1


def test_no_effect_is_the_identity_and_each_effect_changes_the_image() -> None:
    x = _scene()
    assert np.array_equal(NONE(np.random.default_rng(0), x), x)
    for name in (
        "p_ramp", "p_vignette", "p_exposure", "p_white_balance", "p_gamma", "p_contrast",
        "p_blur", "p_motion", "p_noise", "p_jpeg", "p_grey",
    ):  # fmt: skip
        y = _only(**{name: 1.0})(np.random.default_rng(1), x)
        assert np.abs(y - x).mean() > 1e-3, name


def test_exposure_is_in_stops_and_the_sensor_clips() -> None:
    x = np.full((8, 8, 3), 0.2, np.float32)
    y = _only(p_exposure=1, exposure_ev=(1.0, 1.0))(np.random.default_rng(0), x)
    assert np.allclose(y, 0.4, atol=1e-6)
    y = _only(p_exposure=1, exposure_ev=(3.0, 3.0))(np.random.default_rng(0), x)
    assert np.allclose(y, 1.0)  # 1.6 clipped


def test_white_balance_keeps_grey_level_changes_the_hue() -> None:
    x = np.full((8, 8, 3), 0.5, np.float32)
    y = _only(p_white_balance=1)(np.random.default_rng(3), x)
    assert abs(float(y.mean()) - 0.5) < 1e-5 and np.ptp(y[0, 0]) > 0.01


def test_vignetting_darkens_the_corners_not_the_centre() -> None:
    x = np.full((101, 101, 3), 0.6, np.float32)
    for seed in range(5):
        y = _only(p_vignette=1, vignette=(0.5, 0.5))(np.random.default_rng(seed), x)[..., 0]
        iy, ix = np.unravel_index(np.argmax(y), y.shape)
        assert 30 <= iy <= 70 and 30 <= ix <= 70  # its centre: near the middle
        assert abs(float(y.max()) - 0.6) < 1e-3
        corners = y[[0, 0, -1, -1], [0, -1, 0, -1]]
        assert corners.min() < 0.6 - 0.2 and (corners < y[50, 50]).all()


def test_noise_has_the_configured_spread() -> None:
    x = np.full((200, 200, 3), 0.5, np.float32)
    y = _only(p_noise=1, shot=(0.0, 0.0), read=(0.05, 0.05))(np.random.default_rng(0), x)
    assert abs(float((y - x).std()) - 0.05) < 0.003


def test_greyscale_has_equal_channels() -> None:
    y = _only(p_grey=1)(np.random.default_rng(0), _scene())
    assert np.allclose(y[..., 0], y[..., 1]) and np.allclose(y[..., 1], y[..., 2])


def test_jpeg_is_close_but_lossy() -> None:
    x = _scene()
    y = _only(p_jpeg=1, jpeg_quality=(30, 30))(np.random.default_rng(0), x)
    assert 1e-3 < np.abs(y - x).mean() < 0.2


def _disk(n: int = 121, r: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:n, 0:n]
    lab = np.where((xx - 60) ** 2 + (yy - 60) ** 2 <= r * r, 3, -1).astype(np.int16)
    img = np.where(lab[..., None] >= 0, 0.9, 0.1).astype(np.float32) * np.ones(3, np.float32)
    return img, lab


def test_lens_distortion_moves_image_and_labels_together() -> None:
    img, lab = _disk()
    same_img, same_lab = distort(np.random.default_rng(0), img, lab, k1=(0, 0), k2=(0, 0))
    assert np.array_equal(same_lab, lab)
    assert np.abs(same_img - img).max() < 0.05  # cv2.remap's 1/32-pixel fixed point
    area = (lab >= 0).sum()
    for k1, grows in ((-0.3, True), (0.3, False)):  # pincushion (k1 < 0) magnifies the middle
        out, lb = distort(np.random.default_rng(0), img, lab, k1=(k1, k1), k2=(0, 0))
        assert set(np.unique(lb)) <= {-1, 3}  # nearest: never a blended label
        assert ((lb >= 0).sum() > area) == grows
        # the image is bright exactly where the label is the object (to the edge's pixel)
        assert ((out[..., 0] > 0.5) != (lb >= 0)).mean() < 0.01


def test_textures_ship_and_load() -> None:
    tex = load_textures()
    assert len(tex) == len(list(TEXTURES.glob("*.png"))) >= 3
    assert all(t.dtype == np.float32 and t.ndim == 2 and t.std() > 0.02 for t in tex)
    assert (TEXTURES / "README.md").is_file()


def test_a_missing_texture_folder_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no \\*.png textures"):
        load_textures(tmp_path)


def test_composites_are_deterministic_and_labelled() -> None:
    a_img, a_lab = composite_scenes(6, seed=4)
    b_img, b_lab = composite_scenes(6, seed=4)
    assert np.array_equal(a_img, b_img) and np.array_equal(a_lab, b_lab)
    assert a_img.shape == (6, 240, 320, 3) and a_img.dtype == np.uint8
    assert a_lab.shape == (6, 240, 320) and a_lab.dtype == np.int16
    objects = 0
    for lab in a_lab:
        ids, counts = np.unique(lab[lab >= 0], return_counts=True)
        assert (counts >= 12).all()
        objects += len(ids)
    assert objects >= 6


def test_composite_objects_stand_out_on_average() -> None:
    # over many scenes, pixels labelled object differ from the floor right around them
    # much more than floor pixels do from each other (the labels are the drawn shapes)
    import cv2

    rng = np.random.default_rng(11)
    tex = load_textures()
    edge_d, floor_d = [], []
    for _ in range(8):
        img, lab = composite_scene(rng, tex)
        im = img.astype(np.float32)
        for k in np.unique(lab[lab >= 0]):
            m = (lab == k).astype(np.uint8)
            ring = (cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0) & (lab < 0)
            inner = cv2.erode(m, np.ones((5, 5), np.uint8)) > 0
            if ring.sum() < 10 or inner.sum() < 10:
                continue
            edge_d.append(np.abs(im[inner].mean(0) - im[ring].mean(0)).sum())
        fl = lab < 0
        half = fl.copy()
        half[:, : fl.shape[1] // 2] = False
        floor_d.append(np.abs(im[half].mean(0) - im[fl & ~half].mean(0)).sum())
    assert np.median(edge_d) > 2 * np.median(floor_d)
