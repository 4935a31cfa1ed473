"""Seeded benchmark scenarios: random forests and boxes, the paper's maze, Moving AI grid maps.

Every generator is deterministic: the same arguments (``seed`` included) give an equal
:class:`~polyhop.planning.scenario.Scenario` (``numpy.random.default_rng(seed)``). Workspaces
have their lower-left corner at the origin unless an ``origin`` argument says otherwise; all
coordinates are metres in the world frame, x right, y up.

Moving AI ``.map`` rows count from the top of the picture; here ``y`` points up, so grid cell
``(col, row)`` of an ``H``-row map covers ``x ∈ [col·c, (col+1)·c]``,
``y ∈ [(H−1−row)·c, (H−row)·c]`` for a cell size ``c``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np

from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.scenario import Limits, Scenario

__all__ = [
    "MovingAIEntry",
    "MovingAIError",
    "blocked_rectangles",
    "boxes",
    "forest",
    "from_movingai",
    "maze",
    "read_movingai_map",
    "read_movingai_scen",
]

log = logging.getLogger(__name__)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_range(name: str, lo_hi: tuple[float, float], *, positive: bool = True) -> None:
    lo, hi = lo_hi
    _require(
        math.isfinite(lo) and math.isfinite(hi) and lo <= hi and (lo > 0 or not positive),
        f"{name} must be a finite range (lo, hi) with {'0 < ' if positive else ''}lo <= hi, "
        f"got {lo_hi!r}",
    )


# ----------------------------------------------------------------------------- forest


def forest(
    n_obstacles: int = 500,
    *,
    seed: int = 0,
    size_m: float | None = None,
    radius_m: tuple[float, float] = (0.1, 0.35),
    vertices: tuple[int, int] = (3, 6),
    clearance_m: float = 0.6,
    min_gap_m: float = 0.0,
    max_tries: int = 2000,
    limits: Limits | None = None,
) -> Scenario:
    """Random non-overlapping convex polygons scattered uniformly over a square (paper Fig. 4).

    Each obstacle has ``vertices`` (inclusive range) vertices on a circle of radius drawn
    uniformly from ``radius_m``, at jittered angles with a random rotation, so it is strictly
    convex. Obstacles lie inside the workspace. Non-overlap and clearance are enforced on the
    circumscribed circles, which is conservative: the polygons keep at least ``min_gap_m``
    between each other and ``clearance_m`` from the start and goal positions.

    Args:
        n_obstacles: Number of obstacles, >= 0.
        seed: Random seed.
        size_m: Side of the square workspace ``[0, size]²``, metres, > 2; default
            ``max(sqrt(0.8 m² · n_obstacles), 4 m)`` (500 obstacles: 20 m).
        radius_m: Range of circumradii, metres.
        vertices: Range of vertex counts, within 3..12.
        clearance_m: Free distance around the start and the goal, metres.
        min_gap_m: Free distance between obstacles, metres.
        max_tries: Placement attempts per obstacle before giving up.
        limits: Limit overrides to store in the scenario.

    Returns:
        Scenario ``forest-{n}-s{seed}`` (``-{size}m`` appended when ``size_m`` is given); start
        at rest at ``(1, 1)``, goal at rest at ``(size − 1, size − 1)``.

    Raises:
        ValueError: A bad argument, or an obstacle that cannot be placed in ``max_tries``
            attempts (the forest is too dense for the workspace).
    """
    _require(
        int(n_obstacles) == n_obstacles and n_obstacles >= 0,
        f"forest: n_obstacles must be an integer >= 0, got {n_obstacles!r}",
    )
    n = int(n_obstacles)
    size = max(math.sqrt(0.8 * n), 4.0) if size_m is None else float(size_m)
    _require(math.isfinite(size) and size > 2.0, f"forest: size_m must be > 2 m, got {size_m!r}")
    _check_range("forest: radius_m", radius_m)
    _require(
        3 <= vertices[0] <= vertices[1] <= 12,
        f"forest: vertices must be a range within 3..12, got {vertices!r}",
    )
    _require(2 * radius_m[1] < size, f"forest: radius_m {radius_m!r} does not fit in {size} m")
    _require(
        clearance_m >= 0 and min_gap_m >= 0 and max_tries >= 1,
        f"forest: clearance_m, min_gap_m must be >= 0 and max_tries >= 1, got "
        f"{clearance_m!r}, {min_gap_m!r}, {max_tries!r}",
    )

    rng = np.random.default_rng(seed)
    start = np.array([1.0, 1.0])
    goal = np.array([size - 1.0, size - 1.0])
    centres = np.empty((n, 2))
    radii = np.empty(n)
    obstacles = []
    total_tries = 0
    for i in range(n):
        k = int(rng.integers(vertices[0], vertices[1] + 1))
        r = float(rng.uniform(*radius_m))
        angles = rng.uniform(0.0, 2.0 * math.pi) + (
            2.0 * math.pi * (np.arange(k) + rng.uniform(-0.2, 0.2, k)) / k
        )
        shape = r * np.column_stack([np.cos(angles), np.sin(angles)])
        for tries in range(1, max_tries + 1):  # noqa: B007 (counted after the loop)
            c = rng.uniform(r, size - r, 2)
            if (
                np.hypot(*(c - start)) >= r + clearance_m
                and np.hypot(*(c - goal)) >= r + clearance_m
                and np.all(np.hypot(*(centres[:i] - c).T) > radii[:i] + r + min_gap_m)
            ):
                break
        else:
            raise ValueError(
                f"forest: could not place obstacle {i} of {n} (radius {r:.3g} m) without "
                f"overlap in {max_tries} tries; a {size:g} m square is too dense for {n} "
                f"obstacles: pass a larger size_m or fewer obstacles"
            )
        total_tries += tries
        centres[i], radii[i] = c, r
        obstacles.append(shape + c)
    log.debug("forest: placed %d obstacles in %d tries", n, total_tries)
    name = f"forest-{n}-s{seed}" + ("" if size_m is None else f"-{size:g}m")
    return Scenario(
        name=name,
        workspace=(0.0, 0.0, size, size),
        start=(float(start[0]), float(start[1]), 0.0, 0.0),
        goal=(float(goal[0]), float(goal[1]), 0.0, 0.0),
        obstacles=tuple(obstacles),
        limits=limits or Limits(),
    )


# ----------------------------------------------------------------------------- boxes


def boxes(
    n: int = 50,
    *,
    seed: int,
    size_m: float = 10.0,
    side_m: tuple[float, float] = (0.2, 1.0),
    clearance_m: float = 0.4,
    vmax_mps: float | None = None,
    amax_mps2: float | None = None,
    margin_m: float | None = None,
    max_tries: int = 1000,
) -> Scenario:
    """Random axis-aligned boxes in a square field, for quality comparisons.

    Box sides are drawn uniformly from ``side_m``, box centres uniformly so that each box lies in
    the field. Boxes may overlap each other; none comes within ``clearance_m`` of the start or
    goal position.

    Args:
        n: Number of boxes, >= 0.
        seed: Random seed.
        size_m: Side of the square field ``[0, size]²``, metres, > 1.
        side_m: Range of box side lengths, metres.
        clearance_m: Free distance around the start and the goal, metres.
        vmax_mps, amax_mps2, margin_m: Limit overrides stored in the scenario (``None``: the
            robot's value; a scenario may only tighten the robot's limits).
        max_tries: Placement attempts per box.

    Returns:
        Scenario ``boxes-{n}-s{seed}``; start at rest at ``(0.5, 0.5)``, goal at rest at
        ``(size − 0.5, size − 0.5)``.

    Raises:
        ValueError: A bad argument, or a box that cannot be placed in ``max_tries`` attempts.
    """
    _require(int(n) == n and n >= 0, f"boxes: n must be an integer >= 0, got {n!r}")
    size = float(size_m)
    _require(math.isfinite(size) and size > 1.0, f"boxes: size_m must be > 1 m, got {size_m!r}")
    _check_range("boxes: side_m", side_m)
    _require(side_m[1] < size, f"boxes: side_m {side_m!r} does not fit in {size} m")
    _require(
        clearance_m >= 0 and max_tries >= 1,
        f"boxes: need clearance_m >= 0 and max_tries >= 1, got {clearance_m!r}, {max_tries!r}",
    )
    limits = Limits(vmax_mps=vmax_mps, amax_mps2=amax_mps2, margin_m=margin_m)
    rng = np.random.default_rng(seed)
    points = np.array([[0.5, 0.5], [size - 0.5, size - 0.5]])
    obstacles = []
    for i in range(int(n)):
        half = 0.5 * rng.uniform(*side_m, 2)
        for _ in range(max_tries):
            c = rng.uniform(half, size - half)
            gap = np.maximum(np.abs(points - c) - half, 0.0)
            if np.all(np.hypot(gap[:, 0], gap[:, 1]) >= clearance_m):
                break
        else:
            raise ValueError(
                f"boxes: could not place box {i} of {n} clear of the start and goal in "
                f"{max_tries} tries; reduce side_m or clearance_m"
            )
        obstacles.append(polygon_from_rect(*(c - half), *(c + half)))
    return Scenario(
        name=f"boxes-{n}-s{seed}",
        workspace=(0.0, 0.0, size, size),
        start=(float(points[0, 0]), float(points[0, 1]), 0.0, 0.0),
        goal=(float(points[1, 0]), float(points[1, 1]), 0.0, 0.0),
        obstacles=tuple(obstacles),
        limits=limits,
    )


# ----------------------------------------------------------------------------- maze


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[a, b)`` of the True runs of a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _carve_maze(rows: int, cols: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Randomized depth-first search: a perfect maze (a spanning tree of the cell grid).

    Returns:
        ``h_wall`` ``(rows + 1, cols)`` bool: a wall on the line ``y = r`` (cell units) between
        cells ``(r − 1, c)`` and ``(r, c)``; ``v_wall`` ``(rows, cols + 1)`` bool: a wall on the
        line ``x = c`` between cells ``(r, c − 1)`` and ``(r, c)``. Cell ``(r, c)`` is row ``r``
        from the bottom, column ``c`` from the left.
    """
    h_wall = np.ones((rows + 1, cols), dtype=bool)
    v_wall = np.ones((rows, cols + 1), dtype=bool)
    visited = np.zeros((rows, cols), dtype=bool)
    visited[0, 0] = True
    stack = [(0, 0)]
    while stack:
        r, c = stack[-1]
        options = [
            (r + dr, c + dc)
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= r + dr < rows and 0 <= c + dc < cols and not visited[r + dr, c + dc]
        ]
        if not options:
            stack.pop()
            continue
        nr, nc = options[int(rng.integers(len(options)))]
        if nr != r:
            h_wall[max(r, nr), c] = False
        else:
            v_wall[r, max(c, nc)] = False
        visited[nr, nc] = True
        stack.append((nr, nc))
    return h_wall, v_wall


