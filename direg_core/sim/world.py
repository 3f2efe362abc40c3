"""A seeded 2-D road world: a city grid, a rural road and a highway, with radar scatterers by class.

Everything is planar (map frame, metres). The world holds what every drive shares: roads, static
scatterers (poles, signs, guardrails, facades, kerbs, trunks, vegetation), walls (line segments
that occlude and reflect) and parking slots. ``drive_scene`` instantiates what changes between
drives: which parking slots hold which car, which vegetation is there, and the moving traffic.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from direg_core.errors import DiregInputError
from direg_core.sim.config import SimConfig, WorldConfig
from direg_core.sim.scene import (
    _SCATTERER_FIELDS,
    DRIVE_ID_BASE,
    RCS_TABLE,
    Cls,
    Road,
    Scatterers,
    Scene,
    Traffic,
    Walls,
    World,
)


def _curvy_road(
    start: np.ndarray, yaw0: float, length: float, min_radius: float, rng: np.random.Generator
) -> np.ndarray:
    """A smooth road: heading = yaw0 + a few random sinusoids, curvature bounded by min_radius."""
    s = np.arange(0.0, length + 1.0, 1.0)
    kappa = np.zeros_like(s)
    for _ in range(3):
        wl = rng.uniform(300.0, 900.0)
        kappa += np.sin(2 * np.pi * s / wl + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.3, 1.0)
    kappa *= (1.0 / min_radius) / max(np.abs(kappa).max(), 1e-9)
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(kappa[1:])])
    yaw -= np.linspace(0.0, yaw[-1] - yaw0, len(s)) * 0.7  # keep the general direction
    xy = start + np.concatenate(
        [[[0.0, 0.0]], np.cumsum(np.stack([np.cos(yaw[1:]), np.sin(yaw[1:])], axis=1), axis=0)]
    )
    return xy


class _Builder:
    """Accumulates scatterers and walls while the world (or a drive's scene) is laid out."""

    def __init__(
        self, rng: np.random.Generator, first_id: int = 0, first_wall: int = 0, first_group: int = 0
    ) -> None:
        self.rng = rng
        self.parts: list[dict[str, np.ndarray]] = []
        self.walls: list[tuple[np.ndarray, np.ndarray, int, bool, bool]] = []
        self.next_id, self.next_wall, self.next_group = first_id, first_wall, first_group
        self.group_p: list[float] = []

    def points(
        self,
        xy: np.ndarray,
        cls: Cls,
        normal: np.ndarray | None = None,
        wall: int = -1,
        group: int = -1,
        p_point: float = 1.0,
        rcs_shift: float = 0.0,
    ) -> None:
        xy = np.atleast_2d(np.asarray(xy, float))
        n = len(xy)
        if n == 0:
            return
        mean, std, aspect = RCS_TABLE[cls]
        nrm = np.zeros((n, 2)) if normal is None else np.broadcast_to(normal, (n, 2))
        self.parts.append(
            dict(
                xy=xy,
                rcs=(mean + rcs_shift + std * self.rng.standard_normal(n)).astype(np.float32),
                cls=np.full(n, int(cls), np.int8),
                normal=np.asarray(nrm, np.float32),
                aspect=np.full(n, aspect if normal is not None else 0.0, np.float32),
                wall=np.full(n, wall, np.int32),
                group=np.full(n, group, np.int32),
                p_point=np.full(n, p_point, np.float32),
                ids=np.arange(self.next_id, self.next_id + n, dtype=np.int64),
            )
        )
        self.next_id += n

    def wall(
        self,
        a: np.ndarray,
        b: np.ndarray,
        occludes: bool = True,
        reflects: bool = True,
        piece: float = 10.0,
    ) -> int:
        """A straight wall from a to b, split into pieces of at most ``piece`` m; its id."""
        wid = self.next_wall
        self.next_wall += 1
        a, b = np.asarray(a, float), np.asarray(b, float)
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / piece)))
        f = np.linspace(0.0, 1.0, k + 1)[:, None]
        p = a + f * (b - a)
        for i in range(k):
            self.walls.append((p[i], p[i + 1], wid, occludes, reflects))
        return wid

    def group(self, p: float) -> int:
        self.group_p.append(p)
        self.next_group += 1
        return self.next_group - 1

    def scatterers(self) -> Scatterers:
        if not self.parts:
            return _empty_scatterers()
        return Scatterers(*(np.concatenate([p[f] for p in self.parts]) for f in _SCATTERER_FIELDS))

    def wall_set(self) -> Walls:
        if not self.walls:
            return Walls(
                np.zeros((0, 2)),
                np.zeros((0, 2)),
                np.zeros(0, np.int32),
                np.zeros(0, bool),
                np.zeros(0, bool),
            )
        a, b, w, o, r = zip(*self.walls)
        return Walls(np.array(a), np.array(b), np.array(w, np.int32), np.array(o), np.array(r))


