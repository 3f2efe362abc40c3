"""The core comparison on the simulator's default world (issue: direg_core pipeline, item 1).

Trains direg, supervised, teacher_aug and shared from random initialisation on the same wall-time
budget, scores them beside an untrained network, FPFH + RANSAC and the GNSS prior on the test
tiles (as given, and with the source of each pair rotated at random about z), then trains direg
with the prior's error at 0, the default, 3x the default and random heading.

    python -m bench.accuracy.core_table --budget 30          # the issue's budget (long)
    python -m bench.accuracy.core_table --budget 5 --no-sweep
    python -m bench.accuracy.core_table --config paper ...   # the paper's settings

The config defaults to the built-in defaults; ``--config paper`` gives the paper's settings
(config/paper.yaml). The test pairs, the rotated copies and the registration protocol every row is
scored with live in ``bench.common`` (the held-out, selection and experiment benches share them).
Figures: printed, and as JSON in ``--json`` (default runs/bench/core_table.json) beside
``--out``/table.json. Accuracy figures name their step count (the ``steps`` column).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    TABLE_PAIRS,
    add_config_arg,
    add_json_arg,
    add_set_arg,
    add_threads_arg,
    config_label,
    load_bench_config,
    protocol_tag,
    rotated_copy,
    score,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig
from direg_core.config_io import parse_overrides
from direg_core.demo import train_or_resume
from direg_core.evaluation.evaluate import (
    evaluate,
    fpfh_method,
    icp_refined,
    learned_method,
    prior_icp_baseline,
    prior_method,
)
from direg_core.evaluation.metrics import ICP_COLUMN, format_table
from direg_core.evaluation.peers import PEERS, missing_peer, peer_method
from direg_core.io.pairs import mine_pairs
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.sources import simulated_scans
from direg_core.transforms import se2


def with_prior(pairs: list[ScanPair], kind: str, seed: int) -> list[ScanPair]:
    """Training pairs whose prior is exact ("zero") or off by a random heading ("random")."""
    rng = np.random.default_rng(seed)
    out = []
    for p in pairs:
        if kind == "zero":
            prior = p.T_gt.copy()
        else:  # random heading about the source origin, position error of the default prior kept
            prior = p.T_prior @ se2(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        out.append(ScanPair(p.source, p.target, prior, p.T_gt, p.name))
    return out


def scaled_gnss(cfg: DiregConfig, k: float) -> DiregConfig:
    """``cfg`` with the simulated GNSS error, and the RANSAC position prior's sigma that
    describes it (a receiver reports its own covariance), ``k`` times larger."""
    g = cfg.sim.gnss
    gnss = replace(
        g,
        position_bias=k * g.position_bias,
        position_sigma=k * g.position_sigma,
        heading_bias_deg=k * g.heading_bias_deg,
        heading_sigma_deg=k * g.heading_sigma_deg,
    )
    return replace(
        cfg,
        sim=replace(cfg.sim, gnss=gnss),
        ransac=replace(cfg.ransac, prior_sigma_m=k * cfg.ransac.prior_sigma_m),
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_arg(ap)
    ap.add_argument("--budget", type=float, default=30.0, help="training minutes per model")
    ap.add_argument("--test-pairs", type=int, default=TABLE_PAIRS)
    ap.add_argument("--val-pairs", type=int, default=48)
    ap.add_argument("--modes", nargs="+", default=["direg", "supervised", "teacher_aug", "shared"])
    ap.add_argument("--no-sweep", action="store_true", help="skip the prior-error sweep")
    ap.add_argument(
        "--sweep-budget",
        type=float,
        default=None,
        help="training minutes per sweep model (default: --budget)",
    )
    add_threads_arg(ap, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_core"))
    ap.add_argument("--quick", action="store_true", help="1-minute budgets, 30 test pairs")
    ap.add_argument(
        "--score-last",
        action="store_true",
        help="also score each run's last checkpoint where selection kept another",
    )
    add_set_arg(
        ap,
        "override an option of --config for training and scoring, e.g. --set ransac.num_rivals=3",
    )
    add_json_arg(ap, "core_table")
    args = ap.parse_args()
    if args.quick:
        args.budget, args.test_pairs, args.val_pairs = 1.0, 30, 8
    set_threads(args.threads)
    t0 = time.perf_counter()
    cfg = load_bench_config(args.config, parse_overrides(args.set))
    splits, test = test_pairs(cfg, args.test_pairs)
    test_rot = rotated_copy(test, seed=1)
    print(
        f"pairs: train {len(splits['train'])}, val {len(splits['val'])}, test {len(test)} "
        f"(of {len(splits['test'])}); {args.threads} thread(s); budget {args.budget:g} min/model",
        flush=True,
    )
    # The untrained rows are scored once per output folder and test set (runs of single modes
    # into one folder, as on a 2-core machine, would otherwise rescore them every time).
    cached = args.out / f"baselines_{len(test)}_{protocol_tag(cfg)}.json"
    rows: dict[str, dict] = json.loads(cached.read_text()) if cached.is_file() else {}
    torch.manual_seed(cfg.train.seed)  # the untrained network is the trainers' step 0
    untrained = build_model(cfg).eval()
    ci = icp_refined(cfg)
    baselines = [
        ("GNSS prior", prior_method(), None),
        (*prior_icp_baseline(cfg), None),
        ("FPFH + RANSAC", fpfh_method(cfg), fpfh_method(ci)),
        (
            "untrained net",
            learned_method(Registrar(cfg, untrained)),
            learned_method(Registrar(ci, untrained)),
        ),
    ]
    for peer in PEERS:  # optional packages: a row saying so where absent
        why = missing_peer(peer)
        if why:
            rows[peer] = {"note": why}
        else:
            baselines.append((peer, peer_method(peer, cfg), None))
    for name, method, method_icp in baselines:
        if name in rows:
            continue
        s, _ = evaluate(method, test, cfg, name, progress=False)
        r, _ = evaluate(method, test_rot, cfg, name, progress=False)
        rows[name] = {**s, "RR rotated": r["RR"]}
        if method_icp is not None:
            rows[name][ICP_COLUMN] = evaluate(method_icp, test, ci, name, progress=False)[0]["RR"]
    args.out.mkdir(parents=True, exist_ok=True)
    cached.write_text(json.dumps(rows, indent=2, default=float))
    for name, row in rows.items():
        if "RR" in row:
            print(f"{name}: RR {row['RR']:.3f}, rotated {row['RR rotated']:.3f}", flush=True)
    info = {}
    for mode in args.modes:
        run = args.out / mode
        ckpt = train_or_resume(cfg, mode, splits, run, args.budget, args.val_pairs)
        info[mode] = json.loads((run / "done.json").read_text())
        rows[mode] = {
            **score(ckpt, test, test_rot, cfg),
            "steps": info[mode]["steps"],
            "budget (min)": info[mode].get("budget_min", "-"),
        }
        print(
            f"{mode}: RR {rows[mode]['RR']:.3f}, rotated {rows[mode]['RR rotated']:.3f}, "
            f"steps {info[mode]['steps']}",
            flush=True,
        )
        last = run / "last.pt"
        if args.score_last and last.is_file() and Path(ckpt).resolve() != last.resolve():
            rows[f"{mode} (last.pt; selection kept step {info[mode].get('best_step')})"] = {
                **score(last, test, test_rot, cfg),
                "steps": info[mode]["steps"],
                "budget (min)": info[mode].get("budget_min", "-"),
            }
    print("\n## Methods (test tiles of the default world)\n")
    print(format_table(rows))
    sweep: dict[str, dict] = {}
    if not args.no_sweep:
        variants = {
            "GNSS error 0": ("zero", cfg),
            "GNSS default": (None, cfg),
            "GNSS 3x default": (None, scaled_gnss(cfg, 3.0)),
            "random heading": ("random", cfg),
        }
        for label, (kind, vcfg) in variants.items():
            if label == "GNSS default" and "direg" in rows:
                sweep[label] = {
                    k: rows["direg"][k]
                    for k in (
                        "RR",
                        "RR rotated",
                        ICP_COLUMN,
                        "RTE",
                        "RRE",
                        "FMR",
                        "steps",
                        "budget (min)",
                    )
                }
                continue
            vs = splits if vcfg is cfg else mine_pairs(simulated_scans(vcfg), vcfg.data.mining)
            train = with_prior(vs["train"], kind, seed=2) if kind else vs["train"]
            val = with_prior(vs["val"], kind, seed=3) if kind else vs["val"]
            slug = label.replace(" ", "_")
            run = args.out / f"sweep_{slug}"
            ckpt = train_or_resume(
                vcfg,
                "direg",
                {"train": train, "val": val},
                run,
                args.sweep_budget or args.budget,
                args.val_pairs,
            )
            done = json.loads((run / "done.json").read_text())
            s = score(ckpt, test, test_rot, cfg)
            sweep[label] = {
                **{k: s[k] for k in ("RR", "RR rotated", ICP_COLUMN, "RTE", "RRE", "FMR")},
                "steps": done["steps"],
                "budget (min)": done.get("budget_min", "-"),
            }
            print(f"{label}: RR {s['RR']:.3f}", flush=True)
        print("\n## direg by the training prior's error (same test pairs)\n")
        print(format_table(sweep))
    (args.out / "table.json").write_text(json.dumps(rows, indent=2, default=float))
    wall_min = (time.perf_counter() - t0) / 60
    print(f"\nwall time {wall_min:.1f} min")
    write_json(
        args,
        {"methods": rows, "prior_sweep": sweep},
        config=config_label(args.config),
        budget_min=args.budget,
        sweep_budget_min=args.sweep_budget or args.budget,
        test_pairs=len(test),
        protocol_tag=protocol_tag(cfg),
        out=args.out,
        wall_min=wall_min,
    )


if __name__ == "__main__":
    main()