def maze(
    rows: int = 20,
    cols: int = 30,
    *,
    seed: int = 0,
    cell_m: float = 0.4,
    wall_m: float = 0.05,
    origin: tuple[float, float] = (0.0, 0.0),
    limits: Limits | None = None,
) -> Scenario:
    """The paper's long-horizon maze (Fig. 5): a seeded perfect maze of thin wall rectangles.

    Walls are rectangles of thickness ``wall_m`` centred on the cell boundaries, the outer
    boundary included (so the outer walls reach ``wall_m / 2`` outside the workspace).
    Collinear adjacent wall pieces are merged into one long rectangle, each extended by
    ``wall_m / 2`` at both ends so that corners close; walls overlap at junctions. 20 × 30
    cells give a few hundred rectangles (the paper had 300).

    Args:
        rows: Cells along y, >= 1.
        cols: Cells along x, >= 1.
        seed: Random seed of the depth-first search.
        cell_m: Cell side, metres.
        wall_m: Wall thickness, metres, ``0 < wall_m < cell_m``.
        origin: World position of the maze's lower-left corner, metres; ``(-6, -4)`` centres a
            20 × 30 maze of 0.4 m cells on the paper's ``[-6, 6] × [-4, 4]`` graph.
        limits: Limit overrides to store in the scenario.

    Returns:
        Scenario ``maze-{rows}x{cols}-s{seed}``; workspace exactly the maze extent; start at rest
        at the centre of cell (0, 0) (lower left), goal at rest at the centre of cell
        ``(rows − 1, cols − 1)`` (upper right).

    Raises:
        ValueError: A bad argument.
    """
    _require(
        int(rows) == rows >= 1 and int(cols) == cols >= 1,
        f"maze: rows and cols must be integers >= 1, got {rows!r} x {cols!r}",
    )
    rows, cols = int(rows), int(cols)
    _require(math.isfinite(cell_m) and cell_m > 0, f"maze: cell_m must be > 0, got {cell_m!r}")
    _require(
        math.isfinite(wall_m) and 0 < wall_m < cell_m,
        f"maze: wall_m must satisfy 0 < wall_m < cell_m = {cell_m!r}, got {wall_m!r}",
    )
    ox, oy = (float(v) for v in origin)
    h_wall, v_wall = _carve_maze(rows, cols, np.random.default_rng(seed))
    half = 0.5 * wall_m
    walls = []
    for r in range(rows + 1):
        y = oy + r * cell_m
        for a, b in _runs(h_wall[r]):
            walls.append(
                polygon_from_rect(
                    ox + a * cell_m - half, y - half, ox + b * cell_m + half, y + half
                )
            )
    for c in range(cols + 1):
        x = ox + c * cell_m
        for a, b in _runs(v_wall[:, c]):
            walls.append(
                polygon_from_rect(
                    x - half, oy + a * cell_m - half, x + half, oy + b * cell_m + half
                )
            )
    log.debug("maze %dx%d: %d merged walls", rows, cols, len(walls))
    return Scenario(
        name=f"maze-{rows}x{cols}-s{seed}",
        workspace=(ox, oy, ox + cols * cell_m, oy + rows * cell_m),
        start=(ox + 0.5 * cell_m, oy + 0.5 * cell_m, 0.0, 0.0),
        goal=(ox + (cols - 0.5) * cell_m, oy + (rows - 0.5) * cell_m, 0.0, 0.0),
        obstacles=tuple(walls),
        limits=limits or Limits(),
    )