def _empty_scatterers() -> Scatterers:
    return Scatterers(
        np.zeros((0, 2)),
        np.zeros(0, np.float32),
        np.zeros(0, np.int8),
        np.zeros((0, 2), np.float32),
        np.zeros(0, np.float32),
        np.zeros(0, np.int32),
        np.zeros(0, np.int32),
        np.zeros(0, np.float32),
        np.zeros(0, np.int64),
    )


def _regular(
    s0: float, s1: float, spacing: float, jitter: float, rng: np.random.Generator
) -> np.ndarray:
    """Positions every ``spacing`` from a random phase in [s0, s1], each moved by +-jitter."""
    if s1 <= s0:
        return np.zeros(0)
    s = np.arange(s0 + rng.uniform(0, spacing), s1, spacing)
    return s + rng.uniform(-jitter, jitter, len(s)) if jitter > 0 else s


def _line(
    b: _Builder,
    road: Road,
    s0: float,
    s1: float,
    d: float,
    spacing: float,
    cls: Cls,
    jitter: float = 0.0,
    **kw: Any,
) -> np.ndarray:
    """Scatterers along the road at offset d; returns their arc lengths."""
    s = _regular(s0, s1, spacing, jitter, b.rng)
    if len(s):
        _, _, right = road.frame_at(s)
        b.points(road.at(s, d), cls, normal=right if RCS_TABLE[cls][2] > 0 else None, **kw)
    return s


def _vegetation(b: _Builder, centre: np.ndarray, radius: float, n: int, cfg: WorldConfig) -> None:
    g = b.group(cfg.vegetation_p_cluster)
    r = radius * np.sqrt(b.rng.uniform(0, 1, n))
    a = b.rng.uniform(0, 2 * np.pi, n)
    b.points(
        centre + np.stack([r * np.cos(a), r * np.sin(a)], axis=1),
        Cls.VEGETATION,
        group=g,
        p_point=cfg.vegetation_p_point,
    )


def _building(
    b: _Builder, road: Road, s0: float, s1: float, d: float, cfg: WorldConfig, depth: float = 12.0
) -> None:
    """A building along the road: a facade wall with periodic windows and strong corners."""
    pa, pb = road.at(np.array([s0, s1]), np.array([d, d]))
    _, _, right = road.frame_at(np.array([0.5 * (s0 + s1)]))
    nrm = right[0]
    wid = b.wall(pa, pb)
    f = np.arange(0.25, s1 - s0, 0.5) / (s1 - s0)
    b.points(pa + f[:, None] * (pb - pa), Cls.FACADE, normal=nrm, wall=wid)
    period = cfg.window_period * b.rng.uniform(0.8, 1.2)
    fw = _regular(1.0, s1 - s0 - 1.0, period, 0.0, b.rng) / (s1 - s0)
    back = np.sign(d) * nrm * 0.2  # window frames sit a little behind the facade line
    b.points(pa + fw[:, None] * (pb - pa) + back, Cls.CORNER, normal=nrm, wall=wid, rcs_shift=-5.0)
    b.points(np.stack([pa, pb]), Cls.CORNER, normal=nrm, wall=wid, rcs_shift=4.0)
    # side walls going back from the street, seen through the gaps between buildings
    away = np.sign(d) * nrm * depth
    for p in (pa, pb):
        sid = b.wall(p, p + away)
        fs = np.arange(0.25, depth, 0.5) / depth
        b.points(p + fs[:, None] * away, Cls.FACADE, normal=np.array([-nrm[1], nrm[0]]), wall=sid)


