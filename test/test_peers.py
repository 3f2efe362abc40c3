"""The peer libraries as evaluation methods: each recovers a known pose on a synthetic radar pair
(skipped with the reason where the package is absent); a missing one is named, never a crash."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_core.evaluation import peers
from direg_core.transforms import apply, invert, rotation_error_deg, se2, translation_error


def _pair(T_prior: np.ndarray) -> ScanPair:
    """Walls and posts seen from two poses 1.7 m / 8 deg apart; ``T_prior`` the GNSS guess."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-30, 30, 400)
    walls = np.c_[x, np.where(rng.random(400) < 0.5, -6, 7) + rng.normal(0, 0.05, 400)]
    world = np.c_[np.vstack([walls, rng.uniform(-30, 30, (120, 2))]), np.zeros(520)]
    T_gt = se2(1.5, -0.8, np.radians(8.0))
    src = apply(invert(T_gt), world) + np.c_[rng.normal(0, 0.03, (520, 2)), np.zeros(520)]
    rcs = np.zeros((520, 1), np.float32)
    s = Scan(points=src, features=rcs, feature_names=("rcs",))
    t = Scan(points=world, features=rcs, feature_names=("rcs",))
    return ScanPair(s, t, T_prior, T_gt, "synthetic")


@pytest.mark.parametrize("name,rte,rre", [("kiss-matcher", 0.5, 1.0), ("small-gicp", 0.05, 0.2)])
def test_each_peer_recovers_a_known_pose(name: str, rte: float, rre: float) -> None:
    why = peers.missing_peer(name)
    if why:
        pytest.skip(f"{name} {why}")
    # small_gicp starts from a prior 1.2 m / 3 deg off; KISS-Matcher searches from none (on this
    # planar scene its answer from other priors varies: 0.2 to 13 m, which the peer table shows)
    off = se2(1.0, 0.7, np.radians(3.0))
    pair = _pair(np.eye(4) if name == "kiss-matcher" else se2(1.5, -0.8, np.radians(8.0)) @ off)
    T, src_c, _ = peers.peer_method(name, DiregConfig())(pair)
    assert pair.T_gt is not None and len(src_c) == 0
    assert translation_error(T, pair.T_gt) < rte and rotation_error_deg(T, pair.T_gt) < rre
    assert T[2, 3] == 0.0 and np.allclose(T[2, :3], [0, 0, 1])  # SE(2) in a 2-D pipeline


def test_a_missing_peer_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(peers.importlib.util, "find_spec", lambda name: None)
    assert "pip install small-gicp" in str(peers.missing_peer("small-gicp"))
    with pytest.raises(DiregInputError, match="--method kiss-matcher: not installed"):
        peers.peer_method("kiss-matcher", DiregConfig())
    with pytest.raises(DiregInputError, match="unknown peer method"):
        peers.missing_peer("teaser")
