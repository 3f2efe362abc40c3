"""The trainer: every mode learns on tiny synthetic pairs, no GT outside `supervised`, resume and
Ctrl-C continue bit-identically, logs / checkpoints / budget behave."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import load_config
from direg_core.errors import CheckpointError, DiregInputError
from direg_core.training.checkpoint import load_checkpoint, load_model_for_inference
from direg_core.training.logging import StepStats
from direg_core.training.trainer import Trainer
from direg_core.transforms import apply, invert, se2


class TinyNet(nn.Module):
    """Stand-in descriptor: a per-voxel MLP with BatchNorm (fast; EMA has buffers to average)."""

    def __init__(self, c_in: int = 1, out: int = 16) -> None:
        super().__init__()
        self.lin1, self.bn, self.lin2 = nn.Linear(c_in, 16), nn.BatchNorm1d(16), nn.Linear(16, out)

    def forward(self, x) -> torch.Tensor:
        return F.normalize(self.lin2(torch.relu(self.bn(self.lin1(x.feats)))), dim=1)


class NoPeekPair(ScanPair):
    """A pair whose ground truth must never be read."""

    @property
    def T_gt(self):  # type: ignore[override]
        raise AssertionError("T_gt was read outside the supervised baseline")

    @T_gt.setter
    def T_gt(self, value) -> None:
        pass


def _world(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-10, 60, 500)
    walls = np.stack([x, np.where(rng.random(500) < 0.5, -6.0, 7.0) + rng.normal(0, 0.05, 500)], 1)
    posts = rng.uniform([-10, -15], [60, 15], (150, 2))
    pts = np.vstack([walls, posts])
    return np.hstack([pts, np.zeros((len(pts), 1))]), rng.uniform(0, 30, len(pts))


def _pairs(n: int, seed: int, cls: type = ScanPair) -> list[ScanPair]:
    world, rcs = _world()
    rng = np.random.default_rng(seed)

    def scan(T_map: np.ndarray) -> Scan:
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - T_map[:2, 3], axis=1) < 22)
        idx = rng.choice(near, min(len(near), 160), replace=False)
        pts = (
            apply(invert(T_map), world[idx])
            + np.c_[rng.normal(0, 0.03, (len(idx), 2)), np.zeros(len(idx))]
        )
        return Scan(
            points=pts,
            features=(rcs[idx] + rng.normal(0, 1, len(idx)))[:, None].astype(np.float32),
            feature_names=("rcs",),
        )

    out = []
    for k in range(n):
        Ts = se2(4.0 * k, 0.0, rng.normal(0, 0.1))
        Tt = se2(4.0 * k + rng.uniform(-3, 3), 2.0, rng.normal(0, 0.1))
        T_gt = invert(Tt) @ Ts
        out.append(cls(scan(Ts), scan(Tt), se2(0.4, -0.3, 0.04) @ T_gt, T_gt, f"p{k}"))
    return out


def _cfg(mode: str = "direg", **train) -> DiregConfig:
    # The paper's trainer (one batch per step, every label, no rivals, no overlap): the unit tests
    # below switch each departure on where they test it.
    cfg = load_config("paper")
    cfg.ransac.iterations = 200
    t = cfg.train
    t.mode, t.batch_size, t.max_steps, t.val_pairs = mode, 2, 4, 2
    t.val_every_steps, t.checkpoint_every_steps, t.num_pos_per_batch, t.num_neg_per_batch = (
        2,
        2,
        128,
        64,
    )
    t.sgp_every_epochs, t.sgp_min_fitness = 1, 0.0
    for k, v in train.items():
        setattr(t, k, v)
    return cfg


def _trainer(cfg: DiregConfig, out: Path, pairs=None, val=None, **kw) -> Trainer:
    torch.manual_seed(0)
    kw.setdefault("model", TinyNet())
    return Trainer(
        cfg,
        pairs if pairs is not None else _pairs(6, 1),
        val if val is not None else _pairs(2, 2),
        out,
        **kw,
    )


def _state(m: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in m.state_dict().items()}


@pytest.mark.parametrize("mode", ["direg", "shared", "teacher_aug", "sgp"])
def test_unsupervised_modes_learn_without_reading_gt(mode: str, tmp_path: Path) -> None:
    tr = _trainer(
        _cfg(mode, max_steps=2), tmp_path, _pairs(4, 1, NoPeekPair), _pairs(2, 2, NoPeekPair)
    )
    s0, t0 = _state(tr.student), _state(tr.teacher)
    res = tr.fit(progress=False)
    assert res.steps == 2 and res.stopped_by == "steps"
    s1, t1 = _state(tr.student), _state(tr.teacher)
    assert any(not torch.equal(s0[k], s1[k]) for k in s0)
    if mode in ("direg", "teacher_aug"):
        # EMA teacher: moved, but only part of the way.
        assert tr.teacher is not tr.student
        assert any(not torch.equal(t0[k], t1[k]) for k in t0)
        assert any(not torch.equal(s1[k], t1[k]) for k in t0 if t1[k].is_floating_point())
    else:
        assert tr.teacher is tr.student
    kinds = {r["kind"] for r in tr.log.read()}
    assert {"train", "val"} <= kinds and (mode != "sgp" or "labels" in kinds)


def test_supervised_uses_gt_and_demands_it(tmp_path: Path) -> None:
    pairs = _pairs(4, 1)
    tr = _trainer(_cfg("supervised", max_steps=2), tmp_path, pairs)
    idx = np.array([0, 3])
    students = [tr.train_data.student_pair(i, np.random.default_rng(0)) for i in idx]
    labels = tr.labelling.labels(idx, students, StepStats(), tr.registrar)
    for lab, i in zip(labels, idx):
        np.testing.assert_array_equal(lab.T_target_from_source, pairs[i].T_gt)
    s0 = _state(tr.student)
    tr.fit(progress=False)
    assert any(not torch.equal(s0[k], v) for k, v in tr.student.state_dict().items())
    no_gt = _pairs(4, 1)
    no_gt[2].T_gt = None
    with pytest.raises(DiregInputError, match="supervised needs T_gt.*p2"):
        _trainer(_cfg("supervised"), tmp_path / "x", no_gt)
    _trainer(_cfg("direg"), tmp_path / "y", no_gt).fit(progress=False, until_step=1)


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict[str, dict[str, torch.Tensor]]:
    """Four direg steps in one go (6 pairs, batch 2: an epoch boundary and a validation inside)."""
    tr = _trainer(_cfg(), tmp_path_factory.mktemp("straight"))
    res = tr.fit(progress=False)
    assert res.steps == 4
    return {
        "student": _state(tr.student),
        "teacher": _state(tr.teacher),
        "momentum": {str(k): v["momentum_buffer"].clone() for k, v in tr.optimizer.state.items()},
    }


def _assert_same_run(tr: Trainer, straight: dict) -> None:
    for part, m in (("student", tr.student), ("teacher", tr.teacher)):
        for k, v in m.state_dict().items():
            assert torch.equal(v, straight[part][k]), f"{part}.{k} differs"
    for k, v in tr.optimizer.state.items():
        assert torch.equal(v["momentum_buffer"], straight["momentum"][str(k)])


def test_resume_continues_bit_identically(straight, tmp_path: Path) -> None:
    first = _trainer(_cfg(), tmp_path)
    assert first.fit(progress=False, until_step=2).stopped_by == "until_step"
    second = _trainer(_cfg(), tmp_path, resume_from=tmp_path / "last.pt")
    assert second.step == 2
    assert second.fit(progress=False).steps == 4
    _assert_same_run(second, straight)
    steps = [r["step"] for r in second.log.read() if r["kind"] == "val"]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # one run's log, no repeats


def test_ctrl_c_checkpoints_the_finished_step_and_resumes_identically(
    straight, tmp_path: Path
) -> None:
    tr = _trainer(_cfg(), tmp_path)
    real_step = tr._train_step

    def step_then_ctrl_c(**kw):
        if tr.step == 1:
            os.kill(os.getpid(), signal.SIGINT)  # arrives mid-step; the step still finishes
        return real_step(**kw)

    tr._train_step = step_then_ctrl_c
    # whatever SIGINT did before (default, or ignored under nohup / a background CI job) comes back
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        tr.fit(progress=False)
    ck = load_checkpoint(tmp_path / "last.pt")
    assert ck.step == 2 and ck.trainer_state["mid_step"] is False
    assert signal.getsignal(signal.SIGINT) is before
    resumed = _trainer(_cfg(), tmp_path, resume_from=tmp_path / "last.pt")
    resumed.fit(progress=False)
    _assert_same_run(resumed, straight)


def test_outputs_checkpoints_and_inference_model(tmp_path: Path) -> None:
    tr = _trainer(_cfg(), tmp_path)
    res = tr.fit(progress=False)
    assert (tmp_path / "metrics.jsonl").is_file() and (
        tmp_path / "curves.png"
    ).stat().st_size > 1000
    assert (
        res.best_checkpoint == tmp_path / "best.pt" and res.last_checkpoint == tmp_path / "last.pt"
    )
    assert res.best_fmr is not None and res.last_validation is not None
    assert set(res.timings) >= {"data", "teacher", "student_fwd_loss", "backward_ema"}
    cfg, model = load_model_for_inference(res.last_checkpoint, "cpu", builder=lambda c: TinyNet())
    for k, v in model.state_dict().items():
        assert torch.equal(v, tr.teacher.state_dict()[k])


# A step that keeps no label must not average empty lists (numpy's "Mean of empty slice").
@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("pool", [1, 2])  # a pool: no kept pair at all; the rivals are on
def test_label_gate_skips_updates(pool: int, tmp_path: Path) -> None:
    cfg = _cfg(max_steps=2, min_label_inlier_ratio=1.01, label_pool=pool, rival_negatives=True)
    tr = _trainer(cfg, tmp_path)
    s0 = _state(tr.student)
    tr.fit(progress=False)
    for k, v in tr.student.state_dict().items():
        assert torch.equal(v, s0[k])
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.0 and rec["labelled_pairs"] == 0.0
    if pool > 1:
        assert "rival_negatives_per_pair" not in rec  # no kept pair: nothing to average


@pytest.mark.parametrize("mode", ["direg", "teacher_aug"])
def test_cycle_gate_asks_the_teacher_both_ways_and_drops_disagreeing_pairs(
    mode: str, tmp_path: Path
) -> None:
    from direg_core.registrar import Registrar

    asked: list[bool] = []

    class Disagreeing(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            asked.append(check_cycle)
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            for r in regs:
                r.cycle_error_m = 99.0  # every pose disagrees with its reverse
            return regs

    tr = _trainer(
        _cfg(mode, max_steps=2, label_max_cycle_m=1.0), tmp_path, registrar_factory=Disagreeing
    )
    s0 = _state(tr.student)
    tr.fit(progress=False)
    assert True in asked  # the training labels were checked (validation needs no check)
    for k, v in tr.student.state_dict().items():
        assert torch.equal(v, s0[k])
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.0


def test_ambiguity_gate_drops_pairs_with_a_rival_pose(tmp_path: Path) -> None:
    from direg_core.registrar import Registrar

    class Aliased(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            for r in regs:
                assert np.isfinite(r.ambiguity)  # the 2-D teacher reports it
                r.ambiguity = 0.95  # every pose has a rival (a slide along periodic posts)
            return regs

    tr = _trainer(_cfg(max_steps=2, label_max_ambiguity=0.8), tmp_path, registrar_factory=Aliased)
    s0 = _state(tr.student)
    tr.fit(progress=False)
    for k, v in tr.student.state_dict().items():
        assert torch.equal(v, s0[k])
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.0
    loose = _trainer(_cfg(max_steps=2, label_max_ambiguity=1.0), tmp_path / "loose")
    s0 = _state(loose.student)
    loose.fit(progress=False)  # ambiguity < 1 for most of the toy pairs: training goes on
    assert any(not torch.equal(v, s0[k]) for k, v in loose.student.state_dict().items())


def test_teacher_views_register_turned_sources_and_rank_their_labels(
    tmp_path: Path,
) -> None:
    from direg_core.registrar import Registrar

    views: list[int] = []

    class Disputed(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            views.append(self.cfg.registrar.views)
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            for r in regs:
                r.views_disagreeing = 2  # neither turned view agrees with the kept pose
            return regs

    # A pool of two batches: with one (the paper's) every label is kept, second choices or not.
    cfg = _cfg(max_steps=2, teacher_views=3, label_max_disagreeing_views=1, label_pool=2)
    tr = _trainer(cfg, tmp_path, registrar_factory=Disputed)
    s0 = _state(tr.student)
    tr.fit(progress=False)
    assert views and set(views) == {3}  # the teacher's views, not registrar.views (1)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["preferred_labels"] == 0.0 and rec["usable_labels"] > 0
    # second choices only, and still a batch: training goes on
    assert any(not torch.equal(v, s0[k]) for k, v in tr.student.state_dict().items())


@pytest.mark.parametrize("mode", ["direg", "teacher_aug"])
def test_rival_negatives_reach_the_loss(mode: str, tmp_path: Path) -> None:
    tr = _trainer(_cfg(mode, max_steps=2, rival_negatives=True, val_every_steps=0), tmp_path)
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["rival_negatives"] > 0 and rec["rival_negatives_per_pair"] > 0
    assert np.isfinite(rec["rival_loss"])
    plain = _trainer(_cfg(mode, max_steps=2, val_every_steps=0), tmp_path / "plain")
    plain.fit(progress=False)
    assert "rival_loss" not in [r for r in plain.log.read() if r["kind"] == "train"][-1]


def test_strong_supervised_gets_negatives_from_the_models_wrong_poses(tmp_path: Path) -> None:
    """Supervised with rival negatives: the registrar's pose, slid by 4 m, is wrong by ground
    truth, so its pairs reach the loss; the positives stay ground truth's. Without the option
    the registrar is never asked (FCGF's supervised training)."""
    from direg_core.registrar import Registrar

    train_pairs, asked = _pairs(6, 1), []

    class Sliding(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            asked.extend(p for p in pairs if any(p is q for q in train_pairs))  # not validation
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            for r, p in zip(regs, pairs):
                r.T_target_from_source = p.T_gt @ se2(4.0, 0.0, 0.0)
                r.T_rivals_target_from_source = (p.T_gt,)  # right: not a rival
            return regs

    cfg = _cfg("supervised", max_steps=2, rival_negatives=True, val_every_steps=0)
    tr = _trainer(cfg, tmp_path, train_pairs, registrar_factory=Sliding)
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert asked and rec["rival_negatives_per_pair"] > 0 and np.isfinite(rec["rival_loss"])
    asked.clear()
    cfg = _cfg("supervised", max_steps=2, rival_negatives=False, val_every_steps=0)
    plain = _trainer(cfg, tmp_path / "plain", train_pairs, registrar_factory=Sliding)
    plain.fit(progress=False)
    assert not asked
    assert "rival_loss" not in [r for r in plain.log.read() if r["kind"] == "train"][-1]


def test_more_rival_poses_give_more_rival_negatives(tmp_path: Path) -> None:
    """The same first step (same teacher, same labels) with 3 rivals instead of 1: the pooled
    pairs contain the first rival's, so there are at least as many, and here more."""
    counts = {}
    for n in (1, 3):
        cfg = _cfg(max_steps=1, rival_negatives=True, val_every_steps=0)
        cfg.ransac.num_rivals = n
        tr = _trainer(cfg, tmp_path / str(n))
        tr.fit(progress=False)
        counts[n] = [r for r in tr.log.read() if r["kind"] == "train"][-1][
            "rival_negatives_per_pair"
        ]
    assert counts[3] > counts[1] > 0


def test_a_loose_cycle_gate_keeps_training(tmp_path: Path) -> None:
    tr = _trainer(_cfg(max_steps=2, label_max_cycle_m=1e6, label_max_cycle_deg=360.0), tmp_path)
    s0 = _state(tr.student)
    tr.fit(progress=False)
    assert any(not torch.equal(v, s0[k]) for k, v in tr.student.state_dict().items())


def test_a_label_pool_fills_the_batch_with_pairs_that_pass(tmp_path: Path) -> None:
    from direg_core.registrar import Registrar

    refuse_every_other, label_calls = True, []

    class Labeller(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            label_calls.append(check_cycle)  # validation needs no cycle check: False
            for k, (p, r) in enumerate(zip(pairs, regs)):
                r.T_target_from_source, r.ok = p.T_gt, True  # a right pose: positives exist
                r.cycle_error_m = 99.0 if refuse_every_other and k % 2 else 0.0
                r.cycle_error_deg = 0.0
            return regs

    cfg = _cfg(max_steps=2, batch_size=2, label_pool=3, label_max_cycle_m=1.0, val_every_steps=0)
    tr = _trainer(cfg, tmp_path, pairs=_pairs(12, 1), registrar_factory=Labeller)
    assert tr.spe == 2  # an epoch offers every pair to the teacher once: 12 / (2 x 3)
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.5  # of the candidates labelled
    assert rec["labelled_pairs"] == 2.0  # the batch is full all the same
    assert label_calls.count(True) == 4  # two batches of the pool per step, not three
    refuse_every_other, label_calls[:] = False, []
    _trainer(cfg, tmp_path / "all", pairs=_pairs(12, 1), registrar_factory=Labeller).fit(
        progress=False
    )
    assert label_calls.count(True) == 2  # the first batch filled it: the rest is not labelled
    sup = _trainer(
        _cfg("supervised", batch_size=2, label_pool=2), tmp_path / "sup", pairs=_pairs(8, 1)
    )
    assert sup.spe == 4  # ground truth refuses nothing: no pool


def test_time_budget_fits_the_schedule_and_stops(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tr = _trainer(_cfg(max_steps=0, epochs=1000, time_budget_s=2.0, val_every_steps=0), tmp_path)
    assert tr.total_steps == 3000
    res = tr.fit(progress=True)
    assert res.total_steps < 3000 and res.elapsed_s < 6.0
    assert res.stopped_by in ("steps", "time_budget")
    # The bar shows the fitted plan, never the unfitted 3,000 steps (an ETA of a budget's x1000).
    bar = capsys.readouterr().err
    assert "train[direg]" in bar and "/3000" not in bar
    assert f"/{res.total_steps}" in bar


def test_request_stop_and_incompatible_resume(tmp_path: Path) -> None:
    tr = _trainer(_cfg(), tmp_path)
    tr.request_stop()  # e.g. from trainer_node's service thread
    with pytest.raises(KeyboardInterrupt):
        tr.fit(progress=False)
    assert load_checkpoint(tmp_path / "last.pt").step == 1
    assert _trainer(_cfg(), tmp_path, resume_from=True).step == 1
    with pytest.raises(CheckpointError, match="last.pt.*train.mode='direg'"):
        _trainer(_cfg("shared"), tmp_path, resume_from=True)


@pytest.mark.parametrize("mode, prior_known", [("direg", True), ("teacher_aug", False)])
def test_the_teacher_uses_the_prior_only_where_the_pair_has_one(
    mode: str, prior_known: bool, tmp_path: Path
) -> None:
    # direg's teacher sees both scans in the map frame through the GNSS prior (the RANSAC prior
    # gate and position prior apply); EYOC-style augmentation rotates and centres each cloud on
    # its own, so its pairs have no prior to gate or score by.
    from direg_core.registrar import Registrar

    seen: dict[str, set[bool]] = {"labels": set(), "validation": set()}

    class Recording(Registrar):
        def register_many(self, pairs, voxels=None, **kw):
            # the labeller passes its ambiguity cutoff, the validation does not
            seen["labels" if "ambiguity_cutoff" in kw else "validation"].update(
                p.prior_known for p in pairs
            )
            return super().register_many(pairs, voxels, **kw)

    tr = _trainer(_cfg(mode, max_steps=2, val_every_steps=0), tmp_path, registrar_factory=Recording)
    tr.fit(progress=False)
    # the validation registers the un-augmented val pairs through their prior in every mode
    assert seen == {"labels": {prior_known}, "validation": {True}}


@pytest.mark.parametrize("overlap", [False, True])
def test_the_teacher_registers_with_its_own_matching(overlap: bool, tmp_path: Path) -> None:
    # Inference draws RANSAC candidates from the 12 nearest features; the teacher (labels and the
    # unsupervised validation) keeps train.teacher_top_k / teacher_refine_thresholds.
    from direg_core.registrar import Registrar
    from direg_core.voxelize import voxelize_scan

    seen: list[tuple[int, list[float], str]] = []

    class Recording(Registrar):
        def register_many(self, *a, **kw):
            c = self.cfg
            seen.append(
                (c.matching.top_k, list(c.ransac.refine_thresholds), c.registrar.source_frame)
            )
            return super().register_many(*a, **kw)

    cfg = _cfg(max_steps=2, overlap_teacher=overlap, overlap_worker="thread")
    cfg.matching.top_k, cfg.ransac.refine_thresholds = 12, [1.0, 0.5]
    cfg.registrar.source_frame = "own"  # inference's, the built-in default
    tr = _trainer(cfg, tmp_path, registrar_factory=Recording)
    tr.fit(progress=False)
    assert seen and set(map(tuple, (s[1] for s in seen))) == {(1.0,)}
    assert {s[0] for s in seen} == {1}
    # ... and the paper's source frame: the source voxelised after the prior
    assert {s[2] for s in seen} == {"prior"}
    pair, (sv, _) = tr.train_data.pairs[0], tr.train_data.teacher_voxels(0)
    assert np.array_equal(sv.coords, voxelize_scan(pair.source, cfg.voxel, pair.T_prior).coords)
    # the checkpoint keeps the inference protocol for register_node / direg register
    c = load_checkpoint(tmp_path / "last.pt").config
    assert c.matching.top_k == 12 and c.ransac.refine_thresholds == [1.0, 0.5]
    assert c.train.teacher_top_k == 1
    assert c.registrar.source_frame == "own" and c.train.teacher_source_frame == "prior"


def test_sgp_fitness_is_the_overlap_under_the_label(tmp_path: Path) -> None:
    """SGP's verifier (open3d's fitness): the share of source voxels within 1.4 voxels of a
    target voxel under the label, in the teacher's prior frame; a wrong label scores low and the
    gate refuses it, naming why."""
    from direg_core.training import pseudo_labels as pl
    from direg_core.training.labelling import sgp_fitness

    cfg = _cfg("sgp")
    tr = _trainer(cfg, tmp_path)
    pair, voxels = tr.train_data.pairs[0], tr.train_data.teacher_voxels(0)
    right = pl.PoseLabel(pair.T_gt)
    wrong = pl.PoseLabel(se2(0.0, 3.0, 0.3) @ pair.T_gt)  # off the walls, turned
    f_right = sgp_fitness(right, pair.T_prior, voxels, cfg)
    f_wrong = sgp_fitness(wrong, pair.T_prior, voxels, cfg)
    default_gate = DiregConfig().train.sgp_min_fitness
    assert f_right >= max(0.5, default_gate) and f_wrong < 0.5 * f_right
    assert pl.gate_fitness(right, f_right, default_gate).usable
    refused = pl.gate_fitness(wrong, f_wrong, f_right)
    assert not refused.usable and "fitness" in refused.reason
    assert pl.gate_fitness(wrong, f_wrong, 0.0).usable  # 0: no verifier


def test_an_sgp_round_that_keeps_no_label_stops_naming_the_gate(tmp_path: Path) -> None:
    tr = _trainer(_cfg("sgp", sgp_min_fitness=1.01), tmp_path)
    with pytest.raises(DiregInputError, match=r"train\.sgp_min_fitness=1\.01.*median"):
        tr.fit(progress=False)


def test_a_run_whose_gates_refuse_every_label_stops_naming_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Gates that refuse every label would train nothing to the end: after an epoch (and
    ``MIN_STEPS_WITHOUT_PAIRS``) without one trained pair the run stops with an error."""
    from direg_core.training import trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "MIN_STEPS_WITHOUT_PAIRS", 2)
    tr = _trainer(_cfg(max_steps=40, min_label_inlier_ratio=1.01), tmp_path)
    with pytest.raises(DiregInputError, match=r"min_label_inlier_ratio=1\.01") as err:
        tr.fit(progress=False)
    assert tr.step == tr.spe < 40 and "metrics.jsonl" in str(err.value)


def test_the_progress_bar_names_a_skipped_step_and_keeps_nan_for_a_diverged_loss() -> None:
    from direg_core.training.trainer import progress_postfix

    assert progress_postfix(2.5, None, None) == "stage=train epoch=2.50 loss=skipped fmr=-"
    assert progress_postfix(3.0, 1.6543, 0.081) == "stage=train epoch=3.00 loss=1.654 fmr=0.08"
    assert "loss=nan" in progress_postfix(3.0, float("nan"), 0.1)  # a real NaN stays visible
