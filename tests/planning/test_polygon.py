"""Tests for polyhop.planning.polygon: convex polygon validation, checked against shapely."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from polyhop.planning.polygon import (
    PolygonError,
    orient_ccw,
    polygon_from_rect,
    signed_area,
    validate_convex_polygon,
)

SQUARE_CCW = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]


def _reason(points: object) -> str:
    with pytest.raises(PolygonError) as info:
        validate_convex_polygon(points, where="obstacles[7]")
    assert str(info.value).startswith("obstacles[7]: ")
    assert info.value.where == "obstacles[7]"
    return info.value.reason


def _hull(points: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Strict convex hull (Andrew's monotone chain), CCW, collinear points dropped."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


def _has_flat_vertex(pts: list[tuple[int, int]]) -> bool:
    """A repeated consecutive vertex or a zero turn (collinear or folding back), exactly."""
    k = len(pts)
    for i in range(k):
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % k]
        if a == b or (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) == 0:
            return True
    return False


# ----------------------------------------------------------------------------- acceptance


def test_accepts_ccw_unchanged_and_returns_new_float_array():
    src = np.array(SQUARE_CCW)
    out = validate_convex_polygon(src, where="p")
    assert out.dtype == np.float64 and out.shape == (4, 2) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, src)
    assert out is not src


def test_reverses_clockwise_keeping_first_vertex():
    cw = SQUARE_CCW[:1] + SQUARE_CCW[:0:-1]
    out = validate_convex_polygon(cw, where="p")
    np.testing.assert_array_equal(out, SQUARE_CCW)
    assert signed_area(out) == pytest.approx(1.0)


def test_accepts_integer_lists_tuples_and_int_arrays():
    tri = [(0, 0), (2, 0), (0, 2)]
    for src in (tri, np.array(tri), tuple(tri)):
        out = validate_convex_polygon(src, where="p")
        assert out.dtype == np.float64
        np.testing.assert_array_equal(out, np.array(tri, dtype=float))


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e4])
def test_tolerances_are_relative_to_size(scale):
    offset = np.array([123.0, -45.0]) * scale
    thin = np.array([[0, 0], [1, 0], [1, 0.001], [0, 0.001]]) * scale + offset
    validate_convex_polygon(thin, where="p")
    assert _reason(np.array([[0, 0], [1, 0], [1, 1e-8], [0, 1e-8]]) * scale + offset) == (
        "degenerate"
    )


# ----------------------------------------------------------------------------- rejection


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        pytest.param([[0, 0], [1, 0]], "too_few", id="two-vertices"),
        pytest.param([], "too_few", id="empty"),
        pytest.param(np.zeros((4, 3)), "shape", id="three-columns"),
        pytest.param(np.zeros(6), "shape", id="flat-array"),
        pytest.param([[0, 0], [1, 0, 2], [0, 1]], "type", id="ragged"),
        pytest.param([[0, 0], [1, "a"], [0, 1]], "type", id="string-coordinate"),
        pytest.param([[0, 0], [1, True], [0, 1]], "type", id="bool-coordinate"),
        pytest.param("[[0, 0], [1, 0], [0, 1]]", "type", id="string"),
        pytest.param(np.array([["0", "0"], ["1", "0"], ["0", "1"]]), "type", id="str-array"),
        pytest.param([[0, 0], [1, math.nan], [0, 1]], "not_finite", id="nan"),
        pytest.param([[0, 0], [math.inf, 0], [0, 1]], "not_finite", id="inf"),
        pytest.param([[0, 0], [1, 0], [1, 0], [0, 1]], "repeated", id="repeated"),
        pytest.param([*SQUARE_CCW, SQUARE_CCW[0]], "repeated", id="closed-ring"),
        pytest.param([[0, 0], [1, 0], [2, 0], [0, 1]], "collinear", id="collinear"),
        pytest.param([[0, 0], [1, 1], [2, 2]], "degenerate", id="all-on-a-line"),
        pytest.param([[0, 0], [1, 0], [0.5, 1e-9]], "degenerate", id="sliver"),
        pytest.param([[0, 0], [1, 1], [1, 0], [0, 1]], "self_intersecting", id="bowtie"),
        pytest.param([[0, 0], [2, 0], [1, 0], [1, 1]], "self_intersecting", id="fold-back"),
        pytest.param(
            [[math.cos(a), math.sin(a)] for a in np.arange(5) * 4 * math.pi / 5],
            "self_intersecting",
            id="pentagram",
        ),
        pytest.param(
            [[0, 0], [4, 0], [4, 4], [2, 0], [0, 4]], "self_intersecting", id="vertex-touch"
        ),
        pytest.param([[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]], "non_convex", id="dart"),
        pytest.param(
            [[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [3, 2], [3, 3], [0, 3]],
            "non_convex",
            id="c-shape",
        ),
    ],
)
def test_rejections_name_the_reason(points, reason):
    assert _reason(points) == reason


def test_messages_quote_the_vertex():
    with pytest.raises(PolygonError, match=r"vertex 2 at \(1, 1\) is reflex"):
        validate_convex_polygon([[0, 0], [2, 0], [1, 1], [2, 2], [0, 2]], where="o")
    with pytest.raises(PolygonError, match="vertex 1 is .*nan"):
        validate_convex_polygon([[0, 0], [1, math.nan], [0, 1]], where="o")
    with pytest.raises(PolygonError, match="do not close the ring"):
        validate_convex_polygon([*SQUARE_CCW, SQUARE_CCW[0]], where="o")


# ----------------------------------------------------------------------------- helpers


def test_polygon_from_rect_is_ccw_and_checked():
    r = polygon_from_rect(1.0, 2.0, 4.0, 3.0)
    np.testing.assert_array_equal(r, [[1, 2], [4, 2], [4, 3], [1, 3]])
    assert signed_area(r) == pytest.approx(3.0)
    np.testing.assert_array_equal(validate_convex_polygon(r, where="r"), r)
    with pytest.raises(PolygonError):
        polygon_from_rect(1.0, 0.0, 1.0, 2.0)
    with pytest.raises(PolygonError):
        polygon_from_rect(0.0, 0.0, math.nan, 2.0)


def test_orient_ccw_round_trip():
    cw = np.array(SQUARE_CCW)[[0, 3, 2, 1]]
    assert signed_area(cw) == pytest.approx(-1.0)
    np.testing.assert_array_equal(orient_ccw(cw), SQUARE_CCW)
    np.testing.assert_array_equal(orient_ccw(np.array(SQUARE_CCW)), SQUARE_CCW)


# ----------------------------------------------------------------------------- properties

_coord = st.integers(-30, 30)
_point = st.tuples(_coord, _coord)
_FAST = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much]
)


@_FAST
@given(
    pts=st.lists(_point, min_size=3, max_size=25),
    shift=st.integers(0, 24),
    scale=st.sampled_from([1e-3, 0.1, 1.0, 7.3, 1e3]),
    offset=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
    reverse=st.booleans(),
)
def test_convex_hulls_accepted_in_either_orientation(pts, shift, scale, offset, reverse):
    hull = _hull(pts)
    assume(len(hull) >= 3)
    ccw = np.array(hull, dtype=float) * scale + np.array(offset)
    ccw = np.roll(ccw, shift % len(ccw), axis=0)
    given_pts = ccw[::-1] if reverse else ccw
    out = validate_convex_polygon(given_pts, where="p")
    assert signed_area(out) > 0
    np.testing.assert_array_equal(out, orient_ccw(given_pts))
    poly = shapely.Polygon(out)
    assert poly.is_valid
    assert math.isclose(poly.area, poly.convex_hull.area, rel_tol=1e-9)
    assert math.isclose(signed_area(out), poly.area, rel_tol=1e-9)


@_FAST
@given(pts=st.lists(_point, min_size=3, max_size=9))
def test_random_polygons_classified_like_shapely(pts):
    """Self-intersecting iff shapely says invalid; valid but smaller than its hull: non-convex."""
    poly = shapely.Polygon(pts)
    try:
        validate_convex_polygon(pts, where="p")
        reason = None
    except PolygonError as e:
        reason = e.reason
    if _has_flat_vertex(pts):  # we are stricter than shapely here
        assert reason in {"repeated", "collinear", "degenerate", "self_intersecting"}
    elif not poly.is_valid:
        assert reason == "self_intersecting"
    elif poly.convex_hull.area - poly.area > 1e-9:
        assert reason == "non_convex"
    else:
        assert reason is None


@_FAST
@given(
    pts=st.lists(_point, min_size=4, max_size=12, unique=True),
    reverse=st.booleans(),
)
def test_star_shaped_simple_polygons(pts, reverse):
    """Points sorted by angle about an interior point form a simple ring: convex or not."""
    c = np.mean(np.array(pts, dtype=float), axis=0) + 1e-3  # off any vertex
    ang = [math.atan2(p[1] - c[1], p[0] - c[0]) for p in pts]
    ring = [p for _, p in sorted(zip(ang, pts))]
    assume(len(set(sorted(ang))) == len(ang))
    if reverse:
        ring = ring[::-1]
    assume(not _has_flat_vertex(ring))
    poly = shapely.Polygon(ring)
    assume(poly.is_valid)
    convex = poly.convex_hull.area - poly.area <= 1e-9
    if convex:
        out = validate_convex_polygon(ring, where="p")
        assert signed_area(out) == pytest.approx(poly.area)
    else:
        assert _reason(ring) == "non_convex"
