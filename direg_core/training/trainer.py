"""The one trainer: DiReg self-distillation and its baselines, chosen by ``cfg.train.mode``.

One step (``direg``): the EMA teacher registers the *un-augmented* pairs in the shared coarse frame
(features of each scan in its own frame, the source's points moved by ``T_prior``) through the
``Registrar`` -- the code ``register_node`` runs -- and
its poses become pseudo-labels between the student's rotated, centred copies; the student is
trained with FCGF's hardest-contrastive loss by SGD, then the teacher takes an EMA step.

Modes: ``direg``; ``shared`` (the teacher *is* the student, used in eval mode without grad);
``teacher_aug`` (EYOC-style: the teacher registers the augmented copies, with no prior);
``supervised`` (positives from ``pair.T_gt``: the only mode that reads ground truth);
``sgp`` (labels from a labelling round every ``sgp_every_epochs`` epochs, gated by a fitness
verifier, the first round from FPFH + RANSAC). Model selection uses the unsupervised validation
FMR (``validation.py``), so no mode but ``supervised`` ever sees ``T_gt``.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig, teacher_config
from direg_core.errors import DiregInputError
from direg_core.threads import available_cores, limit_threads, plan_threads
from direg_core.training import checkpoint as ckpt_io
from direg_core.training import pseudo_labels as pl
from direg_core.training.data import PairData, steps_per_epoch
from direg_core.training.distributed import (
    Dist,
    any_rank,
    from_main,
    ranks_record,
    sync_buffers,
    wrap,
)
from direg_core.training.ema import ema_momentum, make_teacher
from direg_core.training.labelling import (
    SGP_FITNESS_RADIUS_VOXELS,
    LabelledBatch,
    LabellerSpec,
    RegistrarFactory,
    StepLabeller,
    sgp_round_labels,
)
from direg_core.training.logging import MetricsLog, StepStats, Window, plot_curves
from direg_core.training.overlap import OverlappedLabeller
from direg_core.training.run_state import TrainResult, restore_trainer, trainer_checkpoint
from direg_core.training.student import student_step
from direg_core.training.validation import ValidationResult, validate

EMA_MODES = ("direg", "teacher_aug")
PROBE_STEPS = 5  # steps timed before the step count is fitted to a time budget
# A run stops with an error when no pair has trained for an epoch (at least this many steps):
# label gates that refuse every label would otherwise train nothing, silently, to the end.
MIN_STEPS_WITHOUT_PAIRS = 100


def progress_postfix(epoch: float, loss: float | None, fmr: float | None) -> str:
    """The training bar's postfix. A step whose batch got no usable label trains nothing and has
    no loss (``None``): it reads ``loss=skipped``, not ``nan``, which is kept for a loss that
    really is NaN (a diverged run)."""
    loss_s = "skipped" if loss is None else f"{loss:.3f}"
    fmr_s = "-" if fmr is None else f"{fmr:.2f}"  # no validation yet
    return f"stage=train epoch={epoch:.2f} loss={loss_s} fmr={fmr_s}"


class Trainer:
    """Train on ``train_pairs``, select on ``val_pairs``, write everything under ``out_dir``.

    ``model`` (default ``build_model(cfg)``) and ``registrar_factory`` (default ``Registrar``)
    exist for tests and benchmarks; ``resume_from`` continues the run a checkpoint holds (``True``:
    ``out_dir/last.pt``).
    """

    def __init__(
        self,
        cfg: DiregConfig,
        train_pairs: Sequence[ScanPair],
        val_pairs: Sequence[ScanPair],
        out_dir: str | Path,
        *,
        model: nn.Module | None = None,
        registrar_factory: RegistrarFactory | None = None,
        resume_from: str | Path | bool | None = None,
    ) -> None:
        tc = cfg.train
        if len(train_pairs) == 0:
            raise DiregInputError("no training pairs (check data.paths and data.mining)")
        if tc.mode == "supervised":
            missing = [p.name or str(i) for i, p in enumerate(train_pairs) if p.T_gt is None]
            if missing:
                raise DiregInputError(
                    f"train.mode=supervised needs T_gt on every training pair; "
                    f"{len(missing)} lack it (first: {missing[:3]})"
                )
        self.cfg, self.mode, self.out_dir = cfg, tc.mode, Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        # Under torchrun: one rank of a group (distributed.py); else the whole run.
        self.dist = Dist.from_env()
        self.device = self.dist.join(tc.device) if self.dist else tc.device
        self.rank, self.world = (self.dist.rank, self.dist.world_size) if self.dist else (0, 1)
        self.is_main = self.rank == 0
        # The overlapped labeller is a process of its own on CPU, a thread otherwise: either way
        # it takes its share of the cores (threads.py), which this machine's ranks split.
        overlapped = tc.overlap_teacher and self.mode in EMA_MODES
        per_rank = available_cores() // (self.dist.local_world_size if self.dist else 1)
        self.threads = plan_threads(tc.num_threads, overlapped, cores=max(1, per_rank))
        limit_threads(self.threads.student)
        torch.manual_seed(tc.seed)
        if model is None:
            from direg_core.model import build_model  # late: the model package is heavy

            model = build_model(cfg)
        if self.dist and tc.sync_batchnorm:
            if torch.device(self.device).type != "cuda":
                raise DiregInputError(
                    "train.sync_batchnorm needs CUDA (torch's SyncBatchNorm runs on GPUs only); "
                    "on CPU the ranks' BatchNorm statistics are averaged after every step"
                )
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        self.student = model.to(self.device)
        # DDP's wrapper for the forward (it starts every rank from rank 0's weights), the bare
        # student for everything else; the teacher is copied after, so it starts equal too.
        self.forward_model = wrap(self.student, self.device) if self.dist else self.student
        self.teacher = make_teacher(self.student) if self.mode in EMA_MODES else self.student
        self.optimizer = torch.optim.SGD(
            self.student.parameters(), lr=tc.lr, momentum=tc.momentum, weight_decay=tc.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, tc.lr_decay)
        if registrar_factory is None:
            from direg_core.registrar import Registrar  # late: pulls in matching, solvers, open3d

            registrar_factory = Registrar
        # One Registrar holds the teacher (the student in shared / supervised / sgp modes): its
        # poses label training pairs and score validation pairs, with the teacher's matching.
        tcfg = teacher_config(cfg)
        self.registrar = registrar_factory(tcfg, self.teacher, self.device)
        vox = getattr(self.registrar, "voxelize_pair", None)
        self.train_data = PairData(train_pairs, cfg, voxelize_pair=vox)
        self.val_data = PairData(val_pairs, cfg, voxelize_pair=vox)
        # Candidates labelled per step; ground truth refuses no label, so supervised needs no pool.
        pool = 1 if tc.mode == "supervised" else tc.label_pool
        if self.dist and len(train_pairs) < tc.batch_size * pool * self.world:
            raise DiregInputError(
                f"{len(train_pairs)} training pairs are fewer than one global batch "
                f"(train.batch_size {tc.batch_size} x label_pool {pool} x {self.world} ranks)"
            )
        self.labelling = StepLabeller(cfg, self.mode, self.train_data, pool, self.rank, self.world)
        self.draw = self.labelling.draw
        # Only an EMA teacher can lag a step; shared keeps theta_t = theta_s exactly.
        self.labeller: OverlappedLabeller[LabelledBatch] | None = None
        if overlapped:
            spec = None
            if tc.overlap_worker == "process" and torch.device(self.device).type == "cpu":
                spec = LabellerSpec(
                    tcfg,
                    self.mode,
                    self.train_data.pairs,
                    pool,
                    registrar_factory,
                    self.device,
                    self.rank,
                    self.world,
                )
            self.labeller = OverlappedLabeller(
                self.teacher,
                lambda m: registrar_factory(tcfg, m, self.device),
                self.labelling,
                spec,
                threads=self.threads.labeller,
            )
        self.spe = steps_per_epoch(len(train_pairs), self.draw * self.world)
        self.planned_steps = tc.max_steps if tc.max_steps > 0 else tc.epochs * self.spe
        self.val_interval = tc.val_every_steps if tc.val_every_steps > 0 else self.spe
        self.log = MetricsLog(self.out_dir / "metrics.jsonl", enabled=self.is_main)
        # Run state (all of it checkpointed).
        self.step, self.total_steps, self.elapsed_s = 0, self.planned_steps, 0.0
        self.best_key: tuple[float, float] | None = None
        self.best_step: int | None = None
        self.last_val: ValidationResult | None = None
        self.last_val_step = self.sgp_round_epoch = -1
        self.steps_without_pairs = 0
        self._stop_requested = self._in_step = False
        if resume_from is True:
            resume_from = self.out_dir / "last.pt"
        if resume_from is not None and resume_from is not False:
            self._restore(Path(resume_from))
        elif self.is_main:
            self.log.path.unlink(missing_ok=True)
        self.log.write({**self.threads.as_record(), "step": self.step})

    def _sgp_round(self, epoch: int) -> None:
        """Relabel every training pair (FPFH first, then the current model) behind SGP's
        verifier, the overlap under each label (``train.sgp_min_fitness``)."""
        t0 = time.perf_counter()
        first = self.sgp_round_epoch < 0
        labels, fitness = sgp_round_labels(
            self.train_data, self.registrar, self.teacher, self.cfg, first
        )
        source = "fpfh" if first else "model"
        gate = self.cfg.train.sgp_min_fitness
        self.labelling.sgp_labels = [
            pl.gate_fitness(lab, float(f), gate) for lab, f in zip(labels, fitness, strict=True)
        ]
        usable = float(np.mean([lab.usable for lab in self.labelling.sgp_labels]))
        q = np.quantile(fitness, [0.5, 0.9]) if len(fitness) else np.zeros(2)
        if usable == 0:
            raise DiregInputError(
                f"SGP's labelling round at epoch {epoch} ({source}) kept none of its "
                f"{len(labels)} labels: train.sgp_min_fitness={gate}, and the labels' fitness "
                f"(share of source voxels within {SGP_FITNESS_RADIUS_VOXELS} voxels of a target "
                f"voxel) has median {q[0]:.3f} and 90th percentile {q[1]:.3f}; lower the gate"
            )
        self.sgp_round_epoch = epoch
        self.log.write(
            {
                "kind": "labels",
                "step": self.step,
                "epoch": epoch,
                "source": source,
                "usable": usable,
                "mean_fitness": float(np.mean(fitness)) if len(fitness) else 0.0,
                "median_fitness": float(q[0]),
                "time_s": time.perf_counter() - t0,
            }
        )

    def _train_step(self, prefetch: bool = False) -> StepStats:
        """One step; with the overlapped labeller, ``prefetch`` starts labelling the next one."""
        if self.labeller is None:
            batch = self.labelling(self.step, self.registrar)
        else:
            t0 = time.perf_counter()
            batch, prefetched = self.labeller.take(self.step, prefetch)
            if prefetched:  # the student's wait for the worker; else the teacher time is all of it
                batch.stats.times["label_wait"] = time.perf_counter() - t0
        tc, stats = self.cfg.train, batch.stats
        alpha = ema_momentum(self.step, self.total_steps, tc.ema_start, tc.ema_end)
        teacher = self.teacher if self.mode in EMA_MODES else None
        if self.dist and any_rank(not any(len(p) for p in batch.positives), self.device):
            # A rank without one positive: every rank skips the step, as one process would.
            stats.values.update(labelled_pairs=0.0, alpha=alpha)
            return stats
        student_step(
            self.forward_model,
            teacher,
            self.optimizer,
            batch.students,
            batch.positives,
            batch.rng,
            self.cfg,
            self.device,
            alpha,
            stats,
            batch.negatives,
            ema_student=self.student,
            after_step=sync_buffers if self.dist else None,
        )
        stats.values["alpha"] = alpha
        stats.values["lr"] = self.optimizer.param_groups[0]["lr"]
        return stats

    def _validate(self) -> ValidationResult | None:
        if len(self.val_data) == 0 or not self.is_main:  # rank 0 validates and selects
            return None
        self.teacher.eval()
        res = validate(self.registrar, self.val_data, self.cfg, self.cfg.train.batch_size)
        self.student.train()
        self.last_val, self.last_val_step = res, self.step
        improved = self.best_key is None or res.selection_key() > self.best_key
        if improved:
            self.best_key, self.best_step = res.selection_key(), self.step
            self._save("best.pt")
        self.log.write(
            {
                "kind": "val",
                "step": self.step,
                "epoch": self.step / self.spe,
                **res.as_record(),
                "best": improved,
            }
        )
        return res

    def _save(self, name: str) -> Path:
        if not self.is_main:  # every rank holds the same state; rank 0 writes it
            return self.out_dir / name
        return ckpt_io.save_checkpoint(self.out_dir / name, self._state())

    def _state(self) -> ckpt_io.Checkpoint:
        return trainer_checkpoint(self)

    def _restore(self, path: Path) -> None:
        restore_trainer(self, path)

    def _fit_budget(self, step_time: float) -> None:
        """Fit the planned step count (and so the EMA schedule) into ``time_budget_s``."""
        val_time = self.last_val.runtime_s if self.last_val else 0.0
        remaining = self.cfg.train.time_budget_s - self.elapsed_s - val_time
        per_step = step_time + val_time / self.val_interval
        fit = self.step + int(max(0.0, remaining) / max(per_step, 1e-9))
        self.total_steps = max(self.step + 1, min(self.planned_steps, fit))

    def _on_sigint(self, signum: int, frame: Any) -> None:
        # First Ctrl-C: finish the step so the checkpoint is consistent; the second interrupts.
        self._stop_requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def close(self) -> None:
        """Stop the overlapped labeller's worker, if one runs (``fit(keep_labeller=True)``)."""
        if self.labeller is not None:
            self.labeller.close()

    def request_stop(self) -> None:
        """Ask a running (or the next) ``fit`` to stop after its current step, as Ctrl-C does:
        it writes ``last.pt`` and raises ``KeyboardInterrupt``. Safe from any thread."""
        self._stop_requested = True

    def clear_stop(self) -> None:
        """Withdraw a stop request that no ``fit`` has acted on yet."""
        self._stop_requested = False

    def _last_step(self, until_step: int | None) -> int:
        return self.total_steps if until_step is None else min(self.total_steps, until_step)

    def _stop_reason(self, until_step: int | None) -> str | None:
        if self.step >= self.total_steps:
            return "steps"
        if until_step is not None and self.step >= until_step:
            return "until_step"
        budget = self.cfg.train.time_budget_s
        out_of_time = budget > 0 and self.elapsed_s >= budget
        if self.dist and budget > 0:  # rank 0's clock decides for every rank
            out_of_time = bool(from_main(int(out_of_time), self.device))
        return "time_budget" if out_of_time else None

    def fit(
        self, progress: bool = True, until_step: int | None = None, keep_labeller: bool = False
    ) -> TrainResult:
        """Train until the planned steps, the time budget or ``until_step`` (which keeps the plan
        and so the EMA schedule: a later resume continues the same run). Ctrl-C finishes the
        current step, writes ``last.pt`` and re-raises ``KeyboardInterrupt``.

        ``keep_labeller``: a fit that returns normally leaves the overlapped labeller's worker
        running for the next ``fit`` (training in chunks of ``until_step`` without restarting a
        process each time); the caller then ends it with ``close()``. Any exception closes it."""
        tc, budget = self.cfg.train, self.cfg.train.time_budget_s
        old_handler = None
        if threading.current_thread() is threading.main_thread():
            old_handler = signal.signal(signal.SIGINT, self._on_sigint)
        t_start, elapsed0, run_steps, step_time = time.perf_counter(), self.elapsed_s, 0, 0.0
        window = Window()
        bar = tqdm(
            # Until ``_fit_budget``, a budget run's plan is epochs x steps per epoch: no total.
            total=None if budget > 0 and self.step == 0 else self.total_steps,
            initial=self.step,
            disable=not progress or not self.is_main,
            desc=f"train[{self.mode}]",
            dynamic_ncols=True,
        )
        try:
            if self.labeller is not None and self.step + 1 < self._last_step(until_step):
                self.labeller.start()
            if self.step == 0 and self.last_val_step < 0:
                bar.set_postfix_str("stage=validate")
                self._validate()
            while (stopped_by := self._stop_reason(until_step)) is None:
                epoch = self.step // self.spe
                if (
                    self.mode == "sgp"
                    and epoch % tc.sgp_every_epochs == 0
                    and self.sgp_round_epoch != epoch
                ):
                    bar.set_postfix_str("stage=label")
                    self._sgp_round(epoch)
                t0 = time.perf_counter()
                self._in_step = True
                # The next step is labelled ahead only if this fit will train it.
                stats = self._train_step(prefetch=self.step + 1 < self._last_step(until_step))
                self.step += 1
                if self.step % self.spe == 0:
                    self.scheduler.step()  # ExponentialLR per epoch, as FCGF and DiReg
                self._in_step = False
                run_steps, step_time = run_steps + 1, step_time + time.perf_counter() - t0
                window.add(stats)
                self._count_untrained(stats)
                self.elapsed_s = elapsed0 + time.perf_counter() - t_start
                validate_now = self.step % self.val_interval == 0
                if validate_now or self.step % self.spe == 0:
                    self._flush(window)
                if validate_now:
                    bar.set_postfix_str("stage=validate")
                    self._validate()
                if budget > 0 and (
                    run_steps == PROBE_STEPS or (validate_now and run_steps > PROBE_STEPS)
                ):
                    self._fit_budget(step_time / run_steps)
                    if self.dist:  # one plan (and EMA schedule) for every rank: rank 0's
                        self.total_steps = from_main(self.total_steps, self.device)
                    bar.total = self.total_steps
                if self.step % tc.checkpoint_every_steps == 0:
                    self._check_ranks()
                    self._save("last.pt")
                bar.update(1)
                bar.set_postfix_str(
                    progress_postfix(
                        self.step / self.spe,
                        stats.values.get("loss"),
                        self.last_val.fmr if self.last_val else None,
                    )
                )
                stop = self._stop_requested
                if self.dist:  # a stop on any rank stops every rank after the same step
                    stop = any_rank(stop, self.device)
                if stop:
                    self._stop_requested = False
                    raise KeyboardInterrupt
            if stopped_by != "until_step" and self.last_val_step != self.step:
                self._validate()
            self._check_ranks()
        except BaseException as e:
            keep_labeller = False  # a failed or interrupted fit leaves no worker behind
            if isinstance(e, KeyboardInterrupt):
                # A usable checkpoint of the steps done; consistent unless a second Ctrl-C (or one
                # outside the main thread) cut a step short, which ``mid_step`` records.
                self._finish(window, elapsed0, t_start)
            raise
        finally:
            if not keep_labeller:
                self.close()  # no worker outlives fit; a resumed fit relabels that step
            bar.close()
            if old_handler is not None:
                signal.signal(signal.SIGINT, old_handler)
        last = self._finish(window, elapsed0, t_start)
        best = self.out_dir / "best.pt"
        return TrainResult(
            steps=self.step,
            total_steps=self.total_steps,
            epochs=self.step / self.spe,
            stopped_by=stopped_by,
            elapsed_s=self.elapsed_s,
            pairs_per_s=run_steps * tc.batch_size / max(step_time, 1e-9),
            best_fmr=self.best_key[0] if self.best_key else None,
            best_step=self.best_step,
            last_validation=self.last_val,
            last_checkpoint=last,
            best_checkpoint=best if best.is_file() else None,
            timings=window.total_means(),
        )

    def _count_untrained(self, stats: StepStats) -> None:
        """Raise when no pair has trained for an epoch (``MIN_STEPS_WITHOUT_PAIRS`` at least)."""
        trained = stats.values.get("labelled_pairs", 1.0) > 0
        self.steps_without_pairs = 0 if trained else self.steps_without_pairs + 1
        n = self.steps_without_pairs
        if n < max(self.spe, MIN_STEPS_WITHOUT_PAIRS):
            return
        tc = self.cfg.train
        gates = (
            f"train.sgp_min_fitness={tc.sgp_min_fitness}"
            if self.mode == "sgp"
            else f"train.label_max_cycle_m={tc.label_max_cycle_m}, "
            f"train.label_max_cycle_deg={tc.label_max_cycle_deg}, "
            f"train.min_label_inlier_ratio={tc.min_label_inlier_ratio}, "
            f"train.label_max_ambiguity={tc.label_max_ambiguity}"
        )
        raise DiregInputError(
            f"no training pair got a usable label in the last {n} steps (up to step "
            f"{self.step}): the label gates refuse every label ({gates}); the usable share per "
            f"window is in {self.log.path}"
        )

    def _finish(self, window: Window, elapsed0: float, t_start: float) -> Path:
        self.elapsed_s = elapsed0 + time.perf_counter() - t_start
        self._flush(window)
        last = self._save("last.pt")
        if self.is_main:
            plot_curves(self.log.read(), self.out_dir / "curves.png")
        return last

    def _check_ranks(self) -> None:
        if self.dist:  # every rank's student and teacher must be bitwise equal: log whether
            self.log.write(ranks_record(self.step, self.world, self.student, self.teacher))

    def _flush(self, window: Window) -> None:
        rec = window.flush()
        if rec:
            self.log.write(
                {"kind": "train", "step": self.step, "epoch": self.step / self.spe, **rec}
            )
