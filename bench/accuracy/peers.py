"""direg beside the registration libraries a user would pick instead, on the same pairs.

Rows: each ``--checkpoint`` (scored with the bench protocol, ``bench.common.score``'s registrar),
KISS-Matcher and small_gicp (``direg_core.evaluation.peers``; "not installed" where absent), FPFH +
RANSAC, GNSS + ICP and the GNSS prior. Pairs: the default world's 200 table test pairs and
``--held-out`` (default 500) other test pairs no option was chosen on, each with rotated copies
(the prior no longer explains the rotation). Columns: RR, RTE / RRE of the successes, median
errors, time per pair (one thread: voxelisation to pose, the same ``evaluate`` harness for every
row) and RR of the rotated copies.

    python -m bench.accuracy.peers [--checkpoint CKPT ...] [--held-out 500] [--quick]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bench.common import (
    TABLE_PAIRS,
    add_json_arg,
    checkpoint_step,
    rotated_copy,
    set_threads,
    test_pairs,
    write_json,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, nargs="*", default=[])
    ap.add_argument("--held-out", type=int, default=500)
    ap.add_argument("--quick", action="store_true", help="20 + 20 pairs")
    add_json_arg(ap, "peers")
    args = ap.parse_args()
    set_threads(1)
    from bench.common import protocol_model
    from direg_core.config import DiregConfig
    from direg_core.evaluation.evaluate import (
        evaluate,
        fpfh_method,
        learned_method,
        prior_icp_baseline,
        prior_method,
    )
    from direg_core.evaluation.metrics import format_table
    from direg_core.evaluation.peers import PEERS, missing_peer, peer_method
    from direg_core.registrar import Registrar

    cfg = DiregConfig()
    n_table, n_held = (20, 20) if args.quick else (TABLE_PAIRS, args.held_out)
    _, table = test_pairs(cfg, n_table)
    _, held = test_pairs(cfg, n_held, held_out=True)
    sets = {f"{len(table)} table pairs": table, f"{len(held)} held-out pairs": held}
    methods: list[tuple[str, Any]] = []
    for ckpt in args.checkpoint:
        c, model = protocol_model(ckpt, cfg)
        methods.append(
            (
                f"direg {ckpt.parent.name} ({checkpoint_step(ckpt)} steps)",
                (learned_method(Registrar(c, model)), c),
            )
        )
    notes = {}
    for peer in PEERS:
        why = missing_peer(peer)
        if why:
            notes[peer] = why
        else:
            methods.append((peer, (peer_method(peer, cfg), cfg)))
    name, icp = prior_icp_baseline(cfg)
    methods += [
        ("FPFH + RANSAC", (fpfh_method(cfg), cfg)),
        (name, (icp, cfg)),
        ("GNSS prior", (prior_method(), cfg)),
    ]
    figures: dict[str, Any] = {}
    for label, pairs in sets.items():
        rot = rotated_copy(pairs, seed=1)
        rows: dict[str, dict[str, Any]] = {}
        for m, (method, c) in methods:
            s, _ = evaluate(method, pairs, c, m, progress=False)
            r, _ = evaluate(method, rot, c, m, progress=False)
            rows[m] = {**s, "RR rotated": r["RR"]}
            print(f"{label}: {m}: RR {s['RR']:.3f}, rotated {r['RR']:.3f}", flush=True)
        for peer, why in notes.items():
            rows[peer] = {"note": why}
        print(f"\n## {label}\n\n{format_table(rows)}\n", flush=True)
        figures[label] = rows
    write_json(args, figures)


if __name__ == "__main__":
    main()
