"""Tests for polyhop.planning.generators and the ``polyhop scenario`` command."""

from __future__ import annotations

import argparse
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from polyhop.commands import scenario as scenario_cmd
from polyhop.planning.generators import (
    MovingAIError,
    blocked_rectangles,
    boxes,
    forest,
    from_movingai,
    maze,
    read_movingai_map,
    read_movingai_scen,
)
from polyhop.planning.scenario import Limits, load_scenario

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data" / "movingai"  # copies, so the tests never need shared/
SHARED_DATA = REPO.parent / "shared" / "data" / "movingai"  # CI: shared/ beside the clone
ARENA = (DATA / "arena.map", DATA / "arena.map.scen")
RANDOM = (DATA / "random-32-32-20.map", DATA / "random-32-32-20-random-1.scen")


def _polys(scenario) -> list[shapely.Polygon]:
    return [shapely.Polygon(o) for o in scenario.obstacles]


def _bounds(scenario) -> np.ndarray:
    """(n, 4) xmin, ymin, xmax, ymax of every obstacle."""
    return np.array([[*o.min(axis=0), *o.max(axis=0)] for o in scenario.obstacles])


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize(
    "make",
    [
        pytest.param(lambda seed: forest(60, seed=seed), id="forest"),
        pytest.param(lambda seed: boxes(30, seed=seed), id="boxes"),
        pytest.param(lambda seed: maze(6, 8, seed=seed), id="maze"),
    ],
)
def test_same_seed_same_scenario_other_seed_differs(make):
    assert make(5) == make(5)
    assert make(5) != make(6)


# ----------------------------------------------------------------------------- forest


@pytest.fixture(scope="module")
def forest500():
    return forest()


def test_forest_defaults(forest500):
    s = forest500
    assert s.name == "forest-500-s0"
    assert s.workspace == (0.0, 0.0, 20.0, 20.0)
    assert s.start == (1.0, 1.0, 0.0, 0.0) and s.goal == (19.0, 19.0, 0.0, 0.0)
    assert len(s.obstacles) == 500
    assert {len(o) for o in s.obstacles} == {3, 4, 5, 6}
    b = _bounds(s)
    assert np.all(b[:, :2] >= 0.0) and np.all(b[:, 2:] <= 20.0)
    assert np.max(b[:, 2:] - b[:, :2]) <= 0.7 + 1e-12
    assert np.min(np.max(b[:, 2:] - b[:, :2], axis=1)) >= 0.1


def test_forest_obstacles_do_not_overlap(forest500):
    polys = _polys(forest500)
    pairs = shapely.STRtree(polys).query(polys, predicate="intersects")
    assert np.all(pairs[0] == pairs[1]), "only self-hits expected"


def test_forest_keeps_start_and_goal_clear(forest500):
    everything = shapely.union_all(_polys(forest500))
    for state in (forest500.start, forest500.goal):
        assert everything.distance(shapely.Point(state[:2])) >= 0.6


def test_forest_size_option_and_name():
    s = forest(20, seed=2, size_m=8.0)
    assert s.workspace == (0.0, 0.0, 8.0, 8.0) and s.name == "forest-20-s2-8m"
    assert s.goal[:2] == (7.0, 7.0)
    assert forest(0).obstacles == ()


def test_forest_too_dense_is_a_clear_error():
    with pytest.raises(ValueError, match="too dense"):
        forest(400, size_m=6.0, max_tries=50)


@pytest.mark.parametrize(
    "kwargs",
    [{"n_obstacles": -1}, {"size_m": 2.0}, {"radius_m": (0.3, 0.1)}, {"vertices": (2, 5)}],
)
def test_forest_bad_arguments(kwargs):
    with pytest.raises(ValueError, match="forest"):
        forest(**kwargs)


# ----------------------------------------------------------------------------- boxes


