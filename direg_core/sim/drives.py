"""Fleet drives: routes through the world, lanes, speed profiles, poses and radar scans.

Drives alternate direction (city -> rural -> highway and back), take different random ways through
the city grid (no U-turns), keep to a lane of their own choice with lane changes on multi-lane
roads, and follow a speed profile bounded by road speed, lateral acceleration in turns and red
lights. The ground-truth pose of each scan is exact; the coarse pose carries GNSS error.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from direg_core.cloud import Scan
from direg_core.sim.config import FleetConfig, SimConfig
from direg_core.sim.gnss import gnss_errors
from direg_core.sim.radar import Detections, simulate_scan
from direg_core.sim.scene import World
from direg_core.sim.world import drive_scene
from direg_core.transforms import se2

FEATURE_NAMES = ("rcs", "v_r")
SENSOR_FRAME = "radar"
_DS = 0.5  # m, path sampling
_A_LAT, _A_ACC, _A_DEC = 2.0, 1.5, 2.5  # m/s^2: comfortable driving limits


@dataclass
class Path:
    """A drive's planar path sampled every ~0.5 m: arc length, position, heading, curvature."""

    s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    kappa: np.ndarray
    v_limit: np.ndarray
    stops: list[tuple[float, float]]  # (arc length, dwell s)


@dataclass
class SimDrive:
    """One simulated drive: its scans plus what made them (for tests, benches and plots).

    ``base_gt`` / ``base_coarse`` are (K, 3) base_link poses (x, y, yaw) in the map at the scans;
    ``detections`` the radar's per-scan detection labels (class, source scatterer).
    """

    name: str
    car: int
    route: list[str]
    scans: list[Scan]
    detections: list[Detections]
    t: np.ndarray
    base_gt: np.ndarray
    base_coarse: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    T_base_from_radar: np.ndarray
    epoch_ns: int


def _no_uturn_path(
    world: World, start: int, prev_edge: int | None, goal: int, weight: np.ndarray
) -> list[tuple[int, bool]]:
    """Cheapest (edge, forward) sequence from start to goal that never turns back on an edge."""
    first = -1 if prev_edge is None else prev_edge
    heap: list[tuple[float, int, int, tuple]] = [(0.0, start, first, ())]
    seen: set[tuple[int, int]] = set()
    while heap:
        cost, node, prev, path = heapq.heappop(heap)
        if node == goal and path:
            return list(path)
        if (node, prev) in seen:
            continue
        seen.add((node, prev))
        for e in world.edges_of(node):
            if e == prev:
                continue
            road = world.roads[e]
            fwd = road.node_a == node
            nxt = road.node_b if fwd else road.node_a
            heapq.heappush(heap, (cost + weight[e], nxt, e, path + ((e, fwd),)))
    raise RuntimeError(f"no route from node {start} to node {goal}")


def _random_walk(
    world: World,
    node: int,
    prev_edge: int | None,
    steps: int,
    city_only: bool,
    rng: np.random.Generator,
) -> list[tuple[int, bool]]:
    out: list[tuple[int, bool]] = []
    for _ in range(steps):
        opts = [
            e
            for e in world.edges_of(node)
            if e != prev_edge and (not city_only or world.roads[e].kind == "city")
        ]
        e = int(rng.choice(opts))
        road = world.roads[e]
        fwd = road.node_a == node
        out.append((e, fwd))
        node, prev_edge = (road.node_b if fwd else road.node_a), e
    return out


def plan_route(world: World, drive: int, rng: np.random.Generator) -> list[tuple[int, bool]]:
    """A route: even drives city -> rural -> highway, odd drives the reverse."""
    names = {r.name: i for i, r in enumerate(world.roads)}
    rural, hw = names["rural"], names["highway"]
    junction = world.roads[rural].node_a
    city_nodes = [k for k, kind in enumerate(world.node_kind) if kind == "city" and k != junction]
    weight = np.array([r.length for r in world.roads]) * rng.uniform(1.0, 1.6, len(world.roads))
    weight[[rural, hw]] = 1e9  # the city part of a route stays in the city
    if drive % 2 == 0:
        walk = _random_walk(
            world, int(rng.choice(city_nodes)), None, int(rng.integers(1, 4)), True, rng
        )
        last_e, last_f = walk[-1]
        end = world.roads[last_e].node_b if last_f else world.roads[last_e].node_a
        city = walk + (
            _no_uturn_path(world, end, last_e, junction, weight) if end != junction else []
        )
        return city + [(rural, True), (hw, True)]
    walk = _random_walk(world, junction, rural, int(rng.integers(3, 6)), True, rng)
    return [(hw, False), (rural, False)] + walk