def _city_street(
    b: _Builder, road: Road, cfg: WorldConfig, parking: list[np.ndarray], clear: float = 12.0
) -> None:
    rng = b.rng
    L = road.length
    hw = road.lanes_per_direction * road.lane_width
    kerb = hw + 2.3  # a parking lane outside the carriageway
    s0, s1 = clear, L - clear
    trees = rng.uniform() < 0.5
    for side in (-1.0, 1.0):
        _line(b, road, s0, s1, side * kerb, 1.0, Cls.KERB)
        _line(
            b,
            road,
            s0,
            s1,
            side * (kerb + 0.6),
            cfg.city_pole_spacing,
            Cls.POLE,
            jitter=cfg.city_pole_jitter,
        )
        if trees:
            st = _line(b, road, s0 + 3, s1 - 3, side * (kerb + 1.6), 9.0, Cls.TRUNK, jitter=0.8)
            for c in road.at(st, side * (kerb + 1.6)):
                _vegetation(b, c, 2.5, int(rng.integers(6, 14)), cfg)
        ns = rng.poisson((s1 - s0) / cfg.city_sign_spacing)
        ss = rng.uniform(s0, s1, ns)
        if ns:
            _, tan, _ = road.frame_at(ss)
            b.points(road.at(ss, side * (kerb + 0.4)), Cls.SIGN, normal=tan)
        # street furniture at random places (sign posts, bollards, hydrants, bike stands): weak
        # but stable point targets that make a street recognisable between the regular lamps
        nf = rng.poisson((s1 - s0) / cfg.city_furniture_spacing)
        if nf:
            b.points(
                road.at(rng.uniform(s0, s1, nf), side * (kerb + rng.uniform(0.3, 1.5, nf))),
                Cls.POLE,
                rcs_shift=-6.0,
            )
        if rng.uniform() < 0.75:
            sp = _regular(s0 + 3, s1 - 3, cfg.parking_slot, 0.0, rng)
            _, tan, _ = road.frame_at(sp)
            parking.append(
                np.column_stack([road.at(sp, side * (hw + 1.1)), np.arctan2(tan[:, 1], tan[:, 0])])
            )
        # buildings with gaps
        s = s0
        while s < s1 - 8:
            width = min(rng.uniform(12.0, 40.0), s1 - s)
            setback = kerb + rng.uniform(3.0, 5.0)
            _building(b, road, s, s + width, side * setback, cfg)
            s += width + (rng.uniform(3.0, 10.0) if rng.uniform() < 0.35 else 0.0)


def _rural_road(b: _Builder, road: Road, cfg: WorldConfig) -> None:
    rng = b.rng
    L = road.length
    _line(b, road, 0, L, -4.5, 50.0, Cls.GUARDRAIL_POST)  # delineator posts every 50 m
    _line(b, road, 0, L, 4.5, 50.0, Cls.GUARDRAIL_POST)
    _line(b, road, 0, L, 7.0, 45.0, Cls.POLE, jitter=4.0, rcs_shift=-2.0)  # utility poles
    n_veg = rng.poisson(L / 8.0)
    sv, dv = rng.uniform(0, L, n_veg), rng.choice([-1, 1], n_veg) * rng.uniform(5, 18, n_veg)
    for c in road.at(sv, dv):
        _vegetation(b, c, rng.uniform(1.0, 3.0), int(rng.integers(8, 25)), cfg)
    n_tree = rng.poisson(L / 40.0)
    st, dt = rng.uniform(0, L, n_tree), rng.choice([-1, 1], n_tree) * rng.uniform(6, 15, n_tree)
    for c in road.at(st, dt):
        b.points(c, Cls.TRUNK)
        _vegetation(b, c, 3.0, int(rng.integers(8, 16)), cfg)
    ns = rng.poisson(L / 150.0)
    ss = rng.uniform(0, L, ns)
    if ns:
        _, tan, _ = road.frame_at(ss)
        b.points(road.at(ss, rng.choice([-5.0, 5.0], ns)), Cls.SIGN, normal=tan)
    for _ in range(2):  # guardrail stretches
        g0 = rng.uniform(0, L - 250)
        g1 = g0 + rng.uniform(150, 250)
        side = rng.choice([-1.0, 1.0])
        _guardrail(b, road, g0, g1, side * 5.0, 4.0)
    g0 = rng.uniform(0, L - 300)  # a fence with posts every 3 m
    _line(b, road, g0, g0 + 300, rng.choice([-10.0, 10.0]), 3.0, Cls.GUARDRAIL_POST, rcs_shift=-5.0)
    for _ in range(3):  # isolated farm buildings
        s = rng.uniform(20, L - 40)
        d = rng.choice([-1, 1]) * rng.uniform(20, 40)
        _building(b, road, s, s + rng.uniform(12, 25), d, cfg, depth=10.0)


