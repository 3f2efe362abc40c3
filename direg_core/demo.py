"""`direg demo`: unlabeled simulated drives in, a registration model out, and a report of it.

Stages (each resumable; a finished stage is not redone, an interrupted training resumes from its
``last.pt``): simulate -> mine pairs -> baselines -> train direg / supervised / teacher_aug on the
same budget -> evaluate on the test tiles -> report.md and figures.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from direg_core import __version__
from direg_core.cloud import Scan, ScanPair
from direg_core.config import DiregConfig, TrainMode
from direg_core.config_io import to_yaml
from direg_core.errors import DiregInputError
from direg_core.evaluation.evaluate import (
    Method,
    evaluate,
    fpfh_method,
    icp_refined,
    learned_method,
    odometry_config,
    prior_icp_baseline,
    prior_method,
)
from direg_core.evaluation.metrics import ICP_COLUMN, format_table, rre_deg, rte, success_of_errors
from direg_core.evaluation.odometry import odometry_on_test_tiles
from direg_core.evaluation.plots import plot_example_pairs, plot_run_comparison
from direg_core.registrar import STREAM_CACHE, Registrar
from direg_core.threads import plan_threads

TRAINED: tuple[TrainMode, ...] = ("direg", "supervised", "teacher_aug")
# Training minutes per trained method: three of them, the baselines and the evaluation finish in
# about half an hour on 2 cores (the README's main job).
BUDGET_MIN = 8.0
QUICK: dict[str, Any] = dict(budget_min=0.75, test_pairs=40, val_pairs=16)


def _say(msg: str) -> None:
    print(f"[demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _load_json(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=float))
    tmp.replace(path)


def _test_subset(pairs: list[ScanPair], n: int, seed: int) -> list[ScanPair]:
    if len(pairs) <= n:
        return list(pairs)
    idx = np.random.default_rng(seed).choice(len(pairs), n, replace=False)
    return [pairs[i] for i in sorted(idx)]


def _simulate(cfg: DiregConfig, data_dir: Path) -> list[Scan]:
    from direg_core.io.bags import BagReader
    from direg_core.sim.record import simulate

    if not (data_dir / "sim_meta.json").is_file():
        _say("stage 1/5: simulating the world and the fleet's drives (ROS 2 bags)")
        print(simulate(cfg, data_dir), flush=True)
    else:
        _say(f"stage 1/5: drives already simulated in {data_dir}")
    bags = [data_dir / b for b in _load_json(data_dir / "sim_meta.json")["bags"]]
    # The unlabeled recordings are read back through the same reader a real fleet's bags use.
    return list(BagReader.from_config(cfg.data, paths=bags))


def train_or_resume(
    cfg: DiregConfig,
    mode: TrainMode,
    splits: dict[str, list[ScanPair]],
    run_dir: Path,
    budget_min: float,
    val_pairs: int,
) -> Path:
    """Train ``mode`` for ``budget_min`` into ``run_dir`` (resuming an interrupted run; a finished
    one is not redone) and return its selected checkpoint (best unsupervised val FMR)."""
    from direg_core.training.trainer import Trainer

    done = run_dir / "done.json"
    if done.is_file():
        _say(f"  {mode}: already trained")
        return Path(_load_json(done)["checkpoint"])
    tcfg = replace(
        cfg,
        train=replace(
            cfg.train,
            mode=mode,
            time_budget_s=budget_min * 60.0,
            epochs=10_000,
            val_pairs=val_pairs,
        ),
    )
    resume = run_dir / "last.pt"
    trainer = Trainer(
        tcfg,
        splits["train"],
        splits["val"],
        run_dir,
        resume_from=resume if resume.is_file() else None,
    )
    _say(f"  {mode}: training {budget_min:g} min" + (" (resumed)" if resume.is_file() else ""))
    result = trainer.fit(progress=True)
    ckpt = result.best_checkpoint or result.last_checkpoint
    _write_json(
        done,
        {
            "checkpoint": str(ckpt),
            "budget_min": budget_min,
            "steps": result.steps,
            "elapsed_s": result.elapsed_s,
            "pairs_per_s": result.pairs_per_s,
            "best_fmr": result.best_fmr,
            "best_step": result.best_step,
        },
    )
    return ckpt


def _examples_figure(
    registrar: Registrar, pairs: list[ScanPair], png: Path, cfg: DiregConfig
) -> Path:
    """Two successes and one failure (by GT) among the first test pairs, before / after."""
    wanted, examples = {True: 2, False: 1}, []
    for p in pairs[:60]:
        reg = registrar.register(p.source, p.target, p.T_prior)
        if reg.source_voxels is None or p.T_gt is None:
            continue
        e_t, e_r = rte(reg.T_target_from_source, p.T_gt), rre_deg(reg.T_target_from_source, p.T_gt)
        ok = success_of_errors(e_t, e_r, cfg.eval)
        if wanted[ok] == 0:
            continue
        wanted[ok] -= 1
        assert reg.target_voxels is not None  # set together with source_voxels
        c = reg.correspondences[reg.inliers]
        examples.append(
            dict(
                source=reg.source_voxels.points[:, :2],
                target=reg.target_voxels.points[:, :2],
                T=reg.T_correction,
                src_inl=reg.source_voxels.points[c[:, 0], :2],
                tgt_inl=reg.target_voxels.points[c[:, 1], :2],
                title=f"{p.name} ({'success' if ok else 'failure'}): IR {reg.inlier_ratio:.2f}, "
                f"RTE {e_t:.2f} m, RRE {e_r:.2f} deg",
            )
        )
        if not any(wanted.values()):
            break
    return plot_example_pairs(examples, png)


def _score(
    make: Callable[[DiregConfig], Method],
    cfg: DiregConfig,
    pairs: list[ScanPair],
    name: str,
    refinable: bool,
) -> dict[str, float]:
    """A method's row on the test pairs; with ``refinable`` also its RR with ICP after RANSAC."""
    row, _ = evaluate(make(cfg), pairs, cfg, name)
    if refinable:
        ci = icp_refined(cfg)
        row[ICP_COLUMN] = evaluate(make(ci), pairs, ci, name + " + ICP")[0]["RR"]
    return row