def build_path(
    world: World, route: list[tuple[int, bool]], fcfg: FleetConfig, rng: np.random.Generator
) -> Path:
    """The route's driven path: lanes, lane changes, rounded corners, speed limits and stops."""
    pts: list[np.ndarray]
    d_target: list[np.ndarray]
    pts, d_target, v_road, node_s = [], [], [], []
    factor = rng.uniform(1 - fcfg.speed_variation, 1 + fcfg.speed_variation)
    speeds = {"city": fcfg.speed_city, "rural": fcfg.speed_rural, "highway": fcfg.speed_highway}
    s_acc = 0.0
    for e, fwd in route:
        road = world.roads[e]
        line, sl = (
            (road.centerline, road.s)
            if fwd
            else (road.centerline[::-1], road.length - road.s[::-1])
        )
        n = max(2, int(road.length / _DS) + 1)
        u = np.linspace(0, road.length, n)
        seg = np.stack([np.interp(u, sl, line[:, 0]), np.interp(u, sl, line[:, 1])], axis=1)
        lane = int(rng.integers(road.lanes_per_direction))
        lanes = np.full(n, lane)
        if road.lanes_per_direction > 1:
            n_changes = rng.poisson(fcfg.lane_changes_per_km * road.length / 1e3)
            for sc in np.sort(rng.uniform(0, road.length, n_changes)):
                lane = int(rng.choice([k for k in range(road.lanes_per_direction) if k != lane]))
                lanes[u >= sc] = lane
        pts.append(seg if not pts else seg[1:])
        offs = road.median + (lanes + 0.5) * road.lane_width
        d_target.append(offs if len(d_target) == 0 else offs[1:])
        v_road.append(np.full(len(pts[-1]), speeds[road.kind] * factor))
        node_s.append((s_acc, world.node_kind[road.node_a if fwd else road.node_b]))
        s_acc += road.length
    P0 = np.concatenate(pts)
    d = gaussian_filter1d(np.concatenate(d_target).astype(float), 25.0 / _DS, mode="nearest")
    P = gaussian_filter1d(P0, 6.0 / _DS, axis=0, mode="nearest")  # rounded corners
    g = np.gradient(P, axis=0)
    t = g / np.linalg.norm(g, axis=1, keepdims=True)
    P = P + d[:, None] * np.stack([t[:, 1], -t[:, 0]], axis=1)  # keep right
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    g = np.gradient(P, axis=0)
    yaw = np.unwrap(np.arctan2(g[:, 1], g[:, 0]))
    kappa = gaussian_filter1d(np.gradient(yaw) / np.maximum(np.gradient(s), 1e-6), 4.0)
    wobble = 1.0 + 0.05 * gaussian_filter1d(rng.standard_normal(len(s)), 200.0 / _DS) * np.sqrt(
        200.0 / _DS
    )
    v_lim = np.minimum(
        np.concatenate(v_road) * wobble, np.sqrt(_A_LAT / np.maximum(np.abs(kappa), 1e-6))
    )
    stops = []
    frac = s[-1] / max(s_acc, 1e-9)  # corners cut by the smoothing shorten the path a little
    for sn, kind in node_s[1:]:
        if kind == "city" and rng.uniform() < fcfg.stop_probability:
            lo, hi = fcfg.stop_duration  # [min, max], checked by config_checks.validate
            stops.append((max(0.0, sn * frac - 12.0), rng.uniform(lo, hi)))
    return Path(s=s, xy=P, yaw=yaw, kappa=kappa, v_limit=v_lim, stops=stops)


