"""What the ambiguity gate (``registrar.max_ambiguity``, register_node's ``max_ambiguity``) trades.

On the default world's test pairs (the ones ``bench.accuracy.core_table`` scores), registers each
pair once with the ``--config`` protocol (default: the built-in defaults; ``--config paper``: the
paper's settings) and reads its ``ambiguity``: the inlier count of the
best RANSAC hypothesis that is another pose (``ransac.distinct_m`` / ``distinct_deg`` away) over
the chosen pose's. The gate only refuses poses, it never changes one, so that one registration
serves every threshold. Per model and threshold: the share of pairs whose pose is published, how
many of those are right (RTE / RRE under the config's RR thresholds) and how many wrong ones get
through, against the GT -- what a mapping stack that trusts every published pose would see.

    python -m bench.experiments.ambiguity_gate [--pairs 200] [--threads 1] [--checkpoint CKPT ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from bench.common import (
    TABLE_PAIRS,
    add_config_arg,
    add_json_arg,
    add_threads_arg,
    checkpoint_step,
    config_label,
    load_bench_config,
    protocol_model,
    set_threads,
    test_pairs,
    write_json,
)
from direg_core.evaluation.metrics import format_table, rre_deg, rte
from direg_core.model import build_model
from direg_core.registrar import Registrar

THRESHOLDS = [0.0, 0.95, 0.9, 0.8, 0.7, 0.6]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=TABLE_PAIRS, help="test pairs")
    add_threads_arg(ap)
    ap.add_argument(
        "--checkpoint", type=Path, nargs="*", default=[], help="trained models to score"
    )
    add_config_arg(ap)
    add_json_arg(ap, "ambiguity_gate")
    args = ap.parse_args()
    set_threads(args.threads)
    cfg = load_bench_config(args.config)
    _, pairs = test_pairs(cfg, args.pairs)
    torch.manual_seed(cfg.train.seed)
    models = {"untrained": (cfg, build_model(cfg).eval())}
    steps: dict[str, int | None] = {"untrained": 0}
    for ck in args.checkpoint:
        models[str(ck)] = protocol_model(ck, cfg)
        steps[str(ck)] = checkpoint_step(ck)
    rows: dict[str, dict] = {}
    for name, (c, net) in models.items():
        reg = Registrar(c, net)
        right, ok, amb = [], [], []
        for p in tqdm(pairs, desc=name, leave=False):
            r = reg.register_many([p])[0]
            T = r.T_target_from_source
            right.append(
                rte(T, p.T_gt) < c.eval.rte_threshold
                and rre_deg(T, p.T_gt) < c.eval.rre_threshold_deg
            )
            ok.append(r.ok)
            amb.append(r.ambiguity)
        right_a, ok_a, amb_a = np.array(right), np.array(ok), np.array(amb)
        for th in THRESHOLDS:
            pub = ok_a & (amb_a < th) if th > 0 else ok_a
            n = max(int(pub.sum()), 1)
            rows[f"{name}, max_ambiguity {th:g}" + (" (off)" if th == 0 else "")] = {
                "published (%)": round(100 * pub.mean(), 1),
                "right of published (%)": round(100 * (pub & right_a).sum() / n, 1),
                "RR (%)": round(100 * (pub & right_a).mean(), 1),
                "wrong published": int((pub & ~right_a).sum()),
                "right refused": int((~pub & right_a).sum()),
                "n": len(pairs),
                "steps": steps[name],
            }
    print(
        f"Ambiguity gate on {len(pairs)} test pairs of the default world, protocol of "
        f"{config_label(args.config)} "
        f"(top_k {cfg.matching.top_k}, distinct {cfg.ransac.distinct_m} m / "
        f"{cfg.ransac.distinct_deg} deg; right: RTE < {cfg.eval.rte_threshold} m and "
        f"RRE < {cfg.eval.rre_threshold_deg} deg)"
    )
    print(format_table(rows))
    write_json(
        args, rows, config=config_label(args.config), pairs=len(pairs), thresholds=THRESHOLDS
    )


if __name__ == "__main__":
    main()