def _guardrail(b: _Builder, road: Road, s0: float, s1: float, d: float, post: float) -> None:
    _line(b, road, s0, s1, d, 1.0, Cls.GUARDRAIL)
    _line(b, road, s0, s1, d, post, Cls.GUARDRAIL_POST)
    # reflecting but not occluding (the radar sees over most of a rail); piecewise along curves
    ss = np.linspace(s0, s1, max(2, int((s1 - s0) / 10) + 1))
    pts = road.at(ss, np.full(len(ss), d))
    wid = b.next_wall
    b.next_wall += 1
    for p, q in zip(pts[:-1], pts[1:]):
        b.walls.append((p, q, wid, False, True))


def _highway(b: _Builder, road: Road, cfg: WorldConfig) -> None:
    rng = b.rng
    L = road.length
    outer = road.median + road.lanes_per_direction * road.lane_width + 2.5
    g0 = rng.uniform(100, 0.5 * L - 20)
    gaps = [g0, rng.uniform(max(g0 + 40, 0.5 * L), L - 100)]
    bounds = [0.0, gaps[0], gaps[0] + 20, gaps[1], gaps[1] + 20, L]
    for i in range(0, len(bounds), 2):  # outer rails with two 20 m gaps (emergency exits)
        for side in (-1.0, 1.0):
            _guardrail(b, road, bounds[i], bounds[i + 1], side * outer, cfg.guardrail_post_spacing)
    for side in (-0.6, 0.6):  # double median rail
        _guardrail(b, road, 0, L, side, cfg.guardrail_post_spacing)
    _line(b, road, 0, L, 0.0, cfg.highway_pole_spacing, Cls.POLE)  # median lighting
    for side in (-1.0, 1.0):
        _line(b, road, 0, L, side * (outer + 1.0), 100.0, Cls.GUARDRAIL_POST, rcs_shift=2.0)
        ns = rng.poisson(L / 200.0)
        ss = rng.uniform(0, L, ns)
        if ns:
            _, tan, _ = road.frame_at(ss)
            b.points(road.at(ss, np.full(ns, side * (outer + 1.2))), Cls.SIGN, normal=tan)
        n_veg = rng.poisson(L / 25.0)
        sv = rng.uniform(0, L, n_veg)
        for c in road.at(sv, side * rng.uniform(outer + 3, outer + 20, n_veg)):
            _vegetation(b, c, rng.uniform(1.0, 3.0), int(rng.integers(6, 18)), cfg)
    for sg in _regular(100, L - 100, 400.0, 100.0, rng):  # sign gantries: strong legs
        b.points(
            road.at(np.array([sg, sg]), np.array([-(outer + 1.5), outer + 1.5])),
            Cls.POLE,
            rcs_shift=7.0,
        )
    sb = rng.uniform(200, L - 200)  # an overpass: pillars beside and between the carriageways
    b.points(
        road.at(
            np.full(6, sb) + np.array([0, 1, 0, 1, 0, 1]),
            np.array([-outer - 2, -outer - 2, 0, 0, outer + 2, outer + 2]),
        ),
        Cls.POLE,
        rcs_shift=7.0,
    )
    s0 = rng.uniform(0, L - 300)  # a noise barrier on one side
    side = rng.choice([-1.0, 1.0])
    ss = np.arange(s0, s0 + 300, 10.0)
    pts = road.at(ss, np.full(len(ss), side * (outer + 2.0)))
    _, _, right = road.frame_at(ss)
    wid = b.next_wall
    b.next_wall += 1
    for p, q in zip(pts[:-1], pts[1:]):
        b.walls.append((p, q, wid, True, True))
    f = np.arange(0.25, 300, 0.5)
    _, _, rf = road.frame_at(s0 + f)
    b.points(
        road.at(s0 + f, np.full(len(f), side * (outer + 2.0))), Cls.FACADE, normal=rf, wall=wid
    )
    _line(
        b,
        road,
        s0,
        s0 + 300,
        side * (outer + 1.9),
        4.0,
        Cls.GUARDRAIL_POST,
        rcs_shift=4.0,
        wall=wid,
    )


