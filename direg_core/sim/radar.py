"""The radar's detection model: one scan of a forward-looking automotive radar in a scene.

Per scan: scatterers within range and field of view -> occlusion by walls (nearest-first per
azimuth bin) -> aspect-dependent RCS with scan-to-scan fluctuation -> detection probability from
the radar equation's SNR -> mirror ghosts, ground clutter and false alarms -> one detection per
range/azimuth resolution cell -> range/azimuth noise growing with range -> radial velocity from
ego and target motion -> the ego-motion-compensated Doppler check that drops moving targets.
All steps are vectorised over the scan's candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg_core.sim.config import RadarConfig
from direg_core.sim.scene import DRIVE_ID_BASE, RCS_TABLE, Cls, Scene

# Scattering centres on a moving vehicle, in its frame, as fractions of (length/2, width/2).
_VEHICLE_POINTS = np.array([[-1, 1], [-1, -1], [-1, 0], [1, 1], [1, -1], [0, 1], [0, -1]], float)
_TRAFFIC_ID_BASE = 1000 * DRIVE_ID_BASE
_OCCLUSION_TOLERANCE = 0.35  # m: points this far behind the first wall in a bin still show


@dataclass
class Detections:
    """One scan's detections in the sensor frame, with what produced each (for tests/benches).

    ``source`` is the id of the scatterer that produced a detection (-1: clutter, false alarm
    or ghost); ``cls`` its class (a ``Cls``); ``moving`` whether the Doppler check flags it.
    """

    xy: np.ndarray  # (N, 2) float64, sensor frame
    rcs: np.ndarray  # (N,) float32, dBsm as measured
    v_r: np.ndarray  # (N,) float32, m/s, positive = moving away
    cls: np.ndarray  # (N,) int8
    source: np.ndarray  # (N,) int64
    snr: np.ndarray  # (N,) float32, dB
    moving: np.ndarray  # (N,) bool

    def __len__(self) -> int:
        return len(self.xy)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _occlusion(
    A: np.ndarray, B: np.ndarray, wall: np.ndarray, half_fov: float, bin_w: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Per azimuth bin: nearest wall range r1, its wall id g1, nearest range r2 of any other wall.

    ``A``, ``B`` are wall endpoints in the sensor frame. Keeping the second wall lets a point
    on a wall be tested against the walls in front of it and not against its own wall (a
    straight wall seen at grazing incidence would otherwise hide itself at bin resolution).
    """
    span = half_fov + bin_w
    nb = int(np.ceil(2 * span / bin_w))
    r1, r2 = np.full(nb, np.inf), np.full(nb, np.inf)
    g1 = np.full(nb, -2, np.int64)
    x_min = 0.05
    keep = (A[:, 0] > x_min) | (B[:, 0] > x_min)
    A, B, wall = A[keep].copy(), B[keep].copy(), wall[keep]
    if len(A) == 0:
        return r1, g1, r2, span
    for P, Q in ((A, B), (B, A)):  # clip to the half-plane in front of the sensor
        bad = P[:, 0] <= x_min
        f = (x_min - Q[bad, 0]) / (P[bad, 0] - Q[bad, 0])
        P[bad] = Q[bad] + f[:, None] * (P[bad] - Q[bad])
    aa, ab = np.arctan2(A[:, 1], A[:, 0]), np.arctan2(B[:, 1], B[:, 0])
    lo = np.clip(np.floor((np.minimum(aa, ab) + span) / bin_w), 0, nb - 1).astype(np.int64)
    hi = np.clip(np.floor((np.maximum(aa, ab) + span) / bin_w), 0, nb - 1).astype(np.int64)
    counts = hi - lo + 1
    seg = np.repeat(np.arange(len(A)), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)
    bins = lo[seg] + np.arange(len(seg)) - first
    az = (bins + 0.5) * bin_w - span
    u = np.stack([np.cos(az), np.sin(az)], axis=1)
    P, D = A[seg], B[seg] - A[seg]
    den = _cross(u, D)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = _cross(P, D) / den
        lam = _cross(P, u) / den
    ok = np.isfinite(mu) & (mu > 0) & (lam >= -1e-6) & (lam <= 1 + 1e-6)
    bins, mu, wl = bins[ok], mu[ok], wall[seg[ok]]
    if len(bins) == 0:
        return r1, g1, r2, span
    order = np.lexsort((mu, bins))
    bins, mu, wl = bins[order], mu[order], wl[order]
    ub, fi = np.unique(bins, return_index=True)
    r1[ub], g1[ub] = mu[fi], wl[fi]
    other = wl != g1[bins]
    if other.any():
        ub2, fi2 = np.unique(bins[other], return_index=True)
        r2[ub2] = mu[other][fi2]
    return r1, g1, r2, span


