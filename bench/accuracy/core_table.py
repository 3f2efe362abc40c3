"""The core comparison on the simulator's default world (issue: direg_core pipeline, item 1).

Trains direg, supervised, teacher_aug and shared from random initialisation on the same wall-time
budget, scores them beside an untrained network, FPFH + RANSAC and the GNSS prior on the test
tiles (as given, and with the source of each pair rotated at random about z), then trains direg
with the prior's error at 0, the default, 3x the default and random heading.

    python bench/bench_core_table.py --budget 30          # the issue's budget (long)
    python bench/bench_core_table.py --budget 5 --no-sweep
"""
from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch

from direg_core.cloud import ScanPair
from direg_core.config import DiregConfig, load_config, parse_overrides
from direg_core.demo import train_or_resume
from direg_core.evaluation.evaluate import (evaluate, fpfh_method, icp_refined, learned_method,
                                            prior_icp_baseline, prior_method)
from direg_core.evaluation.metrics import ICP_COLUMN, format_table
from direg_core.io.pairs import mine_pairs
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.sources import simulated_scans
from direg_core.training.checkpoint import load_model_for_inference
from direg_core.transforms import invert, se2

REPO = Path(__file__).resolve().parents[1]


T = TypeVar("T")
TABLE_PAIRS = 200  # the test pairs the table (and every option chosen on it) uses


def test_pairs(cfg: DiregConfig, n: int, held_out: bool = False
               ) -> tuple[dict[str, list[ScanPair]], list[ScanPair]]:
    """(the default world's splits, the ``n`` test pairs every table row is scored on).

    ``held_out``: ``n`` other test pairs instead, disjoint from the table's ``TABLE_PAIRS``, for
    checking that an option chosen on the table holds on pairs nobody chose on.
    """
    splits = mine_pairs(simulated_scans(cfg), cfg.data.mining)
    test = splits["test"]
    if not held_out:
        return splits, sample_pairs(test, n, seed=0)
    used = set(sample_pairs(list(range(len(test))), TABLE_PAIRS, seed=0))
    return splits, sample_pairs([p for i, p in enumerate(test) if i not in used], n, seed=7)


def sample_pairs(items: list[T], n: int, seed: int) -> list[T]:
    """``min(n, len(items))`` of ``items``, drawn without replacement with ``seed``, in their order
    (the table's test pairs, the held-out ones, the selection bench's val pairs)."""
    pick = sorted(np.random.default_rng(seed).choice(len(items), min(n, len(items)), replace=False))
    return [items[i] for i in pick]


def protocol_model(ckpt: Path, cfg: DiregConfig) -> tuple[DiregConfig, torch.nn.Module]:
    """A checkpoint's config with ``cfg``'s ``PROTOCOL`` sections, and its model: how every
    trained row is registered, whatever protocol the checkpoint was trained with."""
    c, m = load_model_for_inference(ckpt)
    return replace(c, **{k: getattr(cfg, k) for k in PROTOCOL}), m


