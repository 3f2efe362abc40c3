"""The teacher's labels in training: the label, cycle and ambiguity gates, rival negatives, turned
views, the label pool, the prior and matching the teacher registers with, and SGP's rounds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from trainer_support import state_copy, synthetic_pairs, tiny_cfg, tiny_trainer

from direg_core.config import DiregConfig
from direg_core.errors import DiregInputError
from direg_core.training.checkpoint import load_checkpoint
from direg_core.transforms import se2


# A step that keeps no label must not average empty lists (numpy's "Mean of empty slice").
@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("pool", [1, 2])  # a pool: no kept pair at all; the rivals are on
def test_label_gate_skips_updates(pool: int, tmp_path: Path) -> None:
    cfg = tiny_cfg(max_steps=2, min_label_inlier_ratio=1.01, label_pool=pool, rival_negatives=True)
    tr = tiny_trainer(cfg, tmp_path)
    s0 = state_copy(tr.student)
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

    tr = tiny_trainer(
        tiny_cfg(mode, max_steps=2, label_max_cycle_m=1.0), tmp_path, registrar_factory=Disagreeing
    )
    s0 = state_copy(tr.student)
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

    tr = tiny_trainer(
        tiny_cfg(max_steps=2, label_max_ambiguity=0.8), tmp_path, registrar_factory=Aliased
    )
    s0 = state_copy(tr.student)
    tr.fit(progress=False)
    for k, v in tr.student.state_dict().items():
        assert torch.equal(v, s0[k])
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.0
    loose = tiny_trainer(tiny_cfg(max_steps=2, label_max_ambiguity=1.0), tmp_path / "loose")
    s0 = state_copy(loose.student)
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
    cfg = tiny_cfg(max_steps=2, teacher_views=3, label_max_disagreeing_views=1, label_pool=2)
    tr = tiny_trainer(cfg, tmp_path, registrar_factory=Disputed)
    s0 = state_copy(tr.student)
    tr.fit(progress=False)
    assert views and set(views) == {3}  # the teacher's views, not registrar.views (1)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["preferred_labels"] == 0.0 and rec["usable_labels"] > 0
    # second choices only, and still a batch: training goes on
    assert any(not torch.equal(v, s0[k]) for k, v in tr.student.state_dict().items())


@pytest.mark.parametrize("mode", ["direg", "teacher_aug"])
def test_rival_negatives_reach_the_loss(mode: str, tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(mode, max_steps=2, rival_negatives=True, val_every_steps=0), tmp_path
    )
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["rival_negatives"] > 0 and rec["rival_negatives_per_pair"] > 0
    assert np.isfinite(rec["rival_loss"])
    plain = tiny_trainer(tiny_cfg(mode, max_steps=2, val_every_steps=0), tmp_path / "plain")
    plain.fit(progress=False)
    assert "rival_loss" not in [r for r in plain.log.read() if r["kind"] == "train"][-1]


def test_strong_supervised_gets_negatives_from_the_models_wrong_poses(tmp_path: Path) -> None:
    """Supervised with rival negatives: the registrar's pose, slid by 4 m, is wrong by ground
    truth, so its pairs reach the loss; the positives stay ground truth's. Without the option
    the registrar is never asked (FCGF's supervised training)."""
    from direg_core.registrar import Registrar

    train_pairs, asked = synthetic_pairs(6, 1), []

    class Sliding(Registrar):
        def register_many(self, pairs, voxels=None, check_cycle=False, **kw):
            asked.extend(p for p in pairs if any(p is q for q in train_pairs))  # not validation
            regs = super().register_many(pairs, voxels, check_cycle, **kw)
            for r, p in zip(regs, pairs):
                r.T_target_from_source = p.T_gt @ se2(4.0, 0.0, 0.0)
                r.T_rivals_target_from_source = (p.T_gt,)  # right: not a rival
            return regs

    cfg = tiny_cfg("supervised", max_steps=2, rival_negatives=True, val_every_steps=0)
    tr = tiny_trainer(cfg, tmp_path, train_pairs, registrar_factory=Sliding)
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert asked and rec["rival_negatives_per_pair"] > 0 and np.isfinite(rec["rival_loss"])
    asked.clear()
    cfg = tiny_cfg("supervised", max_steps=2, rival_negatives=False, val_every_steps=0)
    plain = tiny_trainer(cfg, tmp_path / "plain", train_pairs, registrar_factory=Sliding)
    plain.fit(progress=False)
    assert not asked
    assert "rival_loss" not in [r for r in plain.log.read() if r["kind"] == "train"][-1]


def test_more_rival_poses_give_more_rival_negatives(tmp_path: Path) -> None:
    """The same first step (same teacher, same labels) with 3 rivals instead of 1: the pooled
    pairs contain the first rival's, so there are at least as many, and here more."""
    counts = {}
    for n in (1, 3):
        cfg = tiny_cfg(max_steps=1, rival_negatives=True, val_every_steps=0)
        cfg.ransac.num_rivals = n
        tr = tiny_trainer(cfg, tmp_path / str(n))
        tr.fit(progress=False)
        counts[n] = [r for r in tr.log.read() if r["kind"] == "train"][-1][
            "rival_negatives_per_pair"
        ]
    assert counts[3] > counts[1] > 0


def test_a_loose_cycle_gate_keeps_training(tmp_path: Path) -> None:
    tr = tiny_trainer(
        tiny_cfg(max_steps=2, label_max_cycle_m=1e6, label_max_cycle_deg=360.0), tmp_path
    )
    s0 = state_copy(tr.student)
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

    cfg = tiny_cfg(
        max_steps=2, batch_size=2, label_pool=3, label_max_cycle_m=1.0, val_every_steps=0
    )
    tr = tiny_trainer(cfg, tmp_path, pairs=synthetic_pairs(12, 1), registrar_factory=Labeller)
    assert tr.spe == 2  # an epoch offers every pair to the teacher once: 12 / (2 x 3)
    tr.fit(progress=False)
    rec = [r for r in tr.log.read() if r["kind"] == "train"][-1]
    assert rec["usable_labels"] == 0.5  # of the candidates labelled
    assert rec["labelled_pairs"] == 2.0  # the batch is full all the same
    assert label_calls.count(True) == 4  # two batches of the pool per step, not three
    refuse_every_other, label_calls[:] = False, []
    tiny_trainer(
        cfg, tmp_path / "all", pairs=synthetic_pairs(12, 1), registrar_factory=Labeller
    ).fit(progress=False)
    assert label_calls.count(True) == 2  # the first batch filled it: the rest is not labelled
    sup = tiny_trainer(
        tiny_cfg("supervised", batch_size=2, label_pool=2),
        tmp_path / "sup",
        pairs=synthetic_pairs(8, 1),
    )
    assert sup.spe == 4  # ground truth refuses nothing: no pool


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

    tr = tiny_trainer(
        tiny_cfg(mode, max_steps=2, val_every_steps=0), tmp_path, registrar_factory=Recording
    )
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

    cfg = tiny_cfg(max_steps=2, overlap_teacher=overlap, overlap_worker="thread")
    cfg.matching.top_k, cfg.ransac.refine_thresholds = 12, [1.0, 0.5]
    cfg.registrar.source_frame = "own"  # inference's, the built-in default
    tr = tiny_trainer(cfg, tmp_path, registrar_factory=Recording)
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

    cfg = tiny_cfg("sgp")
    tr = tiny_trainer(cfg, tmp_path)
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
    tr = tiny_trainer(tiny_cfg("sgp", sgp_min_fitness=1.01), tmp_path)
    with pytest.raises(DiregInputError, match=r"train\.sgp_min_fitness=1\.01.*median"):
        tr.fit(progress=False)


def test_a_run_whose_gates_refuse_every_label_stops_naming_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Gates that refuse every label would train nothing to the end: after an epoch (and
    ``MIN_STEPS_WITHOUT_PAIRS``) without one trained pair the run stops with an error."""
    from direg_core.training import trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "MIN_STEPS_WITHOUT_PAIRS", 2)
    tr = tiny_trainer(tiny_cfg(max_steps=40, min_label_inlier_ratio=1.01), tmp_path)
    with pytest.raises(DiregInputError, match=r"min_label_inlier_ratio=1\.01") as err:
        tr.fit(progress=False)
    assert tr.step == tr.spe < 40 and "metrics.jsonl" in str(err.value)