def test_boxes_defaults():
    s = boxes(seed=0)
    assert s.name == "boxes-50-s0" and len(s.obstacles) == 50
    assert s.workspace == (0.0, 0.0, 10.0, 10.0)
    assert s.start == (0.5, 0.5, 0.0, 0.0) and s.goal == (9.5, 9.5, 0.0, 0.0)
    assert s.limits == Limits()  # the robot's: a scenario may only tighten them
    for o in s.obstacles:  # axis-aligned rectangles
        assert len(o) == 4 and len(set(o[:, 0])) == 2 and len(set(o[:, 1])) == 2
    b = _bounds(s)
    assert np.all(b[:, :2] >= 0) and np.all(b[:, 2:] <= 10)
    everything = shapely.union_all(_polys(s))
    assert everything.distance(shapely.Point(0.5, 0.5)) >= 0.4
    assert everything.distance(shapely.Point(9.5, 9.5)) >= 0.4


def test_boxes_limit_overrides():
    s = boxes(5, seed=1, vmax_mps=1.5, amax_mps2=None, margin_m=0.05)
    assert s.limits == Limits(vmax_mps=1.5, margin_m=0.05)


# ----------------------------------------------------------------------------- maze


def _maze_passages(s, rows, cols, cell):
    """Open neighbour pairs: the segment between the two cell centres meets no wall."""
    ox, oy = s.workspace[:2]
    pairs, lines = [], []
    for r in range(rows):
        for c in range(cols):
            for dr, dc in ((1, 0), (0, 1)):
                if r + dr < rows and c + dc < cols:
                    a = (ox + (c + 0.5) * cell, oy + (r + 0.5) * cell)
                    b = (ox + (c + dc + 0.5) * cell, oy + (r + dr + 0.5) * cell)
                    pairs.append(((r, c), (r + dr, c + dc)))
                    lines.append(shapely.LineString([a, b]))
    hit = np.zeros(len(lines), dtype=bool)
    hit[shapely.STRtree(_polys(s)).query(lines, predicate="intersects")[0]] = True
    return [p for p, h in zip(pairs, hit) if not h]


@pytest.mark.parametrize(("rows", "cols", "seed"), [(20, 30, 0), (7, 3, 4), (1, 5, 0)])
def test_maze_is_a_connected_tree(rows, cols, seed):
    cell = 0.4
    s = maze(rows, cols, seed=seed, cell_m=cell)
    passages = _maze_passages(s, rows, cols, cell)
    assert len(passages) == rows * cols - 1  # a perfect maze is a spanning tree
    adj: dict = {}
    for a, b in passages:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    seen, todo = {(0, 0)}, deque([(0, 0)])
    while todo:
        for n in adj.get(todo.popleft(), []):
            if n not in seen:
                seen.add(n)
                todo.append(n)
    assert len(seen) == rows * cols


def test_maze_paper_size_geometry():
    s = maze(20, 30, seed=0, cell_m=0.4, wall_m=0.05)
    assert s.name == "maze-20x30-s0"
    assert s.workspace == pytest.approx((0.0, 0.0, 12.0, 8.0))
    assert s.start == pytest.approx((0.2, 0.2, 0, 0)) and s.goal == pytest.approx((11.8, 7.8, 0, 0))
    assert 150 <= len(s.obstacles) <= 450  # merged (unmerged: 551 interior + 100 outer pieces)
    b = _bounds(s)
    thickness = np.min(b[:, 2:] - b[:, :2], axis=1)
    np.testing.assert_allclose(thickness, 0.05, atol=1e-12)
    # Outer boundary walls are present and straddle the workspace edge.
    assert b[:, 0].min() == pytest.approx(-0.025) and b[:, 2].max() == pytest.approx(12.025)
    walls = shapely.union_all(_polys(s))
    for state in (s.start, s.goal):
        assert not walls.contains(shapely.Point(state[:2]))
        assert walls.distance(shapely.Point(state[:2])) >= 0.2 - 0.025 - 1e-9