def _git_commit() -> str:
    """The checkout's commit (``-dirty`` with local changes), or "unknown" outside git."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


def _report(
    out: Path,
    cfg: DiregConfig,
    rows: dict[str, dict],
    trained: dict[str, dict],
    splits: dict[str, list[ScanPair]],
    n_test: int,
    budget_min: float,
    wall_s: float,
    tracks: dict[str, dict],
) -> Path:
    plan = plan_threads(cfg.train.num_threads, cfg.train.overlap_teacher)
    stamp = f"{time.strftime('%Y-%m-%d')}, commit {_git_commit()}"
    steps = ", ".join(f"{m} {t['steps']:,} steps" for m, t in trained.items())
    lines = [
        "# direg demo report",
        "",
        f"Unsupervised `direg` trained from random initialisation on the simulator's "
        f"unlabeled drives "
        f"(GNSS prior only), {budget_min:g} min of training per trained method on {plan.cores} "
        f"CPU core(s); evaluated on {n_test} cross-drive pairs of the held-out test tiles against "
        f"ground truth.",
        "",
        f"<!-- README demo table: `bash scripts/demo.sh`, {stamp} -->",
        format_table(rows),
        "",
        f"`bash scripts/demo.sh` ({stamp}; {budget_min:g} min per trained method, "
        f"{steps}; wall "
        f"{wall_s / 60:.0f} min on {plan.cores} cores).",
        "",
        f"Success: RTE < {cfg.eval.rte_threshold} m and RRE < {cfg.eval.rre_threshold_deg} deg; "
        f"RTE/RRE are means over successful pairs. IR: inlier ratio of the method's "
        f"correspondences under GT at "
        f"{cfg.eval.fmr_inlier_distance} m; FMR: pairs with IR > {cfg.eval.fmr_inlier_ratio:.0%}. "
        f"Time: per pair, voxelisation to pose. RR +ICP: the same method with point-to-point ICP "
        f"at tau_1 after RANSAC (the paper's radar setting has none; register_node's "
        f"icp.enabled); the GNSS + ICP row is ICP alone from the prior, coarse to fine.",
        "",
        "## Training",
        "",
        "| method | steps | pairs/s | best unsupervised val FMR | at step |",
        "|---|---|---|---|---|",
    ]
    for m, t in trained.items():
        fmr = t.get("best_fmr")
        lines.append(
            f"| {m} | {t['steps']} | {t['pairs_per_s']:.1f} | "
            f"{'-' if fmr is None else f'{100 * fmr:.1f} %'} | {t.get('best_step')} |"
        )
    lines += [
        "",
        f"Threads: student {plan.student}, labeller process {plan.labeller} "
        f"(train.num_threads {cfg.train.num_threads}: 0 splits the cores).",
        "",
        "## Odometry on two test drives",
        "",
        "direg's relative poses chained over keyframes at least 4 m apart (the recipe of "
        "config/register_node_odometry.yaml), anchored at the first GT pose, beside GNSS:",
        "",
        "| drive | keyframes | distance (m) | direg drift at the end (m) | GNSS error, median (m) "
        "| step error direg, median (m) | step error GNSS, median (m) | refused |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for d, t in tracks.items():
        lines.append(
            f"| {d} | {t['keyframes']} | {t['distance_m']:.0f} | {t['final_error_direg_m']:.2f} "
            f"| {t['median_error_gnss_m']:.2f} | {t['median_step_error_direg_m']:.3f} "
            f"| {t['median_step_error_gnss_m']:.3f} | {t['refused']} |"
        )
    lines += [
        "",
        "Pairs per split: " + ", ".join(f"{k} {len(v)}" for k, v in splits.items()),
        "",
        "## Figures",
        "",
        "![val FMR](fmr_bootstrap.png)",
        "",
        "![tracks](tracks.png)",
        "",
        "![examples](examples.png)",
        "",
        "![world](data/world.png)",
        "",
        "## Run",
        "",
        f"- direg {__version__}, torch {torch.__version__}, numpy {np.__version__}, "
        f"python {platform.python_version()}",
        f"- machine: {platform.machine()}, {platform.system()} {platform.release()}, "
        f"{plan.cores} core(s) available",
        f"- seeds: sim {cfg.sim.seed}, mining {cfg.data.mining.seed}, train {cfg.train.seed}, "
        f"ransac {cfg.ransac.seed}",
        f"- wall time: {wall_s / 60:.1f} min",
        "",
        "## Config",
        "",
        "`direg config` prints the same for any run:",
        "",
        "```yaml",
        to_yaml(cfg).rstrip(),
        "```",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_demo(
    cfg: DiregConfig,
    out: Path,
    budget_min: float = BUDGET_MIN,
    quick: bool = False,
    ros: bool = False,
    test_pairs: int = 200,
    val_pairs: int = 48,
) -> Path:
    """Run the whole demo into ``out``; returns the report path."""
    from direg_core.io.pairs import mine_pairs
    from direg_core.model import build_model
    from direg_core.training.checkpoint import load_model_for_inference

    t_start = time.perf_counter()
    if quick:
        budget_min, test_pairs, val_pairs = (
            QUICK["budget_min"],
            QUICK["test_pairs"],
            QUICK["val_pairs"],
        )
    out.mkdir(parents=True, exist_ok=True)
    scans = _simulate(cfg, out / "data")
    _say("stage 2/5: mining cross-drive pairs by coarse position, split by map tiles")
    splits = mine_pairs(scans, cfg.data.mining)
    splits["test"] = _test_subset(splits["test"], test_pairs, cfg.data.mining.seed)
    _say("  " + ", ".join(f"{k}: {len(v)} pairs" for k, v in splits.items()))

    results_path = out / "results.json"
    rows: dict[str, dict] = _load_json(results_path) or {}
    _say("stage 3/5: baselines on the test pairs")
    torch.manual_seed(cfg.train.seed)
    untrained = build_model(cfg).eval()
    icp_name, icp_baseline = prior_icp_baseline(cfg)
    # name -> (method for a config, whether ICP after its RANSAC applies: a "RR +ICP" cell)
    baselines: dict[str, tuple[Callable[[DiregConfig], Method], bool]] = {
        "GNSS prior": (lambda c: prior_method(), False),
        icp_name: (lambda c: icp_baseline, False),
        "FPFH + RANSAC": (fpfh_method, True),
        "untrained net + RANSAC": (lambda c: learned_method(Registrar(c, untrained)), True),
    }
    for name, (make, refinable) in baselines.items():
        if name not in rows or (refinable and ICP_COLUMN not in rows[name]):
            rows[name] = _score(make, cfg, splits["test"], name, refinable)
            _write_json(results_path, rows)

    _say(f"stage 4/5: training {', '.join(TRAINED)} ({budget_min:g} min each)")
    ckpts: dict[str, Path] = {}
    trained: dict[str, dict] = {}
    for mode in TRAINED:
        ckpts[mode] = train_or_resume(cfg, mode, splits, out / "runs" / mode, budget_min, val_pairs)
        trained[mode] = _load_json(out / "runs" / mode / "done.json")

    _say("stage 5/5: evaluating on the test tiles, figures, report")
    for mode in TRAINED:
        if mode not in rows or ICP_COLUMN not in rows[mode]:
            c, model = load_model_for_inference(ckpts[mode])
            # _score calls the lambda before the next iteration rebinds model
            rows[mode] = _score(
                lambda cc: learned_method(Registrar(cc, model)),  # noqa: B023
                c,
                splits["test"],
                mode,
                True,
            )
            _write_json(results_path, rows)
    order = list(TRAINED) + [k for k in baselines]
    rows = {k: rows[k] for k in order if k in rows}
    shutil.copyfile(ckpts["direg"], out / "direg_model.pt")
    c, model = load_model_for_inference(out / "direg_model.pt")
    registrar = Registrar(c, model)
    plot_run_comparison(
        {m: out / "runs" / m / "metrics.jsonl" for m in ("direg", "teacher_aug")},
        "val_fmr",
        out / "fmr_bootstrap.png",
        "unsupervised validation FMR during training (no GT)",
        "val FMR",
    )
    tracks = odometry_on_test_tiles(
        Registrar(odometry_config(c), model, cached_scans=STREAM_CACHE),
        scans,
        cfg.data.mining,
        out / "tracks.png",
    )
    _examples_figure(registrar, splits["test"], out / "examples.png", cfg)
    if ros:  # the one use of ROS, loaded from direg_ros only when asked for
        try:
            from direg_ros.evaluation import evaluate_through_ros
        except ImportError as e:
            raise DiregInputError(
                f"direg demo --ros needs the ROS 2 Python packages: {e}"
            ) from None
        label = "direg via register_node (ROS 2; consecutive scans of one drive)"
        rows[label] = evaluate_through_ros(out / "direg_model.pt", out / "data", cfg)
        _write_json(results_path, rows)
    for mode in TRAINED:  # accuracy figures name their step count
        rows[mode]["steps"] = trained[mode]["steps"]
    report = _report(
        out,
        cfg,
        rows,
        trained,
        splits,
        len(splits["test"]),
        budget_min,
        time.perf_counter() - t_start,
        tracks,
    )
    print(format_table(rows))
    _say(f"report: {report}; model: {out / 'direg_model.pt'}")
    return report
