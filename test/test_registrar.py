"""Registrar: one pair in, pose out; the RANSAC prior gate bounds a known prior only; the
forward-backward check; RANSAC on the top-k feature candidates."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.transforms import rotation_error_deg, se2, translation_error
from direg_core.voxelize import Voxels


def _pair_10m_apart() -> tuple[Scan, Scan]:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-30, 30, (300, 2))
    rcs = rng.uniform(-10, 20, (300, 1)).astype(np.float32)
    target = Scan(points=np.column_stack([xy, np.zeros(300)]), features=rcs, feature_names=("rcs",))
    # the source sensor sits 10 m ahead: T_target_from_source is a 10 m shift along x
    source = Scan(points=target.points - [10.0, 0.0, 0.0], features=rcs, feature_names=("rcs",))
    return source, target


def _registrar(gate_m: float, prior_sigma_m: float = 0.0) -> Registrar:
    cfg = DiregConfig()
    cfg.model.encoder_channels, cfg.model.decoder_channels = [4, 8, 8, 8], [8, 8, 8, 8]
    cfg.model.out_channels = 8
    cfg.ransac.iterations, cfg.ransac.max_correction_m = 2000, gate_m
    cfg.ransac.prior_sigma_m = prior_sigma_m
    torch.manual_seed(0)
    return Registrar(cfg, build_model(cfg).eval())


def test_without_a_prior_the_gate_is_off_and_the_search_global():
    source, target = _pair_10m_apart()
    reg = _registrar(gate_m=1.0).register(source, target)  # no prior known
    assert reg.ok
    assert np.allclose(reg.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)
    # so is the position prior, however tight, and for a pair that says its prior is unknown
    tight = _registrar(gate_m=0.0, prior_sigma_m=0.2)
    assert np.allclose(
        tight.register(source, target).T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05
    )
    unknown = ScanPair(source, target, np.eye(4), prior_known=False)
    assert np.allclose(
        tight.register_many([unknown])[0].T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05
    )


def test_a_given_prior_is_bounded_by_the_gate():
    source, target = _pair_10m_apart()
    free = _registrar(gate_m=0.0).register(source, target, np.eye(4))
    assert np.allclose(free.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)
    gated = _registrar(gate_m=1.0).register(source, target, np.eye(4))
    assert np.linalg.norm(gated.T_target_from_source[:2, 3]) < 2.0  # stays near the prior


def test_a_refused_registration_names_only_the_gate_it_failed():
    source, target = _pair_10m_apart()
    registrar = _registrar(gate_m=0.0)
    registrar.cfg.registrar.min_inliers = 10**6  # unreachable; the ratio gate stays at 0
    reg = registrar.register(source, target, np.eye(4))
    assert not reg.ok
    assert "registrar.min_inliers" in reg.reason and "min_inlier_ratio" not in reg.reason


def test_the_cycle_check_agrees_on_a_clean_pair_and_is_off_by_default():
    source, target = _pair_10m_apart()
    registrar = _registrar(gate_m=0.0)
    plain = registrar.register_many([ScanPair(source, target, np.eye(4))])[0]
    assert np.isnan(plain.cycle_error_m) and np.isnan(plain.cycle_error_deg)
    assert 0.0 <= plain.ambiguity <= 1.0  # the 2-D RANSAC reports its best rival pose
    checked = registrar.register_many([ScanPair(source, target, np.eye(4))], check_cycle=True)[0]
    assert checked.cycle_error_m < 0.05 and checked.cycle_error_deg < 0.1
    np.testing.assert_allclose(checked.T_target_from_source, plain.T_target_from_source, atol=1e-9)
    assert set(checked.timings) == {"network", "matching", "solver"}


def test_the_cycle_check_is_skipped_for_poses_an_ambiguity_gate_refuses():
    source, target = _pair_10m_apart()
    rng = np.random.default_rng(1)
    # Noisy returns: some nearest features are wrong, so hypotheses scatter around the pose.
    source = Scan(
        points=source.points + np.c_[rng.normal(0, 0.3, (300, 2)), np.zeros(300)],
        features=source.features + rng.normal(0, 3, (300, 1)).astype(np.float32),
        feature_names=("rcs",),
    )
    registrar = _registrar(gate_m=0.0)
    # Hypotheses a few cm from the chosen one count as rivals here, so the ambiguity is high.
    registrar.cfg.ransac.distinct_m, registrar.cfg.ransac.distinct_deg = 0.02, 0.05
    pair = ScanPair(source, target, np.eye(4))
    a = registrar.register_many([pair])[0].ambiguity
    assert a > 0.5
    refused = registrar.register_many([pair], check_cycle=True, ambiguity_cutoff=a)[0]
    assert np.isnan(refused.cycle_error_m) and refused.ambiguity == a
    passed = registrar.register_many([pair], check_cycle=True, ambiguity_cutoff=a + 0.01)[0]
    assert np.isfinite(passed.cycle_error_m)


def test_the_ambiguity_gate_refuses_a_pose_with_a_rival_by_name():
    source, target = _pair_10m_apart()
    registrar = _registrar(gate_m=0.0)
    pair = ScanPair(source, target, np.eye(4))
    assert registrar.register_many([pair])[0].ok
    registrar.cfg.ransac.distinct_m, registrar.cfg.ransac.distinct_deg = 0.02, 0.05
    registrar.cfg.registrar.max_ambiguity = 0.5
    rng = np.random.default_rng(1)
    noisy = Scan(
        points=source.points + np.c_[rng.normal(0, 0.3, (300, 2)), np.zeros(300)],
        features=source.features + rng.normal(0, 3, (300, 1)).astype(np.float32),
        feature_names=("rcs",),
    )
    reg = registrar.register_many([ScanPair(noisy, target, np.eye(4))])[0]
    assert reg.ambiguity >= 0.5 and not reg.ok and "registrar.max_ambiguity" in reg.reason


def test_the_cycle_check_flags_poses_the_two_directions_disagree_on():
    source, target = _pair_10m_apart()
    rng = np.random.default_rng(1)
    # Unrelated clouds: any pose RANSAC finds is chance, and chance rarely repeats both ways.
    noise = Scan(
        points=np.column_stack([rng.uniform(-30, 30, (300, 2)), np.zeros(300)]),
        features=source.features,
        feature_names=("rcs",),
    )
    checked = _registrar(gate_m=0.0).register_many(
        [ScanPair(noise, target, np.eye(4))], check_cycle=True
    )[0]
    assert checked.cycle_error_m > 1.0 or checked.cycle_error_deg > 2.0


def _voxels(points: np.ndarray) -> Voxels:
    n = len(points)
    return Voxels(
        coords=np.floor(points / 0.5).astype(np.int64),
        points=points,
        features=np.ones((n, 1), np.float32),
        kept=np.arange(n),
        point_to_voxel=np.arange(n),
        voxel_size=0.5,
    )


def test_top_k_candidates_find_the_pose_when_the_nearest_feature_is_a_decoy():
    # Three decoys per source point carry features nearer than its true partner's: the nearest
    # neighbour is wrong everywhere, the true partner is among the first four.
    rng = np.random.default_rng(3)
    n = 200
    P = rng.uniform(-30, 30, (n, 2))
    T = se2(3.0, -1.0, np.radians(5.0))
    f = rng.normal(size=(n, 16))
    f /= np.linalg.norm(f, axis=1, keepdims=True)

    def near(scale: float) -> np.ndarray:
        g = f + scale * rng.normal(size=f.shape) / 4.0
        return g / np.linalg.norm(g, axis=1, keepdims=True)

    Q = np.vstack([P @ T[:2, :2].T + T[:2, 3], rng.uniform(-30, 30, (3 * n, 2))])
    fs = torch.from_numpy(f.astype(np.float32))
    ft = torch.from_numpy(
        np.vstack([near(0.6), near(0.1), near(0.1), near(0.1)]).astype(np.float32)
    )
    sv, tv = _voxels(P), _voxels(Q)
    poses, corr = {}, {}
    for k in (1, 8):
        registrar = _registrar(gate_m=0.0)
        registrar.cfg.matching.top_k = k
        (c,) = registrar._corrections([(sv, tv, fs, ft, True, np.zeros(2))])
        poses[k], corr[k] = c.T, c.correspondences
    assert translation_error(poses[1], T) > 1.0
    assert translation_error(poses[8], T) < 0.1 and rotation_error_deg(poses[8], T) < 0.1
    # what the metrics see is the nearest neighbour of each source voxel, whatever k is
    assert corr[1].shape == corr[8].shape == (n, 2)
    np.testing.assert_array_equal(corr[1], corr[8])


def test_the_source_sensor_is_the_position_priors_anchor_and_no_prior_turns_it_off(monkeypatch):
    """The source is voxelised in the prior frame, so RANSAC measures the prior's correction at
    the prior's translation (forward) and at the target's origin (the backward solve); without a
    prior the position prior is off like the gate."""
    import direg_core.registrar as registrar_module

    seen: list[tuple[float, np.ndarray]] = []
    real = registrar_module.solve_many

    def recording(problems, dim, threshold, cfg, device="cpu"):
        seen.extend((cfg.prior_sigma_m, np.asarray(anchor)) for _, _, anchor in problems)
        return real(problems, dim, threshold, cfg, device)

    monkeypatch.setattr(registrar_module, "solve_many", recording)
    source, target = _pair_10m_apart()
    reg = _registrar(gate_m=0.0, prior_sigma_m=4.0)
    prior = se2(9.0, 0.5, 0.02)
    pair = ScanPair(source, target, prior)
    reg.register_many([pair], check_cycle=True)
    (s_fwd, a_fwd), (s_back, a_back) = seen
    assert s_fwd == s_back == 4.0
    np.testing.assert_allclose(a_fwd, prior[:2, 3])
    np.testing.assert_allclose(a_back, [0.0, 0.0])
    seen.clear()
    reg.register(source, target)  # no prior known
    assert seen[0][0] == 0.0


def _stream(n: int) -> list[Scan]:
    """``n`` scans of one static scene, the sensor 2 m further along x each time."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(-30, 30, (300, 2))
    rcs = rng.uniform(-10, 20, (300, 1)).astype(np.float32)
    world = np.column_stack([xy, np.zeros(300)])
    return [
        Scan(points=world - [2.0 * k, 0.0, 0.0], features=rcs, feature_names=("rcs",))
        for k in range(n)
    ]