def _intersection(b: _Builder, centre: np.ndarray) -> None:
    """Traffic-light poles at the four corners of a city intersection."""
    off = np.array([[8.5, 8.5], [-8.5, 8.5], [8.5, -8.5], [-8.5, -8.5]])
    b.points(centre + off + b.rng.uniform(-1, 1, (4, 2)), Cls.POLE, rcs_shift=2.0)


def _roads(cfg: WorldConfig, rng: np.random.Generator) -> tuple[list[Road], np.ndarray, list[str]]:
    n, B = cfg.city_grid, cfg.city_block
    nodes: list[np.ndarray] = [np.array([i * B, j * B], float) for j in range(n) for i in range(n)]
    kinds = ["city"] * len(nodes)
    roads: list[Road] = []
    mid = n // 2

    def nid(i: int, j: int) -> int:
        return j * n + i

    for j in range(n):
        for i in range(n):
            if i + 1 < n:  # horizontal streets; the middle row is a 2-lane avenue
                lanes = 2 if j == mid else 1
                roads.append(
                    Road(
                        f"street_h{j}_{i}",
                        "city",
                        nid(i, j),
                        nid(i + 1, j),
                        np.stack([nodes[nid(i, j)], nodes[nid(i + 1, j)]]),
                        lanes,
                        3.25,
                        0.0,
                    )
                )
            if j + 1 < n:
                roads.append(
                    Road(
                        f"street_v{i}_{j}",
                        "city",
                        nid(i, j),
                        nid(i, j + 1),
                        np.stack([nodes[nid(i, j)], nodes[nid(i, j + 1)]]),
                        1,
                        3.25,
                        0.0,
                    )
                )
    junction = nid(n - 1, mid)
    rural = _curvy_road(nodes[junction], 0.0, cfg.rural_length, 150.0, rng)
    nodes.append(rural[-1])
    kinds.append("rural")
    roads.append(Road("rural", "rural", junction, len(nodes) - 1, rural, 1, 3.5, 0.0))
    yaw = float(np.arctan2(*(rural[-1] - rural[-5])[::-1]))
    hw = _curvy_road(rural[-1], yaw, cfg.highway_length, 900.0, rng)
    nodes.append(hw[-1])
    kinds.append("highway")
    roads.append(Road("highway", "highway", len(nodes) - 2, len(nodes) - 1, hw, 2, 3.75, 2.0))
    return roads, np.array(nodes), kinds


