"""Ready-made worlds and paths: an office, a degenerate corridor and the seed's trapezoidal platform."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from lidarslam.errors import ScanError
from lidarslam.geometry import SE2
from lidarslam.sim.world import World, box_segments, polygon_segments


def wall_with_doors(
    start: tuple[float, float], end: tuple[float, float], doors: Sequence[tuple[float, float]] = ()
) -> NDArray[np.float64]:
    """A straight wall ``(k, 2, 2)`` from ``start`` to ``end`` with gaps ``(s0, s1)`` metres along it."""
    p0, p1 = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    length = float(np.hypot(*(p1 - p0)))
    u = (p1 - p0) / length
    cuts = [0.0]
    for s0, s1 in sorted(doors):
        if not (0.0 < s0 < s1 < length):
            raise ScanError(f"door ({s0}, {s1}) does not fit in a {length:.2f} m wall")
        cuts += [s0, s1]
    cuts.append(length)
    pieces = [(p0 + a * u, p0 + b * u) for a, b in zip(cuts[0::2], cuts[1::2], strict=True) if b > a]
    return np.asarray(pieces, dtype=np.float64).reshape(-1, 2, 2)


def office() -> World:
    """A 24 x 16 m office floor: a 3 m wide ring corridor around four rooms with doors and furniture.

    Rooms (inner block x 3..21, y 3..13, split at x = 12 and y = 8): lower-left with two doors onto the
    corridor (used by :func:`office_path`) and one into the upper-left room, lower-right, upper-right and
    upper-left each with one door. Pillars stand against the outer walls, boxes in the rooms.
    """
    parts = [
        polygon_segments([(0.0, 0.0), (24.0, 0.0), (24.0, 16.0), (0.0, 16.0)]),  # outer walls
        wall_with_doors((3.0, 3.0), (12.0, 3.0), [(1.4, 2.6), (6.4, 7.6)]),  # lower-left room, 2 doors
        wall_with_doors((12.0, 3.0), (21.0, 3.0)),
        wall_with_doors((21.0, 3.0), (21.0, 13.0), [(2.0, 3.2)]),
        wall_with_doors((21.0, 13.0), (3.0, 13.0), [(3.8, 5.0)]),
        wall_with_doors((3.0, 13.0), (3.0, 3.0), [(2.0, 3.2)]),
        wall_with_doors((3.0, 8.0), (21.0, 8.0), [(4.0, 5.2)]),  # rooms' middle wall, door left rooms
        wall_with_doors((12.0, 3.0), (12.0, 13.0)),
        # pillars against the outer walls, so the corridor constrains motion along it
        box_segments(7.0, 0.25, 0.5, 0.5),
        box_segments(15.5, 0.25, 0.5, 0.5),
        box_segments(23.75, 8.0, 0.5, 0.5),
        box_segments(12.0, 15.75, 0.5, 0.5),
        box_segments(0.25, 6.0, 0.5, 0.5),
        box_segments(19.0, 15.6, 1.6, 0.8),  # a cabinet
        # furniture
        box_segments(7.5, 3.8, 2.0, 0.8),
        box_segments(4.2, 7.2, 1.2, 0.8),
        box_segments(10.8, 7.0, 1.4, 1.0, 0.3),
        box_segments(16.0, 5.5, 1.5, 1.5, 0.4),
        box_segments(13.0, 4.0, 0.8, 0.8),
        box_segments(14.0, 11.0, 2.0, 1.0),
        box_segments(19.5, 9.5, 1.0, 1.6),
        box_segments(6.0, 11.0, 1.2, 1.2, 0.2),
        box_segments(10.5, 12.3, 2.0, 0.6),
    ]
    return World.from_parts(parts, name="office")


# The loop driven by office_path: along the corridor, through the lower-left room and back.
_OFFICE_LOOP = [
    (1.5, 1.5), (5.0, 1.5), (5.0, 5.5), (10.0, 5.5), (10.0, 1.5),
    (22.5, 1.5), (22.5, 14.5), (1.5, 14.5),
]  # fmt: skip


def _rounded_loop(corners: Sequence[tuple[float, float]], radius: float, resolution: float) -> NDArray[np.float64]:
    """Dense points (K, 3) ``x, y, heading`` of a closed polyline whose corners are circular arcs."""
    v = np.asarray(corners, dtype=np.float64)
    n = v.shape[0]
    pieces: list[NDArray[np.float64]] = []
    for i in range(n):
        prev, corner, nxt = v[i - 1], v[i], v[(i + 1) % n]
        d_in = (corner - prev) / np.linalg.norm(corner - prev)
        d_out = (nxt - corner) / np.linalg.norm(nxt - corner)
        h_in, h_out = math.atan2(d_in[1], d_in[0]), math.atan2(d_out[1], d_out[0])
        turn = (h_out - h_in + math.pi) % (2.0 * math.pi) - math.pi
        cut = radius * math.tan(abs(turn) / 2.0)
        a, b = corner - cut * d_in, corner + cut * d_out  # tangent points
        side = 1.0 if turn > 0 else -1.0
        centre = a + side * radius * np.array([-d_in[1], d_in[0]])
        arc_len = radius * abs(turn)
        k = max(2, math.ceil(arc_len / resolution))
        heading = h_in + turn * np.linspace(0.0, 1.0, k, endpoint=False)
        start_ang = math.atan2(a[1] - centre[1], a[0] - centre[0])
        ang = start_ang + (heading - h_in)  # the radius turns with the heading
        pieces.append(np.column_stack((centre[0] + radius * np.cos(ang), centre[1] + radius * np.sin(ang), heading)))
        # the straight from b to the next corner's first tangent point
        nxt2 = v[(i + 2) % n]
        d_next = (nxt2 - nxt) / np.linalg.norm(nxt2 - nxt)
        turn2 = (math.atan2(d_next[1], d_next[0]) - h_out + math.pi) % (2.0 * math.pi) - math.pi
        end = nxt - radius * math.tan(abs(turn2) / 2.0) * d_out
        length = float(np.linalg.norm(end - b))
        k = max(1, math.ceil(length / resolution))
        s = np.linspace(0.0, length, k, endpoint=False)
        pieces.append(np.column_stack((b[0] + s * d_out[0], b[1] + s * d_out[1], np.full(k, h_out))))
    return np.concatenate(pieces, axis=0)


def office_path(n: int, *, step_m: float = 0.2, max_turn_deg: float = 5.0, radius_m: float = 1.2) -> list[SE2]:
    """``n`` poses T_world_base along a smooth closed loop through :func:`office` (about 75 m a lap).

    Consecutive poses are ``step_m`` apart on straights and closer in turns so that none turns more than
    ``max_turn_deg``; beyond one lap the loop repeats (so long paths revisit places).
    """
    if n < 1:
        raise ScanError(f"office_path needs n >= 1, got {n}")
    dense = _rounded_loop(_OFFICE_LOOP, radius_m, resolution=0.005)
    max_turn = math.radians(max_turn_deg)
    poses = [SE2(*dense[0])]
    last = dense[0]
    travelled = 0.0
    i = 0
    while len(poses) < n:
        j = (i + 1) % dense.shape[0]
        travelled += float(np.hypot(dense[j, 0] - dense[i, 0], dense[j, 1] - dense[i, 1]))
        turned = abs((dense[j, 2] - last[2] + math.pi) % (2.0 * math.pi) - math.pi)
        if travelled >= step_m - 1e-6 or turned >= max_turn - 1e-9:
            poses.append(SE2(*dense[j]))
            last, travelled = dense[j], 0.0
        i = j
    return poses


def corridor(length_m: float = 200.0, width_m: float = 2.0) -> World:
    """A long straight corridor along x (centred on the origin): parallel walls at y = +-width/2, closed
    ends beyond any sensor's reach, so scan matching is degenerate along x."""
    hl, hw = 0.5 * length_m, 0.5 * width_m
    return World(polygon_segments([(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]), name="corridor")


# The trapezoidal platform of the seed's real-world experiment: ten edges, 0.765 m to 5.8 m, a 0.845 m step.
PLATFORM_VERTICES = np.array(
    [(0.0, 0.0), (5.8, 0.0), (5.8, 0.765), (5.0, 0.765), (4.2, 2.4), (2.6, 2.4),
     (2.6, 3.245), (1.6, 3.245), (0.9, 2.3), (0.0, 2.3)],
    dtype=np.float64,
)  # fmt: skip

_PLATFORM_ROOM = ((-4.0, -3.5), (10.0, 7.0))


def trapezoid_platform() -> World:
    """The platform (a closed 10-edge polygon, :attr:`World.polygon`, :attr:`World.edge_lengths`) standing
    in a 14 x 10.5 m hall. As in the seed's experiment the robot scans it from outside, from positions
    around it (see :func:`trapezoid_viewpoints`)."""
    (x0, y0), (x1, y1) = _PLATFORM_ROOM
    hall = polygon_segments([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    return World.from_parts(
        [polygon_segments(PLATFORM_VERTICES), hall], name="trapezoid_platform", polygon=PLATFORM_VERTICES
    )


def trapezoid_viewpoints(
    n: int, rng: np.random.Generator, *, min_clearance_m: float = 0.8, max_distance_m: float = 3.0
) -> list[SE2]:
    """``n`` random robot poses around the platform: outside it, ``min_clearance_m`` to ``max_distance_m``
    from its edges, at least 0.5 m from the hall walls, heading uniform in [-pi, pi)."""
    world = trapezoid_platform()
    assert world.polygon is not None
    platform = World(polygon_segments(world.polygon), polygon=world.polygon)
    (x0, y0), (x1, y1) = _PLATFORM_ROOM
    out: list[SE2] = []
    while len(out) < n:
        cand = np.column_stack((rng.uniform(x0 + 0.5, x1 - 0.5, 256), rng.uniform(y0 + 0.5, y1 - 0.5, 256)))
        d = platform.distance_to_walls(cand)
        ok = (d >= min_clearance_m) & (d <= max_distance_m) & ~platform.inside_polygon(cand)
        for x, y in cand[ok][: n - len(out)]:
            out.append(SE2(float(x), float(y), float(rng.uniform(-math.pi, math.pi))))
    return out