def rotated_copy(pairs: list[ScanPair], seed: int) -> list[ScanPair]:
    """The same pairs with each source rotated by a random yaw about its sensor origin.

    The prior is left as it was, so it no longer explains the rotation: the network must be
    rotation invariant (what the student's augmentation trains) for RANSAC to find the pose.
    """
    rng = np.random.default_rng(seed)
    out = []
    for p in pairs:
        R = se2(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        src = replace(p.source, points=p.source.points @ R[:3, :3].T)
        out.append(ScanPair(src, p.target, p.T_prior, p.T_gt @ invert(R), p.name + "/rot"))
    return out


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
    gnss = replace(g, position_bias=k * g.position_bias, position_sigma=k * g.position_sigma,
                   heading_bias_deg=k * g.heading_bias_deg, heading_sigma_deg=k * g.heading_sigma_deg)
    return replace(cfg, sim=replace(cfg.sim, gnss=gnss),
                   ransac=replace(cfg.ransac, prior_sigma_m=k * cfg.ransac.prior_sigma_m))


# The registration protocol every row of the table is scored with: the bench config's matching,
# RANSAC, ICP, gates and thresholds, whatever a checkpoint was trained with.
PROTOCOL = ("matching", "ransac", "icp", "registrar", "eval")
# Options in those sections that change no score (how many rival poses RANSAC reports).
NOT_SCORED = {"ransac": ("num_rivals",)}


def protocol_tag(cfg: DiregConfig) -> str:
    """A short tag of ``cfg``'s ``PROTOCOL`` sections, for the score caches."""
    sections = {k: asdict(getattr(cfg, k)) for k in PROTOCOL}
    for k, names in NOT_SCORED.items():
        for name in names:
            sections[k].pop(name)
    return hashlib.sha1(json.dumps(sections, sort_keys=True).encode()).hexdigest()[:8]


def score(ckpt: Path, test: list[ScanPair], test_rot: list[ScanPair], cfg: DiregConfig) -> dict:
    """RR etc. of a checkpoint on the test pairs and their rotated copies, registered with the
    bench config's protocol, not the one the checkpoint was trained with (cached beside it)."""
    tag = protocol_tag(cfg)
    cached = ckpt.parent / f"score_{ckpt.stem}_{len(test)}_{tag}.json"
    stamp = ckpt.stat().st_mtime_ns  # a rewritten checkpoint is scored again
    if cached.is_file():
        old = json.loads(cached.read_text())
        if old.pop("checkpoint_mtime_ns", None) == stamp and ICP_COLUMN in old:
            return old
    c, m = protocol_model(ckpt, cfg)
    reg = Registrar(c, m)
    s, _ = evaluate(learned_method(reg), test, c, "test", progress=False)
    r, _ = evaluate(learned_method(reg), test_rot, c, "rotated", progress=False)
    ci = icp_refined(c)
    s_icp, _ = evaluate(learned_method(Registrar(ci, m)), test, ci, "test + ICP", progress=False)
    out = {**s, "RR rotated": r["RR"], ICP_COLUMN: s_icp["RR"]}
    cached.write_text(json.dumps({**out, "checkpoint_mtime_ns": stamp}, indent=2, default=float))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "config" / "radar.yaml")
    ap.add_argument("--budget", type=float, default=30.0, help="training minutes per model")
    ap.add_argument("--test-pairs", type=int, default=TABLE_PAIRS)
    ap.add_argument("--val-pairs", type=int, default=48)
    ap.add_argument("--modes", nargs="+", default=["direg", "supervised", "teacher_aug", "shared"])
    ap.add_argument("--no-sweep", action="store_true", help="skip the prior-error sweep")
    ap.add_argument("--sweep-budget", type=float, default=None,
                    help="training minutes per sweep model (default: --budget)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_core"))
    ap.add_argument("--quick", action="store_true", help="1-minute budgets, 30 test pairs")
    ap.add_argument("--score-last", action="store_true",
                    help="also score each run's last checkpoint where selection kept another")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an option of --config for training and scoring, e.g. "
                         "--set ransac.num_rivals=3")
    args = ap.parse_args()
    if args.quick:
        args.budget, args.test_pairs, args.val_pairs = 1.0, 30, 8
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    cfg = load_config(args.config, parse_overrides(args.set))
    splits, test = test_pairs(cfg, args.test_pairs)
    test_rot = rotated_copy(test, seed=1)
    print(f"pairs: train {len(splits['train'])}, val {len(splits['val'])}, test {len(test)} "
          f"(of {len(splits['test'])}); {args.threads} thread(s); budget {args.budget:g} min/model", flush=True)
    # The untrained rows are scored once per output folder and test set (runs of single modes
    # into one folder, as on a 2-core machine, would otherwise rescore them every time).
    cached = args.out / f"baselines_{len(test)}_{protocol_tag(cfg)}.json"
    rows: dict[str, dict] = json.loads(cached.read_text()) if cached.is_file() else {}
    if not rows:
        torch.manual_seed(cfg.train.seed)  # the untrained network is the trainers' step 0
        untrained = build_model(cfg).eval()
        ci = icp_refined(cfg)
        for name, method, method_icp in [
                ("GNSS prior", prior_method(), None),
                (*prior_icp_baseline(cfg), None),
                ("FPFH + RANSAC", fpfh_method(cfg), fpfh_method(ci)),
                ("untrained net", learned_method(Registrar(cfg, untrained)),
                 learned_method(Registrar(ci, untrained)))]:
            s, _ = evaluate(method, test, cfg, name, progress=False)
            r, _ = evaluate(method, test_rot, cfg, name, progress=False)
            rows[name] = {**s, "RR rotated": r["RR"]}
            if method_icp is not None:
                rows[name][ICP_COLUMN] = evaluate(method_icp, test, ci, name, progress=False)[0]["RR"]
        args.out.mkdir(parents=True, exist_ok=True)
        cached.write_text(json.dumps(rows, indent=2, default=float))
    for name, row in rows.items():
        print(f"{name}: RR {row['RR']:.3f}, rotated {row['RR rotated']:.3f}", flush=True)
    info = {}
    for mode in args.modes:
        run = args.out / mode
        ckpt = train_or_resume(cfg, mode, splits, run, args.budget, args.val_pairs)
        info[mode] = json.loads((run / "done.json").read_text())
        rows[mode] = {**score(ckpt, test, test_rot, cfg), "steps": info[mode]["steps"],
                      "budget (min)": info[mode].get("budget_min", "-")}
        print(f"{mode}: RR {rows[mode]['RR']:.3f}, rotated {rows[mode]['RR rotated']:.3f}, "
              f"steps {info[mode]['steps']}", flush=True)
        last = run / "last.pt"
        if args.score_last and last.is_file() and Path(ckpt).resolve() != last.resolve():
            rows[f"{mode} (last.pt; selection kept step {info[mode].get('best_step')})"] = {
                **score(last, test, test_rot, cfg), "steps": info[mode]["steps"],
                "budget (min)": info[mode].get("budget_min", "-")}
    print("\n## Methods (test tiles of the default world)\n")
    print(format_table(rows))
    if not args.no_sweep:
        sweep: dict[str, dict] = {}
        variants = {"GNSS error 0": ("zero", cfg), "GNSS default": (None, cfg),
                    "GNSS 3x default": (None, scaled_gnss(cfg, 3.0)),
                    "random heading": ("random", cfg)}
        for label, (kind, vcfg) in variants.items():
            if label == "GNSS default" and "direg" in rows:
                sweep[label] = {k: rows["direg"][k] for k in ("RR", "RR rotated", ICP_COLUMN, "RTE",
                                                              "RRE", "FMR", "steps", "budget (min)")}
                continue
            vs = splits if vcfg is cfg else mine_pairs(simulated_scans(vcfg), vcfg.data.mining)
            train = with_prior(vs["train"], kind, seed=2) if kind else vs["train"]
            val = with_prior(vs["val"], kind, seed=3) if kind else vs["val"]
            slug = label.replace(" ", "_")
            run = args.out / f"sweep_{slug}"
            ckpt = train_or_resume(vcfg, "direg", {"train": train, "val": val}, run,
                                   args.sweep_budget or args.budget, args.val_pairs)
            done = json.loads((run / "done.json").read_text())
            s = score(ckpt, test, test_rot, cfg)
            sweep[label] = {**{k: s[k] for k in ("RR", "RR rotated", ICP_COLUMN, "RTE", "RRE", "FMR")},
                            "steps": done["steps"], "budget (min)": done.get("budget_min", "-")}
            print(f"{label}: RR {s['RR']:.3f}", flush=True)
        print("\n## direg by the training prior's error (same test pairs)\n")
        print(format_table(sweep))
    (args.out / "table.json").write_text(json.dumps(rows, indent=2, default=float))
    print(f"\nwall time {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