def _visible(
    r: np.ndarray, az: np.ndarray, wall: np.ndarray, occ: tuple, bin_w: float
) -> np.ndarray:
    r1, g1, r2, span = occ
    b = np.clip(np.floor((az + span) / bin_w).astype(np.int64), 0, len(r1) - 1)
    limit = np.where(wall == g1[b], r2[b], r1[b])
    return r <= limit + _OCCLUSION_TOLERANCE


def _traffic_candidates(
    scene: Scene,
    t: float,
    origin: np.ndarray,
    R: np.ndarray,
    ego_speed: float,
    reach: float,
    rng: np.random.Generator,
) -> dict | None:
    """Scattering centres, velocities, ids and box walls of the vehicles near the sensor."""
    tr = scene.traffic
    if len(tr) == 0:
        return None
    centre, heading, vel = tr.poses_at(scene.roads, t)
    loc = (centre - origin) @ R
    # traffic does not see the ego car: drop vehicles that would overlap it or tailgate in its
    # lane closer than a 1.5 s gap (they would hide the whole field of view)
    in_lane = (
        (np.abs(loc[:, 1]) < 2.2) & (loc[:, 0] > -9.0) & (loc[:, 0] < max(10.0, 1.5 * ego_speed))
    )
    near = np.flatnonzero((np.linalg.norm(loc, axis=1) < reach + 3.0) & ~in_lane)
    if len(near) == 0:
        return None
    c, h, v = centre[near], heading[near], vel[near]
    left = np.stack([-h[:, 1], h[:, 0]], axis=1)
    hl, hw = 0.5 * tr.length[near], 0.5 * tr.width[near]
    k = len(_VEHICLE_POINTS)
    fx = _VEHICLE_POINTS[None, :, 0] * hl[:, None]
    fy = _VEHICLE_POINTS[None, :, 1] * hw[:, None]
    pts = c[:, None] + fx[..., None] * h[:, None] + fy[..., None] * left[:, None]
    mean, std, _ = RCS_TABLE[Cls.TRAFFIC]
    corners = np.stack(
        [
            c + sx * hl[:, None] * h + sy * hw[:, None] * left
            for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ],
        axis=1,
    )
    wall_ids = scene.next_wall_id + near[:, None] * 4 + np.arange(4)[None]
    # each scattering centre belongs to the box side it sits on (rear / front / left / right)
    side = np.array([1, 1, 1, 3, 3, 0, 2])
    return dict(
        xy=pts.reshape(-1, 2),
        vel=np.repeat(v, k, axis=0),
        rcs=(mean + std * rng.standard_normal(len(near) * k)).astype(np.float32),
        ids=(_TRAFFIC_ID_BASE + near[:, None] * k + np.arange(k)[None]).reshape(-1),
        wall=wall_ids[:, side].reshape(-1),
        wall_a=corners.reshape(-1, 2),
        wall_b=np.roll(corners, -1, axis=1).reshape(-1, 2),
        wall_id=wall_ids.reshape(-1),
    )