def _check(cfg: WorldConfig) -> None:
    # the layout places guardrail stretches, fences, barriers and an overpass along the roads
    for name, value, low in (
        ("city_grid", cfg.city_grid, 2),
        ("city_block", cfg.city_block, 80.0),
        ("rural_length", cfg.rural_length, 400.0),
        ("highway_length", cfg.highway_length, 600.0),
    ):
        if value < low:
            raise DiregInputError(f"sim.world.{name} must be >= {low}, got {value}")
    for name in ("parking_occupancy", "vegetation_p_cluster", "vegetation_p_point"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise DiregInputError(f"sim.world.{name} must lie in [0, 1], got {getattr(cfg, name)}")


def simulate_world(cfg: SimConfig) -> World:
    """The seeded static world: roads, scatterers, walls and parking slots."""
    _check(cfg.world)
    rng = np.random.default_rng([cfg.seed, 1])
    wcfg = cfg.world
    roads, nodes, kinds = _roads(wcfg, rng)
    b = _Builder(rng)
    parking: list[np.ndarray] = []
    for road in roads:
        if road.kind == "city":
            _city_street(b, road, wcfg, parking)
        elif road.kind == "rural":
            _rural_road(b, road, wcfg)
        else:
            _highway(b, road, wcfg)
    for k, kind in enumerate(kinds):
        if kind == "city":
            _intersection(b, nodes[k])
    pk = np.concatenate(parking) if parking else np.zeros((0, 3))
    return World(
        roads=roads,
        nodes=nodes,
        node_kind=kinds,
        static=b.scatterers(),
        walls=b.wall_set(),
        parking_xy=pk[:, :2],
        parking_yaw=pk[:, 2],
        group_p=np.array(b.group_p),
        cfg=wcfg,
        seed=cfg.seed,
    )


def _parked_cars(world: World, b: _Builder) -> None:
    """Fill a random subset of the parking slots with cars of random size and placement."""
    rng, wcfg = b.rng, world.cfg
    occupied = np.flatnonzero(rng.uniform(size=len(world.parking_xy)) < wcfg.parking_occupancy)
    # corners, wheel houses, front/rear centres (strong), side panels (weak, directional)
    for k in occupied:
        yaw = world.parking_yaw[k] + rng.normal(0, np.radians(2.0))
        c, s = np.cos(yaw), np.sin(yaw)
        fwd, left = np.array([c, s]), np.array([-s, c])
        centre = world.parking_xy[k] + fwd * rng.uniform(-0.7, 0.7) + left * rng.normal(0, 0.15)
        hl, hw = rng.uniform(2.0, 2.5), rng.uniform(0.85, 0.95)
        corners = [
            centre + fwd * sx * hl + left * sy * hw
            for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ]
        walls = [b.wall(corners[i], corners[(i + 1) % 4], reflects=False) for i in range(4)]
        # side 0: left (front-left -> rear-left), 1: rear, 2: right, 3: front
        for i in range(4):
            p, q = corners[i], corners[(i + 1) % 4]
            nrm = np.array([-(q - p)[1], (q - p)[0]]) / np.linalg.norm(q - p)
            b.points(p, Cls.PARKED_CAR, wall=walls[i], rcs_shift=2.0)
            f = np.array([0.3, 0.5, 0.7]) if i % 2 == 0 else np.array([0.5])
            b.points(
                p + f[:, None] * (q - p), Cls.PARKED_CAR, normal=nrm, wall=walls[i], rcs_shift=-3.0
            )


def _traffic(world: World, rng: np.random.Generator) -> Traffic:
    cols: dict[str, list[float]] = {k: [] for k in ("road", "s0", "speed", "offset")}
    for r, road in enumerate(world.roads):
        speed = {"city": 11.0, "rural": 18.0, "highway": 28.0}[road.kind]
        for direction in (1.0, -1.0):
            for lane in range(road.lanes_per_direction):
                n = rng.poisson(world.cfg.traffic_per_km_lane * road.length / 1000.0)
                cols["road"] += [r] * n
                cols["s0"] += list(rng.uniform(0, road.length, n))
                cols["speed"] += list(direction * speed * rng.uniform(0.8, 1.15, n))
                cols["offset"] += [direction * road.lane_offset(lane)] * n
    n = len(cols["road"])
    return Traffic(
        road=np.array(cols["road"], int),
        s0=np.array(cols["s0"]),
        speed=np.array(cols["speed"]),
        offset=np.array(cols["offset"]),
        length=rng.uniform(4.0, 5.0, n),
        width=rng.uniform(1.7, 1.9, n),
    )


def drive_scene(world: World, drive: int, seed: int) -> Scene:
    """The scene of one drive: present vegetation, this drive's parked cars, moving traffic."""
    rng = np.random.default_rng([seed, 2, drive])
    st = world.static
    present = rng.uniform(size=len(st)) < st.p_point
    grp_ok = rng.uniform(size=len(world.group_p)) < world.group_p
    present &= (st.group < 0) | grp_ok[np.maximum(st.group, 0)]
    b = _Builder(
        rng,
        first_id=DRIVE_ID_BASE * (drive + 1),
        first_wall=int(world.walls.wall.max(initial=-1)) + 1,
    )
    _parked_cars(world, b)
    sc = Scatterers.concat([st.subset(present), b.scatterers()])
    walls = Walls.concat([world.walls, b.wall_set()])
    reach = 0.5 * float(np.max(np.linalg.norm(walls.b - walls.a, axis=1), initial=0.0))
    return Scene(
        scatterers=sc,
        tree=cKDTree(sc.xy),
        walls=walls,
        wall_tree=cKDTree(0.5 * (walls.a + walls.b)),
        wall_reach=reach,
        traffic=_traffic(world, rng),
        roads=world.roads,
        next_wall_id=b.next_wall,
    )
