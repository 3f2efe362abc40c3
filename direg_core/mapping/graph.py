"""The pose graph of a fleet: one vertex per scan, registration edges and GNSS priors, in SE(2).

Poses are (x, y, yaw) rows of ``T_map_from_sensor``; an edge (i, j) measures the pose of scan j
in scan i's frame (``T_i^-1 T_j``: the registration's ``T_target_from_source`` with target i and
source j), with a 3x3 information matrix over (x, y, yaw) perturbed on the right, as g2o's
``EDGE_SE2`` and GTSAM's ``BetweenFactor<Pose2>`` read it.

g2o text: vertex 0 is the map origin (``FIX 0``); scan k is vertex k + 1; each GNSS fix is an
``EDGE_SE2 0 k+1`` (a prior, since its start is fixed), so any g2o reader gets the whole problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from direg_core.errors import DiregInputError

# gnss_step: a drive's GNSS motion where its consecutive scans did not register (a bridge);
# facing: cross-drive pairs of drives in opposite directions (appended: codes stay stable)
EDGE_KINDS = ("odometry", "cross_drive", "gnss_step", "facing")


def pose2(T: np.ndarray) -> np.ndarray:
    """(..., 3) x, y, yaw of (..., 4, 4) or (..., 3, 3) homogeneous poses."""
    d = T.shape[-1] - 1
    return np.stack([T[..., 0, d], T[..., 1, d], np.arctan2(T[..., 1, 0], T[..., 0, 0])], -1)


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``a ∘ b`` of (..., 3) rows."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap(a[..., 2] + b[..., 2])], -1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose of b in a's frame (``a^-1 ∘ b``) of (..., 3) rows."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], -1)


def right_covariance(cov6: np.ndarray, z: np.ndarray) -> np.ndarray:
    """3x3 covariance over (x, y, yaw) perturbed on the right (in the source frame) of a pose
    ``z`` whose 6x6 covariance (x y z roll pitch yaw) is perturbed on the left (in the target
    frame, as register_node publishes it): ``Ad(z^-1) Σ Ad(z^-1)^T``."""
    cov = np.asarray(cov6, float)[np.ix_([0, 1, 5], [0, 1, 5])]
    inv = between(z, np.zeros(3))  # z^-1
    c, s = np.cos(inv[2]), np.sin(inv[2])
    ad = np.array([[c, -s, inv[1]], [s, c, -inv[0]], [0.0, 0.0, 1.0]])
    return ad @ cov @ ad.T


@dataclass
class PoseGraph:
    """Vertices (n scans) and edges (m); see the module's doc for the conventions."""

    drive_names: list[str]
    drive: np.ndarray  # (n,) codes into drive_names
    index: np.ndarray  # (n,) scan index in its drive
    stamp: np.ndarray  # (n,) ns
    initial: np.ndarray  # (n, 3) starting poses (the GNSS fixes)
    prior: np.ndarray  # (n, 3) GNSS fixes
    prior_information: np.ndarray  # (3, 3), the same for every fix
    edges: np.ndarray  # (m, 2) vertex i (reference), vertex j (measured in i's frame)
    kind: np.ndarray  # (m,) codes into EDGE_KINDS
    z: np.ndarray  # (m, 3)
    information: np.ndarray  # (m, 3, 3)

    def __len__(self) -> int:
        return len(self.drive)

    def of_kind(self, name: str) -> np.ndarray:
        return self.kind == EDGE_KINDS.index(name)


def _upper(info: np.ndarray) -> str:
    return " ".join(f"{info[r, c]:.9g}" for r in range(3) for c in range(r, 3))


def write_g2o(graph: PoseGraph, path: Path) -> Path:
    """The graph as g2o text (module doc); vertex and edge lines in index order."""
    # No comment lines, and FIX last: GTSAM's readG2o (4.3) stops reading edges at the first
    # line it does not know.
    lines = ["VERTEX_SE2 0 0 0 0"]
    lines += [
        f"VERTEX_SE2 {k + 1} {x:.9g} {y:.9g} {t:.9g}" for k, (x, y, t) in enumerate(graph.initial)
    ]
    prior = _upper(graph.prior_information)
    lines += [
        f"EDGE_SE2 0 {k + 1} {x:.9g} {y:.9g} {t:.9g} {prior}"
        for k, (x, y, t) in enumerate(graph.prior)
    ]
    for (i, j), (x, y, t), info in zip(graph.edges, graph.z, graph.information, strict=True):
        lines.append(f"EDGE_SE2 {i + 1} {j + 1} {x:.9g} {y:.9g} {t:.9g} {_upper(info)}")
    lines.append("FIX 0")
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class G2o:
    """What a g2o SE2 file holds: vertex poses by id, edges (i, j), measurements, information."""

    vertices: dict[int, np.ndarray]
    fixed: set[int]
    edges: np.ndarray
    z: np.ndarray
    information: np.ndarray


def read_g2o(path: Path) -> G2o:
    """Read ``VERTEX_SE2`` / ``EDGE_SE2`` / ``FIX`` lines (others are skipped); a malformed line
    is an error naming the file and line."""
    vertices: dict[int, np.ndarray] = {}
    fixed: set[int] = set()
    edges, zs, infos = [], [], []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            if tok[0] == "VERTEX_SE2":
                vertices[int(tok[1])] = np.array([float(v) for v in tok[2:5]])
            elif tok[0] == "FIX":
                fixed.update(int(v) for v in tok[1:])
            elif tok[0] == "EDGE_SE2":
                u = [float(v) for v in tok[6:12]]
                if len(u) != 6:
                    raise ValueError("an EDGE_SE2 needs 6 information entries")
                edges.append((int(tok[1]), int(tok[2])))
                zs.append([float(v) for v in tok[3:6]])
                infos.append([[u[0], u[1], u[2]], [u[1], u[3], u[4]], [u[2], u[4], u[5]]])
        except (ValueError, IndexError) as e:
            raise DiregInputError(f"{path}:{n}: not a g2o SE2 line ({e}): {line[:80]!r}") from e
    return G2o(
        vertices,
        fixed,
        np.asarray(edges, np.int64).reshape(-1, 2),
        np.asarray(zs, float).reshape(-1, 3),
        np.asarray(infos, float).reshape(-1, 3, 3),
    )