def simulate_scan(
    scene: Scene,
    t: float,
    pose: np.ndarray,
    v_sensor: np.ndarray,
    cfg: RadarConfig,
    rng: np.random.Generator,
) -> Detections:
    """Detections of one scan at time ``t`` (s) from the sensor pose (x, y, yaw) in the map.

    ``v_sensor`` is the sensor's velocity (2,) in the map frame (ego motion, including the
    lever arm of the mount in turns), from which the Doppler of static targets follows.
    """
    x, y, yaw = (float(v) for v in pose)
    origin = np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    half_fov = np.radians(cfg.fov_deg) / 2
    bin_w = np.radians(cfg.occlusion_bin_deg)
    sc = scene.scatterers

    idx = np.asarray(scene.tree.query_ball_point(origin, cfg.max_range), dtype=np.int64)
    xy, rcs, cls, ids = sc.xy[idx], sc.rcs[idx], sc.cls[idx], sc.ids[idx]
    normal, aspect, wall = sc.normal[idx], sc.aspect[idx], sc.wall[idx].astype(np.int64)
    vel = np.zeros((len(idx), 2))
    widx = np.asarray(
        scene.wall_tree.query_ball_point(origin, cfg.max_range + scene.wall_reach), dtype=np.int64
    )
    W = scene.walls
    occl = widx[W.occludes[widx]]
    wa, wb, wid = W.a[occl], W.b[occl], W.wall[occl].astype(np.int64)
    trf = _traffic_candidates(
        scene, t, origin, R, float(np.linalg.norm(v_sensor)), cfg.max_range, rng
    )
    if trf is not None:
        n = len(trf["xy"])
        xy = np.concatenate([xy, trf["xy"]])
        rcs = np.concatenate([rcs, trf["rcs"]])
        cls = np.concatenate([cls, np.full(n, int(Cls.TRAFFIC), np.int8)])
        ids = np.concatenate([ids, trf["ids"]])
        normal = np.concatenate([normal, np.zeros((n, 2), np.float32)])
        aspect = np.concatenate([aspect, np.zeros(n, np.float32)])
        wall = np.concatenate([wall, trf["wall"]])
        vel = np.concatenate([vel, trf["vel"]])
        wa, wb = np.concatenate([wa, trf["wall_a"]]), np.concatenate([wb, trf["wall_b"]])
        wid = np.concatenate([wid, trf["wall_id"]])

    rel = xy - origin
    loc = rel @ R  # R^T (p - o), row-wise
    r = np.hypot(loc[:, 0], loc[:, 1])
    az = np.arctan2(loc[:, 1], loc[:, 0])
    keep = (r > cfg.min_range) & (r < cfg.max_range) & (np.abs(az) < half_fov)
    occ = _occlusion((wa - origin) @ R, (wb - origin) @ R, wid, half_fov, bin_w)
    keep[keep] = _visible(r[keep], az[keep], wall[keep], occ, bin_w)
    r, az, rel = r[keep], az[keep], rel[keep]
    rcs, cls, ids, vel = rcs[keep], cls[keep], ids[keep], vel[keep]
    normal, aspect = normal[keep], aspect[keep]

    # aspect: flat surfaces return mostly near normal incidence (floor: 25 dB below the peak)
    u_map = rel / r[:, None]
    cos_inc = np.abs(np.sum(normal * u_map, axis=1))
    with np.errstate(divide="ignore"):
        loss = np.maximum(10.0 * aspect * np.log10(np.maximum(cos_inc, 1e-12)), -25.0)
    rcs_eff = rcs + np.where(aspect > 0, loss, 0.0)
    rcs_meas = rcs_eff + cfg.rcs_fluctuation_db * rng.standard_normal(len(r))
    snr = rcs_meas + cfg.snr_at_1m_db - 40.0 * np.log10(r)
    pd = 1.0 / (1.0 + np.exp(-(snr - cfg.detection_threshold_db) / cfg.detection_softness_db))
    det = rng.uniform(size=len(r)) < pd
    r, az, snr, rcs_meas = r[det], az[det], snr[det], rcs_meas[det]
    cls, ids, vel = cls[det], ids[det], vel[det]
    static = np.linalg.norm(vel, axis=1) == 0

    parts = [
        dict(
            r=r,
            az=az,
            snr=snr,
            rcs=rcs_meas,
            cls=cls,
            src=ids,
            vel=vel,
            random_doppler=np.zeros(len(r), bool),
        )
    ]
    ghosts = _ghosts(
        origin, R, r[static], az[static], snr[static], rcs_meas[static], scene, widx, cfg, rng
    )
    if ghosts is not None:
        parts.append(ghosts)
    parts.append(_clutter(occ, cfg, bin_w, rng))
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    # one detection per range / azimuth cell (angular cells widen off boresight as 1/cos)
    rc = np.floor(d["r"] / cfg.range_resolution).astype(np.int64)
    uc = np.floor(np.sin(d["az"]) / np.sin(np.radians(cfg.azimuth_resolution_deg))).astype(np.int64)
    key = rc * 4096 + uc
    order = np.lexsort((-d["snr"], key))
    _, first = np.unique(key[order], return_index=True)
    sel = order[first]
    if len(sel) > cfg.max_detections:  # the sensor reports its strongest detections only
        sel = sel[np.argsort(-d["snr"][sel])[: cfg.max_detections]]
    d = {k: v[sel] for k, v in d.items()}

    n = len(d["r"])
    grow = 1.0 + d["r"] / cfg.noise_range_scale
    r_m = d["r"] + cfg.range_noise * grow * rng.standard_normal(n)
    az_m = d["az"] + (
        np.radians(cfg.azimuth_noise_deg)
        * grow
        / np.maximum(np.cos(d["az"]), 0.5)
        * rng.standard_normal(n)
    )
    u_true = np.stack([np.cos(d["az"]), np.sin(d["az"])], axis=1) @ R.T
    u_meas = np.stack([np.cos(az_m), np.sin(az_m)], axis=1) @ R.T
    v_r = (
        -(u_true @ v_sensor)
        + np.sum(d["vel"] * u_true, axis=1)
        + cfg.velocity_noise * rng.standard_normal(n)
    )
    v_r = np.where(d["random_doppler"], rng.uniform(-40.0, 40.0, n), v_r)
    # ego-motion compensation with the car's own (slightly wrong) speed estimate
    v_est = v_sensor * (
        1.0 + 0.005 * rng.standard_normal()
    ) + cfg.ego_speed_noise * rng.standard_normal(2)
    moving = np.abs(v_r + u_meas @ v_est) > cfg.doppler_threshold
    keep = np.ones(n, bool) if cfg.keep_moving else ~moving
    xy_s = np.stack([r_m * np.cos(az_m), r_m * np.sin(az_m)], axis=1)
    return Detections(
        xy=xy_s[keep],
        rcs=d["rcs"][keep].astype(np.float32),
        v_r=v_r[keep].astype(np.float32),
        cls=d["cls"][keep].astype(np.int8),
        source=d["src"][keep].astype(np.int64),
        snr=d["snr"][keep].astype(np.float32),
        moving=moving[keep],
    )