def test_maze_walls_on_one_line_are_merged():
    s = maze(20, 30, seed=3)
    b = _bounds(s)
    horizontal = (b[:, 2] - b[:, 0]) > (b[:, 3] - b[:, 1])
    for mask, lo, hi, line in ((horizontal, 0, 2, 1), (~horizontal, 1, 3, 0)):
        centre = np.round((b[mask, line] + b[mask, line + 2]) / 2, 9)
        for y in np.unique(centre):
            iv = b[mask][centre == y][:, [lo, hi]]
            iv = iv[np.argsort(iv[:, 0])]
            gaps = iv[1:, 0] - iv[:-1, 1]
            assert np.all(gaps >= 0.4 - 0.05 - 1e-9), "adjacent pieces should have merged"


def test_maze_origin_shifts_everything():
    a, b = maze(4, 6, seed=1), maze(4, 6, seed=1, origin=(-6.0, -4.0))
    assert b.workspace == pytest.approx((-6.0, -4.0, -3.6, -2.4))
    for oa, ob in zip(a.obstacles, b.obstacles):
        np.testing.assert_allclose(ob, oa + [-6.0, -4.0], atol=1e-12)


@pytest.mark.parametrize("kwargs", [{"rows": 0}, {"cell_m": 0.0}, {"wall_m": 0.4}, {"wall_m": 0}])
def test_maze_bad_arguments(kwargs):
    with pytest.raises(ValueError, match="maze"):
        maze(**kwargs)


# ----------------------------------------------------------------------------- Moving AI


