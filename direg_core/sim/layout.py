"""What stands along the simulated roads: buildings, kerbs, poles, signs and parking slots on
the city streets, trees, vegetation and a fence by the rural road, guardrails, a noise barrier
and an overpass's pillars on the highway, laid out by a ``Builder`` that ``world.py`` drives."""

from __future__ import annotations

from typing import Any

import numpy as np

from direg_core.sim.config import WorldConfig
from direg_core.sim.scene import (
    _SCATTERER_FIELDS,
    RCS_TABLE,
    Cls,
    Road,
    Scatterers,
    Walls,
)


class Builder:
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
    b: Builder,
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


def _vegetation(b: Builder, centre: np.ndarray, radius: float, n: int, cfg: WorldConfig) -> None:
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
    b: Builder, road: Road, s0: float, s1: float, d: float, cfg: WorldConfig, depth: float = 12.0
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


def city_street(
    b: Builder, road: Road, cfg: WorldConfig, parking: list[np.ndarray], clear: float = 12.0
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


def rural_road(b: Builder, road: Road, cfg: WorldConfig) -> None:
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


def _guardrail(b: Builder, road: Road, s0: float, s1: float, d: float, post: float) -> None:
    _line(b, road, s0, s1, d, 1.0, Cls.GUARDRAIL)
    _line(b, road, s0, s1, d, post, Cls.GUARDRAIL_POST)
    # reflecting but not occluding (the radar sees over most of a rail); piecewise along curves
    ss = np.linspace(s0, s1, max(2, int((s1 - s0) / 10) + 1))
    pts = road.at(ss, np.full(len(ss), d))
    wid = b.next_wall
    b.next_wall += 1
    for p, q in zip(pts[:-1], pts[1:]):
        b.walls.append((p, q, wid, False, True))


def highway(b: Builder, road: Road, cfg: WorldConfig) -> None:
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


def intersection(b: Builder, centre: np.ndarray) -> None:
    """Traffic-light poles at the four corners of a city intersection."""
    off = np.array([[8.5, 8.5], [-8.5, 8.5], [8.5, -8.5], [-8.5, -8.5]])
    b.points(centre + off + b.rng.uniform(-1, 1, (4, 2)), Cls.POLE, rcs_shift=2.0)