def _ghosts(
    origin: np.ndarray,
    R: np.ndarray,
    r: np.ndarray,
    az: np.ndarray,
    snr: np.ndarray,
    rcs: np.ndarray,
    scene: Scene,
    widx: np.ndarray,
    cfg: RadarConfig,
    rng: np.random.Generator,
) -> dict | None:
    """Mirror ghosts: a strong static target seen via a reflecting wall or rail.

    For a planar reflector the ghost sits at the target's mirror image, a virtual static point
    (so it passes the Doppler check), but only where the specular point lies on the wall.
    """
    strong = np.flatnonzero(
        (snr > cfg.detection_threshold_db + 8.0)
        & (rng.uniform(size=len(r)) < cfg.ghost_probability)
    )
    W = scene.walls
    refl = widx[W.reflects[widx]]
    if len(strong) == 0 or len(refl) == 0:
        return None
    loc = np.stack([r[strong] * np.cos(az[strong]), r[strong] * np.sin(az[strong])], axis=1)
    tgt = loc @ R.T + origin  # (G, 2) map
    A, B = W.a[refl], W.b[refl]
    D = B - A
    n = np.stack([-D[:, 1], D[:, 0]], axis=1) / np.linalg.norm(D, axis=1, keepdims=True)
    dt = np.sum((tgt[:, None] - A[None]) * n[None], axis=2)  # (G, Q) signed distances
    do = np.sum((origin - A) * n, axis=1)[None]
    ghost = tgt[:, None] - 2 * dt[..., None] * n[None]
    # specular point: where the line sensor -> ghost crosses the wall's line
    f = do / (do - (-dt))
    q = origin + f[..., None] * (ghost - origin)
    lam = np.sum((q - A[None]) * D[None], axis=2) / np.sum(D * D, axis=1)[None]
    valid = (np.sign(dt) == np.sign(do)) & (np.abs(dt) > 0.5) & (lam >= 0) & (lam <= 1)
    g_idx, q_idx = np.nonzero(valid)
    if len(g_idx) == 0:
        return None
    pick = rng.permutation(len(g_idx))
    _, first = np.unique(g_idx[pick], return_index=True)
    g_idx, q_idx = g_idx[pick][first], q_idx[pick][first]
    gl = (ghost[g_idx, q_idx] - origin) @ R
    rg, ag = np.hypot(gl[:, 0], gl[:, 1]), np.arctan2(gl[:, 1], gl[:, 0])
    ok = (rg < cfg.max_range) & (np.abs(ag) < np.radians(cfg.fov_deg) / 2)
    loss = rng.uniform(6.0, 14.0, len(rg))  # reflection loss of the extra bounce
    rg, ag, loss, g_idx = rg[ok], ag[ok], loss[ok], g_idx[ok]
    rcs_g = rcs[strong][g_idx] - loss
    snr_g = rcs_g + cfg.snr_at_1m_db - 40.0 * np.log10(rg)
    det = snr_g > cfg.detection_threshold_db
    m = int(det.sum())
    return dict(
        r=rg[det],
        az=ag[det],
        snr=snr_g[det],
        rcs=rcs_g[det],
        cls=np.full(m, int(Cls.GHOST), np.int8),
        src=np.full(m, -1, np.int64),
        vel=np.zeros((m, 2)),
        random_doppler=np.zeros(m, bool),
    )