def test_a_scans_voxels_are_its_own_whatever_the_prior():
    from direg_core.transforms import apply
    from direg_core.voxelize import voxelize_pair, voxelize_scan

    source, target = _pair_10m_apart()
    cfg = DiregConfig().voxel
    own = voxelize_scan(source, cfg)
    for prior in (np.eye(4), se2(10.0, 0.0, 0.0), se2(9.0, 1.0, 0.3)):
        sv, tv = voxelize_pair(ScanPair(source, target, prior), cfg, "own")
        assert np.array_equal(sv.coords, own.coords) and np.array_equal(sv.features, own.features)
        assert np.allclose(sv.points, apply(prior, source.points[own.kept])[:, :2])
        assert np.array_equal(tv.coords, voxelize_scan(target, cfg).coords)
    # the paper's: the source voxelised after the prior
    prior = se2(9.0, 1.0, 0.3)
    sv, _ = voxelize_pair(ScanPair(source, target, prior), cfg, "prior")
    after = voxelize_scan(source, cfg, prior)
    assert np.array_equal(sv.coords, after.coords) and np.array_equal(sv.points, after.points)
    assert not np.array_equal(sv.coords, own.coords)


def test_a_stream_computes_each_scans_features_once(forwarded: list[int]):
    scans = _stream(4)
    plain = _registrar(gate_m=0.0)
    cached = Registrar(plain.cfg, plain.model, cached_scans=2)
    prior = se2(2.0, 0.0, 0.0)  # T_prev_from_cur: the sensor moved 2 m along x
    for k in range(1, 4):
        a = cached.register(scans[k], scans[k - 1], prior)
        b = plain.register(scans[k], scans[k - 1], prior)
        assert a.ok and np.allclose(a.T_target_from_source, b.T_target_from_source, atol=1e-6)
    # plain: two clouds a pair; cached: both for the first pair, then only the new scan
    assert forwarded == [2, 2, 1, 2, 1, 2]
    # a new model forgets the old features; a model in train mode (BatchNorm on batch statistics,
    # weights that change) never uses them
    cached.set_model(plain.model)
    forwarded.clear()
    cached.register(scans[3], scans[2], prior)
    assert forwarded == [2]
    cached.model.train()
    forwarded.clear()
    cached.register(scans[3], scans[2], prior)
    cached.register(scans[3], scans[2], prior)
    assert forwarded == [2, 2]
    plain.model.eval()