def speed_profile(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, s, v) samples of the drive: limits, stops, then acceleration / braking limits."""
    v = path.v_limit.copy()
    stop_idx = {int(np.searchsorted(path.s, ss)): dwell for ss, dwell in path.stops}
    for i in stop_idx:
        v[min(i, len(v) - 1)] = 0.0
    ds = np.diff(path.s)
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * _A_ACC * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * _A_DEC * ds[i]))
    dt = ds / np.maximum(0.5 * (v[1:] + v[:-1]), 0.2)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    shift = np.zeros(len(t))
    for i, dwell in sorted(stop_idx.items()):  # hold still at a red light
        shift[i + 1 :] += dwell
    t = t + shift
    extra_t = [t[i] + dwell for i, dwell in stop_idx.items() if i + 1 < len(t)]
    extra_s = [path.s[i] for i in stop_idx if i + 1 < len(t)]
    T, S, V = (
        np.concatenate([t, extra_t]),
        np.concatenate([path.s, extra_s]),
        np.concatenate([v, np.zeros(len(extra_t))]),
    )
    order = np.argsort(T, kind="stable")
    return T[order], S[order], V[order]


def _mount(seed: int, car: int, fcfg: FleetConfig) -> np.ndarray:
    """T_base_from_radar of a car: front bumper, a little off-centre, a small yaw (calibrated)."""
    rng = np.random.default_rng([seed, 6, car])
    return se2(
        fcfg.mount_x + rng.uniform(-fcfg.mount_jitter, fcfg.mount_jitter),
        rng.uniform(-0.3, 0.3),
        np.radians(rng.uniform(-1.0, 1.0)),
    )


def simulate_drive(cfg: SimConfig, world: World, drive: int) -> SimDrive:
    """One drive of the fleet: route, trajectory, GNSS, and the radar scans kept for storage."""
    fcfg = cfg.fleet
    rng = np.random.default_rng([cfg.seed, 3, drive])
    car = drive % max(1, fcfg.num_cars)
    route = plan_route(world, drive, rng)
    path = build_path(world, route, fcfg, rng)
    T, S, V = speed_profile(path)
    dt_scan = fcfg.record_every / cfg.radar.rate_hz
    t = np.arange(rng.uniform(0, dt_scan), T[-1], dt_scan)
    s = np.interp(t, T, S)
    speed = np.interp(t, T, V)
    x, y = np.interp(s, path.s, path.xy[:, 0]), np.interp(s, path.s, path.xy[:, 1])
    yaw = np.interp(s, path.s, path.yaw)
    yaw_rate = np.interp(s, path.s, path.kappa) * speed
    base_gt = np.stack([x, y, yaw], axis=1)
    base_coarse = base_gt + gnss_errors(t, cfg.gnss, np.random.default_rng([cfg.seed, 5, drive]))

    T_br = _mount(cfg.seed, car, fcfg)
    scene = drive_scene(world, drive, cfg.seed)
    radar_rng = np.random.default_rng([cfg.seed, 4, drive])
    epoch_ns = int((fcfg.start_epoch_s + drive * 90_000.0) * 1e9)  # a day and an hour apart
    name = f"drive_{drive:02d}_car{car}"
    m = T_br[:2, 3]
    myaw = float(np.arctan2(T_br[1, 0], T_br[0, 0]))
    scans, dets = [], []
    for k in range(len(t)):
        c, sn = np.cos(yaw[k]), np.sin(yaw[k])
        lever = np.array([c * m[0] - sn * m[1], sn * m[0] + c * m[1]])
        pose = np.array([x[k] + lever[0], y[k] + lever[1], yaw[k] + myaw])
        v_s = speed[k] * np.array([c, sn]) + yaw_rate[k] * np.array([-lever[1], lever[0]])
        det = simulate_scan(scene, float(t[k]), pose, v_s, cfg.radar, radar_rng)
        pts = np.zeros((len(det), 3))
        pts[:, :2] = det.xy
        scans.append(
            Scan(
                points=pts,
                features=np.stack([det.rcs, det.v_r], axis=1),
                feature_names=FEATURE_NAMES,
                stamp_ns=epoch_ns + int(round(t[k] * 1e9)),
                frame_id=SENSOR_FRAME,
                T_map_from_sensor_coarse=se2(*base_coarse[k]) @ T_br,
                T_map_from_sensor_gt=se2(*base_gt[k]) @ T_br,
                drive=name,
                index=k,
            )
        )
        dets.append(det)
    route_names = [world.roads[e].name + ("" if f else " (reverse)") for e, f in route]
    return SimDrive(
        name=name,
        car=car,
        route=route_names,
        scans=scans,
        detections=dets,
        t=t,
        base_gt=base_gt,
        base_coarse=base_coarse,
        speed=speed,
        yaw_rate=yaw_rate,
        T_base_from_radar=T_br,
        epoch_ns=epoch_ns,
    )


def simulate_fleet(cfg: SimConfig, world: World) -> list[SimDrive]:
    """All drives of the fleet (``cfg.fleet.num_drives``), deterministic in ``cfg.seed``."""
    return [simulate_drive(cfg, world, i) for i in range(cfg.fleet.num_drives)]


def simulate_drives(cfg: SimConfig, world: World) -> list[list[Scan]]:
    """The scans of every drive, in time order: coarse (GNSS) and GT poses filled."""
    return [d.scans for d in simulate_fleet(cfg, world)]