def _raster(scenario, shape: tuple[int, int], cell: float) -> np.ndarray:
    """How many obstacles cover each cell centre; index [row from the top, col]."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    x, y = (cols + 0.5) * cell, (h - rows - 0.5) * cell
    count = np.zeros(shape, dtype=int)
    for xmin, ymin, xmax, ymax in _bounds(scenario):
        count += (x > xmin) & (x < xmax) & (y > ymin) & (y < ymax)
    return count


@pytest.mark.parametrize("files", [ARENA, RANDOM], ids=["arena", "random-32-32-20"])
def test_movingai_rectangles_cover_blocked_cells_exactly(files):
    cell = 0.25
    s = from_movingai(*files, row=0, cell_m=cell)
    blocked = read_movingai_map(files[0])
    np.testing.assert_array_equal(_raster(s, blocked.shape, cell), blocked.astype(int))
    area = sum(shapely.Polygon(o).area for o in s.obstacles)
    assert area == pytest.approx(blocked.sum() * cell**2)  # disjoint and exact
    h, w = blocked.shape
    assert s.workspace == (0.0, 0.0, w * cell, h * cell)
    assert len(s.obstacles) < blocked.sum()  # merged


def test_movingai_real_files_parse():
    arena = read_movingai_map(ARENA[0])
    assert arena.shape == (49, 49) and arena[0].all()  # the top line is all trees
    rnd = read_movingai_map(RANDOM[0])
    assert rnd.shape == (32, 32) and 0.15 < rnd.mean() < 0.25
    entries = read_movingai_scen(ARENA[1])
    assert entries[0].start_xy == (1, 11) and entries[0].goal_xy == (1, 12)
    assert entries[0].map_name == "maps/dao/arena.map" and entries[0].optimal_length == 1.0
    assert read_movingai_scen(RANDOM[1])[0].optimal_length == pytest.approx(31.3137085)


def test_movingai_start_goal_and_y_flip():
    s = from_movingai(*ARENA, row=0, cell_m=0.2)  # start (1, 11), goal (1, 12), 49 rows
    assert s.name == "arena-row0"
    assert s.start == pytest.approx((1.5 * 0.2, (49 - 11 - 0.5) * 0.2, 0, 0))
    assert s.goal == pytest.approx((1.5 * 0.2, (49 - 12 - 0.5) * 0.2, 0, 0))
    assert s.goal[1] < s.start[1]  # row 12 is below row 11


def test_movingai_tiny_map_y_flip(tmp_path):
    (tmp_path / "t.map").write_text("type octile\nheight 2\nwidth 3\nmap\n@.T\n..T\n")
    (tmp_path / "t.scen").write_text("version 1\n0\tt.map\t3\t2\t1\t1\t0\t1\t1\n")
    s = from_movingai(tmp_path / "t.map", tmp_path / "t.scen", row=0, cell_m=0.5)
    got = sorted(tuple(b) for b in _bounds(s).tolist())
    assert got == [(0.0, 0.5, 0.5, 1.0), (1.0, 0.0, 1.5, 1.0)]  # '@' top-left; T column
    assert s.start == (0.75, 0.25, 0.0, 0.0) and s.goal == (0.25, 0.25, 0.0, 0.0)


def _bad_map(tmp_path, text: str) -> Path:
    p = tmp_path / "bad.map"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        pytest.param("height 2\nwidth 2\nmap\n..\n..\n", "bad header", id="no-type"),
        pytest.param("type octile\nheight x\nwidth 2\nmap\n..\n..\n", "bad header", id="height"),
        pytest.param("type octile\nheight 2\nwidth 2\nmop\n..\n..\n", "bad header", id="map"),
        pytest.param("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", "2 rows", id="rows"),
        pytest.param("type octile\nheight 2\nwidth 2\nmap\n..\n...\n", "width 2", id="width"),
        pytest.param("type octile\nheight 2\nwidth 2\nmap\n..\n.x\n", "'x' at row 1", id="char"),
    ],
)
def test_movingai_bad_map(tmp_path, text, needle):
    with pytest.raises(MovingAIError, match=needle):
        read_movingai_map(_bad_map(tmp_path, text))


def test_movingai_request_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="map file not found"):
        from_movingai(tmp_path / "none.map", ARENA[1], row=0, cell_m=1.0)
    with pytest.raises(FileNotFoundError, match="scenario file not found"):
        from_movingai(ARENA[0], tmp_path / "none.scen", row=0, cell_m=1.0)
    with pytest.raises(MovingAIError, match=r"row 160 is out of range.*160 problems"):
        from_movingai(*ARENA, row=160, cell_m=1.0)
    with pytest.raises(MovingAIError, match="out of range"):
        from_movingai(*ARENA, row=-1, cell_m=1.0)
    with pytest.raises(MovingAIError, match="32x32 map .* is 49x49"):
        from_movingai(ARENA[0], RANDOM[1], row=0, cell_m=1.0)
    with pytest.raises(ValueError, match="cell_m"):
        from_movingai(*ARENA, row=0, cell_m=0.0)
    scen = tmp_path / "s.scen"
    scen.write_text("0\tarena.map\t49\t49\t1\t1\t2\t2\t1\n")
    with pytest.raises(MovingAIError, match="version 1"):
        from_movingai(ARENA[0], scen, row=0, cell_m=1.0)
    scen.write_text("version 1\n0\tarena.map\t49\t49\t1\t1\n")
    with pytest.raises(MovingAIError, match="line 2: expected 9 fields"):
        from_movingai(ARENA[0], scen, row=0, cell_m=1.0)
    scen.write_text("version 1\n0\tarena.map\t49\t49\t0\t0\t2\t2\t1\n")  # (0, 0) is a tree
    with pytest.raises(MovingAIError, match="start cell .* is blocked"):
        from_movingai(ARENA[0], scen, row=0, cell_m=1.0)


@settings(max_examples=60, deadline=None)
@given(grid=arrays(bool, st.tuples(st.integers(1, 12), st.integers(1, 12))))
def test_blocked_rectangles_exact_disjoint_cover(grid):
    rects = blocked_rectangles(grid)
    count = np.zeros(grid.shape, dtype=int)
    for r0, c0, r1, c1 in rects:
        assert r0 < r1 and c0 < c1
        count[r0:r1, c0:c1] += 1
    np.testing.assert_array_equal(count, grid.astype(int))


@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason="no shared/ beside the repository")
@pytest.mark.parametrize("name", [p.name for p in (*ARENA, *RANDOM)])
def test_test_data_matches_shared_copy(name):
    assert (DATA / name).read_bytes() == (SHARED_DATA / name).read_bytes()


# ----------------------------------------------------------------------------- CLI


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="polyhop")
    scenario_cmd.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_generates_loadable_files(tmp_path, capsys):
    out = {k: tmp_path / f"{k}.yaml" for k in ("forest", "boxes", "maze", "movingai")}
    assert (
        _cli(
            [
                "scenario",
                "forest",
                "--obstacles",
                "30",
                "--seed",
                "2",
                "--out",
                str(out["forest"]),
                "--size",
                "7",
                "--margin",
                "0.3",
            ]
        )
        == 0
    )
    assert _cli(["scenario", "boxes", "--seed", "1", "--out", str(out["boxes"])]) == 0
    assert (
        _cli(
            [
                "scenario",
                "maze",
                "--cells",
                "5x7",
                "--out",
                str(out["maze"]),
                "--cell",
                "0.5",
                "--wall",
                "0.1",
            ]
        )
        == 0
    )
    assert (
        _cli(
            [
                "scenario",
                "movingai",
                str(ARENA[0]),
                str(ARENA[1]),
                "--row",
                "3",
                "--cell",
                "0.2",
                "--out",
                str(out["movingai"]),
            ]
        )
        == 0
    )
    assert load_scenario(out["forest"]) == forest(
        30, seed=2, size_m=7.0, limits=Limits(margin_m=0.3)
    )
    assert load_scenario(out["boxes"]) == boxes(seed=1)
    assert load_scenario(out["maze"]) == maze(5, 7, cell_m=0.5, wall_m=0.1)
    assert load_scenario(out["movingai"]) == from_movingai(*ARENA, row=3, cell_m=0.2)
    capsys.readouterr()
    assert _cli(["scenario", "check", *map(str, out.values())]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and all(line.startswith("ok: ") for line in lines)
    assert "maze-5x7-s0: " in lines[2]


def test_cli_check_reports_errors(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "workspace: [0, 0, 1, 1]\nstart: [0, 0, 0, 0]\ngoal: [1, 2, 0, 0]\nobstacles: []\n"
    )
    assert _cli(["scenario", "check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "goal[1]" in err and str(bad) in err and len(err.strip().splitlines()) == 1


def test_cli_generator_refusal_exits_2(tmp_path, capsys):
    rc = _cli(
        [
            "scenario",
            "movingai",
            str(ARENA[0]),
            str(ARENA[1]),
            "--row",
            "999",
            "--cell",
            "0.2",
            "--out",
            str(tmp_path / "x.yaml"),
        ]
    )
    assert rc == 2 and "out of range" in capsys.readouterr().err
    assert not (tmp_path / "x.yaml").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["maze", "--cells", "20-30", "--out", "m.yaml"], "ROWSxCOLS"),
        (["maze", "--cells", "0x3", "--out", "m.yaml"], "ROWSxCOLS"),
        (["forest", "--out", "f.txt"], ".yaml"),
        (["forest", "--obstacles", "-3", "--out", "f.yaml"], "integer >= 0"),
        (["boxes", "--vmax", "0", "--out", "b.yaml"], "positive"),
    ],
)
def test_cli_bad_arguments_are_argparse_errors(argv, needle, capsys):
    with pytest.raises(SystemExit) as info:
        _cli(["scenario", *argv])
    assert info.value.code == 2
    assert needle in capsys.readouterr().err


def test_cli_refuses_an_out_path_in_a_missing_folder(tmp_path, capsys):
    out = tmp_path / "no" / "such" / "f.yaml"
    assert _cli(["scenario", "forest", "--obstacles", "5", "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "no").exists()


def test_cli_refuses_an_out_path_that_is_a_folder(tmp_path, capsys):
    (tmp_path / "d.yaml").mkdir()
    assert _cli(["scenario", "forest", "--obstacles", "5", "--out", str(tmp_path / "d.yaml")]) == 2
    assert "is a folder" in capsys.readouterr().err
