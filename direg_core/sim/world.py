"""A seeded 2-D road world: a city grid, a rural road and a highway, with radar scatterers by class.

Everything is planar (map frame, metres); ``layout.py`` places what stands along each road. The
world holds what every drive shares: roads, static scatterers (poles, signs, guardrails, facades,
kerbs, trunks, vegetation), walls (line segments that occlude and reflect) and parking slots.
``drive_scene`` instantiates what changes between drives: which parking slots hold which car,
which vegetation is there, and the moving traffic.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from direg_core.errors import DiregInputError
from direg_core.sim.config import SimConfig, WorldConfig
from direg_core.sim.layout import Builder, city_street, highway, intersection, rural_road
from direg_core.sim.scene import (
    DRIVE_ID_BASE,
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
    b = Builder(rng)
    parking: list[np.ndarray] = []
    for road in roads:
        if road.kind == "city":
            city_street(b, road, wcfg, parking)
        elif road.kind == "rural":
            rural_road(b, road, wcfg)
        else:
            highway(b, road, wcfg)
    for k, kind in enumerate(kinds):
        if kind == "city":
            intersection(b, nodes[k])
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


def _parked_cars(world: World, b: Builder) -> None:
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
    b = Builder(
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