# ----------------------------------------------------------------------------- Moving AI

_PASSABLE = b".GS"  # free, free, swamp (passable from regular terrain)
_BLOCKED = b"@OTW"  # out of bounds, out of bounds, trees, water (blocked)


class MovingAIError(ValueError):
    """A Moving AI ``.map`` / ``.scen`` file that cannot be read, or a bad request of one."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class MovingAIEntry:
    """One row of a Moving AI ``.scen`` file. Grid coordinates: x = column, y = row from top."""

    bucket: int  # difficulty bucket
    map_name: str  # map file named by the row, as written (may include folders)
    width: int  # map width, cells
    height: int  # map height, cells
    start_xy: tuple[int, int]  # start cell (column, row from the top)
    goal_xy: tuple[int, int]  # goal cell (column, row from the top)
    optimal_length: float  # 8-connected optimal path length, cells (√2 per diagonal step)


def _read_text(path: str | Path, what: str) -> str:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"Moving AI {what} file not found: '{path}'")
    return p.read_text(encoding="utf-8", errors="replace")


def read_movingai_map(path: str | Path) -> np.ndarray:
    """Reads a Moving AI ``.map`` grid.

    Args:
        path: The ``.map`` file: ``type ...``, ``height H``, ``width W``, ``map``, then H rows of
            W characters; ``.``, ``G``, ``S`` are passable and ``@``, ``O``, ``T``, ``W`` blocked.

    Returns:
        ``(H, W)`` bool array, True where blocked; index ``[row, col]``, row 0 the top line.

    Raises:
        FileNotFoundError: No such file.
        MovingAIError: A bad header, a row of the wrong length, too few or too many rows, or an
            unknown character (its row and column are given).
    """
    lines = _read_text(path, "map").splitlines()
    if len(lines) < 4 or not lines[0].startswith("type ") or lines[3].strip() != "map":
        raise MovingAIError(
            f"{path}: bad header: expected 4 lines 'type ...', 'height H', 'width W', 'map', "
            f"got {lines[:4]!r}"
        )
    dims = {}
    for line in lines[1:3]:
        key, _, value = line.strip().partition(" ")
        if key not in ("height", "width") or not value.strip().isdigit():
            raise MovingAIError(f"{path}: bad header line {line!r}; expected 'height H'/'width W'")
        dims[key] = int(value)
    if set(dims) != {"height", "width"} or min(dims.values()) < 1:
        raise MovingAIError(f"{path}: bad header: need positive height and width, got {dims!r}")
    h, w = dims["height"], dims["width"]
    body = [line.rstrip() for line in lines[4:]]
    while body and not body[-1]:
        body.pop()
    if len(body) != h:
        raise MovingAIError(f"{path}: header says height {h} but the map has {len(body)} rows")
    for i, line in enumerate(body):
        if len(line) != w:
            raise MovingAIError(
                f"{path}: map row {i} has {len(line)} characters, header says width {w}"
            )
    grid = np.frombuffer("".join(body).encode("latin-1", errors="replace"), dtype=np.uint8)
    grid = grid.reshape(h, w)
    table = np.full(256, -1, dtype=np.int8)
    table[np.frombuffer(_PASSABLE, dtype=np.uint8)] = 0
    table[np.frombuffer(_BLOCKED, dtype=np.uint8)] = 1
    cls = table[grid]
    bad = np.argwhere(cls < 0)
    if bad.size:
        r, c = bad[0]
        raise MovingAIError(
            f"{path}: unknown terrain {chr(grid[r, c])!r} at row {r}, column {c}; expected one "
            f"of {(_PASSABLE + _BLOCKED).decode()!r}"
        )
    return cls.astype(bool)


def read_movingai_scen(path: str | Path) -> tuple[MovingAIEntry, ...]:
    """Reads a Moving AI ``.scen`` file (``version 1``, then 9 tab-separated fields a row).

    Raises:
        FileNotFoundError: No such file.
        MovingAIError: No ``version`` line, or a row that does not have 9 valid fields (its line
            number is given).
    """
    lines = _read_text(path, "scenario").splitlines()
    if not lines or not lines[0].strip().startswith("version"):
        raise MovingAIError(
            f"{path}: bad header: expected first line 'version 1', got "
            f"{lines[0] if lines else ''!r}"
        )
    entries = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.rstrip("\r\n").split("\t") if "\t" in line else line.split()
        try:
            if len(f) != 9:
                raise ValueError(f"{len(f)} fields")
            entries.append(
                MovingAIEntry(
                    bucket=int(f[0]),
                    map_name=f[1],
                    width=int(f[2]),
                    height=int(f[3]),
                    start_xy=(int(f[4]), int(f[5])),
                    goal_xy=(int(f[6]), int(f[7])),
                    optimal_length=float(f[8]),
                )
            )
        except ValueError as e:
            raise MovingAIError(
                f"{path}: line {number}: expected 9 fields 'bucket map width height start_x "
                f"start_y goal_x goal_y optimal' ({e}), got {line!r}"
            ) from None
    return tuple(entries)


def blocked_rectangles(blocked: np.ndarray) -> np.ndarray:
    """Covers the blocked cells exactly with disjoint rectangles.

    Runs of blocked cells along each row are merged with identical runs in the rows below them.

    Args:
        blocked: ``(H, W)`` bool grid, index ``[row, col]``.

    Returns:
        ``(R, 4)`` int64 rows ``(row0, col0, row1, col1)``, half-open (``row1``, ``col1``
        exclusive), sorted by ``(row0, col0)``.
    """
    b = np.asarray(blocked, dtype=bool)
    h, w = b.shape
    d = np.diff(np.pad(b.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    row, c0 = np.nonzero(d == 1)  # row-major, so starts and ends pair up in order
    _, c1 = np.nonzero(d == -1)
    if row.size == 0:
        return np.empty((0, 4), dtype=np.int64)
    key = c0 * (w + 1) + c1
    order = np.lexsort((row, key))
    row, key, c0, c1 = row[order], key[order], c0[order], c1[order]
    new = np.ones(row.size, dtype=bool)
    new[1:] = (key[1:] != key[:-1]) | (row[1:] != row[:-1] + 1)
    first = np.flatnonzero(new)
    last = np.append(first[1:], row.size) - 1
    rects = np.column_stack([row[first], c0[first], row[last] + 1, c1[first]]).astype(np.int64)
    return rects[np.lexsort((rects[:, 1], rects[:, 0]))]


def from_movingai(
    map_path: str | Path,
    scen_path: str | Path,
    *,
    row: int,
    cell_m: float,
    limits: Limits | None = None,
) -> Scenario:
    """A Moving AI benchmark problem scaled to metres.

    Blocked cells become the rectangles of :func:`blocked_rectangles`, y flipped to point up
    (module docstring). Start and goal are the centres of the row's cells, at rest.

    Args:
        map_path: The ``.map`` file.
        scen_path: The ``.scen`` file for that map.
        row: Index of the problem among the ``.scen`` rows, 0 = first after ``version``.
        cell_m: Cell side, metres.
        limits: Limit overrides to store in the scenario.

    Returns:
        Scenario ``{map stem}-row{row}`` with workspace ``[0, 0, W·cell_m, H·cell_m]``.

    Raises:
        FileNotFoundError: A missing file.
        MovingAIError: A bad file, ``row`` out of range, a ``.scen`` row whose map size differs
            from the map's, or a start/goal cell that is outside the map or blocked.
        ValueError: ``cell_m`` not positive and finite.
    """
    if not (isinstance(cell_m, (int, float)) and math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"from_movingai: cell_m must be a positive number, got {cell_m!r}")
    blocked = read_movingai_map(map_path)
    entries = read_movingai_scen(scen_path)
    if isinstance(row, bool) or not isinstance(row, (int, np.integer)):
        raise TypeError(f"from_movingai: row must be an integer, got {row!r}")
    if not 0 <= row < len(entries):
        raise MovingAIError(
            f"{scen_path}: row {row} is out of range: the file has {len(entries)} problems "
            f"(0..{len(entries) - 1})"
        )
    e = entries[row]
    h, w = blocked.shape
    if (e.width, e.height) != (w, h):
        raise MovingAIError(
            f"{scen_path}: row {row} is for a {e.width}x{e.height} map ({e.map_name!r}) but "
            f"{map_path} is {w}x{h} (width x height)"
        )
    if Path(e.map_name).name != Path(map_path).name:
        log.warning("%s row %d names map %r, reading %s", scen_path, row, e.map_name, map_path)
    states = []
    for which, (x, y) in (("start", e.start_xy), ("goal", e.goal_xy)):
        if not (0 <= x < w and 0 <= y < h):
            raise MovingAIError(f"{scen_path}: row {row}: {which} cell {(x, y)} is off the map")
        if blocked[y, x]:
            raise MovingAIError(
                f"{scen_path}: row {row}: {which} cell (x={x}, y={y}) is blocked in {map_path}; "
                f"is this the right map?"
            )
        states.append(((x + 0.5) * cell_m, (h - y - 0.5) * cell_m, 0.0, 0.0))
    c = float(cell_m)
    obstacles = tuple(
        polygon_from_rect(c0 * c, (h - r1) * c, c1 * c, (h - r0) * c)
        for r0, c0, r1, c1 in blocked_rectangles(blocked).tolist()
    )
    return Scenario(
        name=f"{Path(map_path).stem}-row{row}",
        workspace=(0.0, 0.0, w * c, h * c),
        start=states[0],
        goal=states[1],
        obstacles=obstacles,
        limits=limits or Limits(),
    )