def test_a_stream_checks_each_scan_once_and_still_refuses_a_bad_one(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The cloud checks of ``register`` run once per scan in a stream (a cached scan passed them
    when it entered the cache), and a new scan that fails them is still refused."""
    import direg_core.registrar as registrar_module

    calls: list[int] = []
    real = registrar_module.dimension_mismatch

    def counting(points: np.ndarray, *args: object) -> str | None:
        calls.append(len(points))
        return real(points, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(registrar_module, "dimension_mismatch", counting)
    scans = _stream(4)
    plain = _registrar(gate_m=0.0)
    cached = Registrar(plain.cfg, plain.model, cached_scans=2)
    prior = se2(2.0, 0.0, 0.0)
    for k in range(1, 4):
        cached.register(scans[k], scans[k - 1], prior)
    assert len(calls) == 4  # both scans of the first pair, then only the new one
    volumetric = replace(scans[3], points=scans[3].points * np.array([1.0, 1.0, 0.0]))
    volumetric.points[:, 2] = np.linspace(-50.0, 50.0, len(volumetric.points))
    with pytest.raises(DiregInputError, match="3-D"):
        cached.register(volumetric, scans[3], prior)


def test_turned_views_turn_what_the_network_sees_not_where_the_points_are():
    from direg_core.transforms import apply
    from direg_core.voxelize import rotated_source_views, voxelize_pair, voxelize_scan

    source, target = _pair_10m_apart()
    cfg = DiregConfig().voxel
    prior = se2(9.0, 1.0, 0.3)
    pair = ScanPair(source, target, prior)
    assert rotated_source_views(pair, cfg, "own", 1) == []
    for frame, base in (("own", np.eye(4)), ("prior", prior)):
        views = rotated_source_views(pair, cfg, frame, 4)
        assert len(views) == 3
        unturned, _ = voxelize_pair(pair, cfg, frame)
        for j, view in enumerate(views, start=1):
            turned = voxelize_scan(source, cfg, base @ se2(0.0, 0.0, np.pi / 2 * j))
            assert np.array_equal(view.coords, turned.coords)
            assert not np.array_equal(view.coords, unturned.coords)
            # the points stay where the prior puts the unturned source
            np.testing.assert_allclose(view.points, apply(prior, source.points[view.kept])[:, :2])


def _solved(T: np.ndarray, inliers: int, ok: bool = True):
    from direg_core.registrar import _Correction
    from direg_core.solvers import SolverResult

    result = SolverResult(T, np.zeros(0, bool), 0.0, 0, 1, ok=ok)
    return _Correction(
        T if ok else np.eye(4), np.zeros((0, 2), np.int64), result, 0.0, 0.0
    ), inliers


def _agreed_all(reg: Registrar, views: list) -> list[int]:
    from direg_core.views import agreed_views

    poses, ok = [v.T for v, _ in views], [v.result.ok for v, _ in views]
    return agreed_views(poses, ok, [n for _, n in views], reg.cfg.registrar)


def _agreed(reg: Registrar, views: list) -> int:
    return _agreed_all(reg, views)[0]


def test_the_pose_most_views_agree_on_wins_then_the_most_inliers():
    reg = _registrar(gate_m=0.0)
    truth, slide = se2(1.0, 0.0, 0.01), se2(5.0, 0.0, 0.01)
    near = truth @ se2(0.2, 0.0, np.radians(0.5))  # within 0.5 m and 1 deg of the truth
    # two views agree on the truth; the slide has more inliers in the one view that found it
    assert _agreed(reg, [_solved(slide, 40), _solved(truth, 20), _solved(near, 15)]) == 1
    # no two agree: the most inliers
    assert _agreed(reg, [_solved(truth, 20), _solved(slide, 40), _solved(se2(9, 0, 0), 5)]) == 1
    # failed views (identity, no inliers) never agree with each other or win
    failed = [_solved(np.eye(4), 0, ok=False), _solved(np.eye(4), 0, ok=False)]
    assert _agreed(reg, [*failed, _solved(slide, 3)]) == 2
    assert _agreed(reg, failed) == 0
    reg.cfg.registrar.view_agreement_m = 0.1  # the near pose no longer agrees: most inliers
    assert _agreed(reg, [_solved(slide, 40), _solved(truth, 20), _solved(near, 15)]) == 0


def test_the_kept_pose_is_the_inlier_weighted_mean_of_the_agreeing_views():
    from direg_core.registrar import _Correction
    from direg_core.transforms import mean_pose

    reg = _registrar(gate_m=0.0)
    truth, slide = se2(1.0, 0.0, 0.01), se2(5.0, 0.0, 0.01)
    near = truth @ se2(0.3, 0.0, np.radians(0.6))
    views = [_solved(slide, 40), _solved(near, 10), _solved(truth, 30)]
    # the truth and the near pose agree with each other (same support): either stands first
    assert sorted(_agreed_all(reg, views)) == [1, 2]
    # each view's voxels: one point whose inliers the fake counts stand for
    vox = _voxels(np.zeros((1, 2)))
    jobs = [(None, vox, vox, torch.zeros(1), torch.zeros(1))]
    sources = [[(vox, torch.zeros(1)) for _ in views]]
    counts = iter([n for _, n in views])
    reg._inliers = lambda *_: np.ones(next(counts), bool)  # type: ignore[method-assign]
    (kept,) = reg._choose_views(jobs, sources, iter(v for v, _ in views))  # type: ignore[arg-type]
    expected = mean_pose([truth, near], [30, 10])
    np.testing.assert_allclose(kept.T, expected, atol=1e-12)
    # the mean lies between the two, a quarter of the way from the truth (weights 3 : 1)
    np.testing.assert_allclose(kept.T[:2, 3], (3 * truth[:2, 3] + near[:2, 3]) / 4)
    yaw = np.degrees(np.arctan2(kept.T[1, 0], kept.T[0, 0]))
    assert abs(yaw - np.degrees(0.01) - 0.15) < 1e-4  # the chordal mean: near the angles' mean
    assert isinstance(kept, _Correction) and kept.result is views[1][0].result
    assert kept.disagreeing == 1  # the slide


def test_a_cached_scans_turned_views_are_computed_once_for_all_its_pairs(
    forwarded: list[int],
):
    """A fleet's odometry makes a scan the source of several pairs: with a scan cache its turned
    views (registrar.views, the own source frame) are voxelised and forwarded once."""
    source, target = _pair_10m_apart()
    other = replace(target, points=target.points + [0.5, 0.0, 0.0])
    reg = _registrar(gate_m=0.0)
    reg.cfg.registrar.views = 3
    prior = se2(9.5, 0.3, 0.0)
    plain = [reg.register(source, t, prior) for t in (target, other)]  # no cache
    assert forwarded == [4, 4]
    cached = Registrar(reg.cfg, reg.model, cached_scans=3)
    forwarded.clear()
    both = cached.register_many([ScanPair(source, t, prior) for t in (target, other)])
    assert forwarded == [5]  # source, two targets, the source's two turned views
    forwarded.clear()
    again = cached.register(source, target, prior)
    assert forwarded == []  # every cloud of that pair is cached, the turned views too
    for a, b in zip([*plain, plain[0]], [*both, again]):
        np.testing.assert_allclose(a.T_target_from_source, b.T_target_from_source, atol=1e-6)
    assert cached.cfg.registrar.source_frame == "own"  # "prior": a view per pair, none cached


def test_turned_views_register_a_pair_with_one_forward_and_the_teacher_sees_one_view(
    forwarded: list[int],
):
    from direg_core.config import teacher_config
    from direg_core.config_io import with_overrides
    from direg_core.errors import ConfigError

    source, target = _pair_10m_apart()
    reg = _registrar(gate_m=0.0)
    reg.cfg.registrar.views = 3
    out = reg.register(source, target, se2(9.5, 0.3, 0.0))
    assert out.ok and np.allclose(out.T_target_from_source[:2, 3], [10.0, 0.0], atol=0.05)
    assert forwarded == [4]  # source, target and two turned sources in one batch
    assert out.source_voxels is not None and len(out.correspondences) == len(out.source_voxels)
    assert teacher_config(reg.cfg).registrar.views == 1  # train.teacher_views, not views
    reg.cfg.train.teacher_views = 3
    assert teacher_config(reg.cfg).registrar.views == 3
    with pytest.raises(ConfigError, match="registrar.views must be >= 1"):
        with_overrides(DiregConfig(), {"registrar.views": 0})
    with pytest.raises(ConfigError, match="train.teacher_views must be >= 1"):
        with_overrides(DiregConfig(), {"train.teacher_views": 0})
    with pytest.raises(ConfigError, match="train.label_max_disagreeing_views must be >= 0"):
        with_overrides(DiregConfig(), {"train.label_max_disagreeing_views": -1})
