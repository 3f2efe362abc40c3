"""What a simulated world and one drive's scene are made of: scatterer classes and their RCS,
roads, scatterers, walls, the world, moving traffic and the per-drive scene (types only; built by
``direg_core.sim.world``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree

from direg_core.sim.config import WorldConfig


class Cls(IntEnum):
    """Scatterer / detection classes (also the colours of the world plot)."""

    POLE = 0
    SIGN = 1
    GUARDRAIL = 2
    GUARDRAIL_POST = 3
    FACADE = 4
    CORNER = 5  # building corners, window frames: dihedral reflectors
    PARKED_CAR = 6
    KERB = 7
    VEGETATION = 8
    TRUNK = 9
    TRAFFIC = 10
    GROUND_CLUTTER = 11
    FALSE_ALARM = 12
    GHOST = 13


# Mean and spread (dBsm) of each class's RCS at 77 GHz, and how strongly it depends on the
# incidence angle (exponent of |cos| in power: flat walls are near-specular, poles isotropic).
# Values follow the usual automotive-radar orders of magnitude: a car ~10 dBsm, a pole 5-10,
# a sign plate strong but directional, vegetation and kerbs -10 to -15 per scattering centre.
RCS_TABLE: dict[Cls, tuple[float, float, float]] = {
    Cls.POLE: (8.0, 3.0, 0.0),
    Cls.SIGN: (12.0, 4.0, 2.0),
    Cls.GUARDRAIL: (-6.0, 2.0, 1.0),
    Cls.GUARDRAIL_POST: (1.0, 2.0, 0.0),
    Cls.FACADE: (-2.0, 3.0, 6.0),
    Cls.CORNER: (8.0, 4.0, 1.0),
    Cls.PARKED_CAR: (4.0, 3.0, 0.0),
    Cls.KERB: (-14.0, 3.0, 2.0),
    Cls.VEGETATION: (-12.0, 4.0, 0.0),
    Cls.TRUNK: (0.0, 3.0, 0.0),
    Cls.TRAFFIC: (8.0, 3.0, 0.0),
}

# Ids of drive-specific scatterers (parked cars, traffic) start here, so that a static world
# scatterer keeps one id across all drives (the oracle in the difficulty bench relies on it).
DRIVE_ID_BASE = 10_000_000


def resample_polyline(poly: np.ndarray, step: float) -> np.ndarray:
    """Polyline resampled at (about) uniform arc-length ``step``."""
    poly = np.asarray(poly, float)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    poly, s = poly[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, poly[:, 0]), np.interp(u, s, poly[:, 1])], axis=1)


@dataclass
class Road:
    """A road between two nodes: centreline polyline from node a to node b, sampled at 1 m."""

    name: str
    kind: str  # 'city', 'rural' or 'highway'
    node_a: int
    node_b: int
    centerline: np.ndarray  # (K, 2)
    lanes_per_direction: int
    lane_width: float
    median: float  # distance from the centreline to the innermost lane edge
    s: np.ndarray = field(init=False)
    tangent: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.centerline = resample_polyline(self.centerline, 1.0)
        seg = np.linalg.norm(np.diff(self.centerline, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        g = np.gradient(self.centerline, axis=0)
        self.tangent = g / np.linalg.norm(g, axis=1, keepdims=True)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def lane_offset(self, lane: int) -> float:
        """Lateral offset (to the right of the travel direction) of a lane's centre; 0 = inner."""
        return self.median + (lane + 0.5) * self.lane_width

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline points, unit tangents and right normals at arc lengths ``s``."""
        s = np.clip(s, 0.0, self.length)
        p = np.stack(
            [
                np.interp(s, self.s, self.centerline[:, 0]),
                np.interp(s, self.s, self.centerline[:, 1]),
            ],
            axis=1,
        )
        t = np.stack(
            [np.interp(s, self.s, self.tangent[:, 0]), np.interp(s, self.s, self.tangent[:, 1])],
            axis=1,
        )
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        right = np.stack([t[:, 1], -t[:, 0]], axis=1)
        return p, t, right

    def at(self, s: np.ndarray, d: np.ndarray | float) -> np.ndarray:
        """Points at arc lengths ``s`` and lateral offsets ``d`` (positive = right of a->b)."""
        p, _, right = self.frame_at(np.asarray(s, float))
        return p + right * np.asarray(d, float).reshape(-1, 1)


@dataclass
class Scatterers:
    """Point scatterers: position, mean RCS, class, surface normal (0 = isotropic) and grouping.

    ``wall`` is the id of the wall a point lies on (-1 none), so the occlusion test does not let
    a wall hide its own points. ``group`` / ``p_point`` give the chance of being there in a drive.
    """

    xy: np.ndarray
    rcs: np.ndarray
    cls: np.ndarray
    normal: np.ndarray
    aspect: np.ndarray
    wall: np.ndarray
    group: np.ndarray
    p_point: np.ndarray
    ids: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, mask: np.ndarray) -> Scatterers:
        return Scatterers(*(getattr(self, f)[mask] for f in _SCATTERER_FIELDS))

    @staticmethod
    def concat(parts: list[Scatterers]) -> Scatterers:
        return Scatterers(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in _SCATTERER_FIELDS)
        )


_SCATTERER_FIELDS = ("xy", "rcs", "cls", "normal", "aspect", "wall", "group", "p_point", "ids")


@dataclass
class Walls:
    """Line segments (a, b) that occlude (facades, car bodies) and/or reflect (also guardrails)."""

    a: np.ndarray  # (Q, 2)
    b: np.ndarray  # (Q, 2)
    wall: np.ndarray  # (Q,) wall id, shared with the scatterers on it
    occludes: np.ndarray  # (Q,) bool
    reflects: np.ndarray  # (Q,) bool

    def __len__(self) -> int:
        return len(self.a)

    @staticmethod
    def concat(parts: list[Walls]) -> Walls:
        return Walls(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("a", "b", "wall", "occludes", "reflects")
            )
        )


@dataclass
class World:
    """Roads, the static scatterers and walls every drive shares, and the parking slots."""

    roads: list[Road]
    nodes: np.ndarray  # (num_nodes, 2)
    node_kind: list[str]
    static: Scatterers
    walls: Walls
    parking_xy: np.ndarray  # (P, 2) slot centres
    parking_yaw: np.ndarray  # (P,)
    group_p: np.ndarray  # (G,) presence probability per group (vegetation clusters)
    cfg: WorldConfig
    seed: int

    def edges_of(self, node: int) -> list[int]:
        """Indices of the roads touching a node."""
        return [i for i, r in enumerate(self.roads) if node in (r.node_a, r.node_b)]

    @property
    def length(self) -> float:
        """Total road length (m)."""
        return float(sum(r.length for r in self.roads))


@dataclass
class Traffic:
    """Moving vehicles that follow one lane of one road each, wrapping round at its ends."""

    road: np.ndarray  # (V,) road index
    s0: np.ndarray  # (V,) arc length at t = 0
    speed: np.ndarray  # (V,) signed speed along the road (negative = b -> a)
    offset: np.ndarray  # (V,) lateral offset from the centreline (+ right of a -> b)
    length: np.ndarray
    width: np.ndarray

    def __len__(self) -> int:
        return len(self.road)

    def poses_at(self, roads: list[Road], t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (V, 2), unit headings (V, 2) and velocities (V, 2) at time t (s)."""
        V = len(self)
        centre, heading = np.zeros((V, 2)), np.zeros((V, 2))
        for r in np.unique(self.road):
            m = self.road == r
            L = roads[r].length
            s = np.mod(self.s0[m] + self.speed[m] * t, L)
            p, tan, right = roads[r].frame_at(s)
            centre[m] = p + right * self.offset[m, None]
            heading[m] = tan * np.sign(self.speed[m])[:, None]
        return centre, heading, heading * np.abs(self.speed)[:, None]


@dataclass
class Scene:
    """What one drive's radar can see: the world's static part plus this drive's changes."""

    scatterers: Scatterers
    tree: cKDTree
    walls: Walls
    wall_tree: cKDTree
    wall_reach: float  # half the longest wall piece: the wall tree's query margin
    traffic: Traffic
    roads: list[Road]
    next_wall_id: int