def _clutter(occ: tuple, cfg: RadarConfig, bin_w: float, rng: np.random.Generator) -> dict:
    """Ground clutter (static, random places, mostly near) and thermal false alarms.

    Both sit just above the detection threshold; their RCS follows from their range. False
    alarms have random Doppler, so the static check removes most of them.
    """
    half_fov = np.radians(cfg.fov_deg) / 2
    ng, nf = rng.poisson(cfg.ground_clutter), rng.poisson(cfg.false_alarms)
    rg = cfg.min_range + 1.0 + rng.exponential(cfg.ground_clutter_range, ng)
    rf = rng.uniform(1.0, cfg.max_range, nf)
    r = np.concatenate([rg, rf])
    az = rng.uniform(-half_fov, half_fov, ng + nf)
    # clutter comes from the ground in front of the first wall
    ok = (r < cfg.max_range) & _visible(r, az, np.full(len(r), -1), occ, bin_w)
    snr = cfg.detection_threshold_db + rng.exponential(2.0, ng + nf)
    rcs = snr - cfg.snr_at_1m_db + 40.0 * np.log10(r)
    cls = np.concatenate([np.full(ng, int(Cls.GROUND_CLUTTER)), np.full(nf, int(Cls.FALSE_ALARM))])
    rand = np.concatenate([np.zeros(ng, bool), np.ones(nf, bool)])
    return dict(
        r=r[ok],
        az=az[ok],
        snr=snr[ok],
        rcs=rcs[ok],
        cls=cls[ok].astype(np.int8),
        src=np.full(int(ok.sum()), -1, np.int64),
        vel=np.zeros((int(ok.sum()), 2)),
        random_doppler=rand[ok],
    )
