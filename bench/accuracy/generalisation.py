"""Worlds the model has never seen: every method on the default world's test pairs and on four
unseen ones, one table.

The checkpoints are trained on the default world (``direg train``), or on it and further worlds
(``--set sim.train_seeds=[2]``: never seed 1, the unseen seed below). The worlds here differ from
the default one in one thing each, the simulator's options otherwise the defaults:

- **unseen seed**: ``sim.seed=1``, another road layout, street furniture and vegetation;
- **dense traffic**: the default world with 3x the moving vehicles (occlusion, Doppler leftovers);
- **other radar**: the default world seen by a coarser, noisier radar (range cells 0.8 m instead
  of 0.4 m, twice the ground clutter and false alarms);
- **GNSS 3x**: the default world's drives with every GNSS error term 3x larger, so the prior is
  3x worse and the mined pairs differ. The protocol is kept (``ransac.prior_sigma_m`` 4 m); the
  row "prior sigma 12 m" registers the same pairs with the prior's sigma set for that receiver,
  what a user would configure.

A world can be harder in itself. A checkpoint trained *in* an unseen world (``direg train --set
sim.seed=1``, or that world's radar options) is its in-world reference: the default model's drop
there, less the reference's own drop, is what generalising costs (docs/RESULTS.md, 2026-12-24).

Each world's test split is mined from its own GNSS poses and ``--pairs`` (default 200) test pairs
are drawn with the table's rule (``bench.common.test_pairs``): for the default world they are the
table's 200 pairs. Every method registers the same pairs with the same harness (one thread,
voxelisation to pose), network rows with the bench protocol (``bench.common.protocol_model``).

    python -m bench.accuracy.generalisation --checkpoint CKPT [CKPT ...] [--pairs 200] [--quick]
        [--checkpoints-only] [--set registrar.views=3]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from bench.common import (
    add_json_arg,
    add_set_arg,
    checkpoint_step,
    markdown_table,
    network_method,
    set_threads,
    write_json,
)

# One change per world, as ``--set`` keys; the GNSS world's are the defaults (GnssConfig) x 3.
WORLDS: dict[str, dict[str, Any]] = {
    "default world": {},
    "unseen seed": {"sim.seed": 1},
    "dense traffic": {"sim.world.traffic_per_km_lane": 30.0},
    "other radar": {
        "sim.radar.range_resolution": 0.8,
        "sim.radar.ground_clutter": 30.0,
        "sim.radar.false_alarms": 60.0,
    },
    "GNSS 3x": {
        "sim.gnss.position_bias": 4.5,
        "sim.gnss.position_sigma": 7.5,
        "sim.gnss.heading_bias_deg": 6.0,
        "sim.gnss.heading_sigma_deg": 9.0,
    },
}
# The GNSS 3x world's receiver, as a user would configure the prior for it (3x the default 4 m).
GNSS_3X_PRIOR_SIGMA_M = 12.0


def _trained(checkpoints: list[Path], cfg: Any) -> list[tuple[str, Any, Any]]:
    """(row name, protocol config, model) of every checkpoint."""
    from bench.common import protocol_model

    out = []
    for ckpt in checkpoints:
        c, model = protocol_model(ckpt, cfg)
        run = f"{ckpt.parent.parent.name}/{ckpt.parent.name}"  # runs/seed1/direg: seed1/direg
        out.append((f"{run} ({checkpoint_step(ckpt)} steps)", c, model))
    return out


def _others(cfg: Any) -> list[tuple[str, Any, Any]]:
    """(row name, method, config): an untrained network, the peers that are installed, FPFH +
    RANSAC, GNSS + ICP and the GNSS prior."""
    import torch

    from direg_core.evaluation.evaluate import fpfh_method, prior_icp_baseline, prior_method
    from direg_core.evaluation.peers import PEERS, missing_peer, peer_method
    from direg_core.model.resunet import build_model

    torch.manual_seed(cfg.train.seed)  # the trainers' step 0
    rows = [("untrained net", network_method(cfg, build_model(cfg).eval()), cfg)]
    rows += [(p, peer_method(p, cfg), cfg) for p in PEERS if not missing_peer(p)]
    name, icp = prior_icp_baseline(cfg)
    rows += [("FPFH + RANSAC", fpfh_method(cfg), cfg), (name, icp, cfg)]
    rows.append(("GNSS prior", prior_method(), cfg))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, nargs="+", required=True)
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="20 pairs per world")
    ap.add_argument(
        "--checkpoints-only",
        action="store_true",
        help="score only the checkpoints (the other rows do not depend on them: a later "
        "checkpoint joins an earlier table on the same pairs)",
    )
    add_set_arg(ap, "a registration option for every checkpoint: --set registrar.views=3")
    add_json_arg(ap, "generalisation")
    args = ap.parse_args()
    set_threads(1)
    from bench.common import load_bench_config, test_pairs
    from direg_core.config import DiregConfig
    from direg_core.config_io import parse_overrides, with_overrides
    from direg_core.evaluation.evaluate import evaluate

    n = 20 if args.quick else args.pairs
    base = DiregConfig()
    trained = _trained(args.checkpoint, load_bench_config(None, parse_overrides(args.set)))
    rows = [(m, network_method(c, model), c) for m, c, model in trained]
    rows += [] if args.checkpoints_only else _others(base)
    # The GNSS 3x world also gets each checkpoint with the prior set for its receiver.
    wide = []
    for m, c, model in trained:
        cw = dataclasses.replace(
            c, ransac=dataclasses.replace(c.ransac, prior_sigma_m=GNSS_3X_PRIOR_SIGMA_M)
        )
        wide.append(
            (f"{m}, prior sigma {GNSS_3X_PRIOR_SIGMA_M:g} m", network_method(cw, model), cw)
        )
    figures: dict[str, dict[str, Any]] = {}
    for world, changes in WORLDS.items():
        _, pairs = test_pairs(with_overrides(base, changes), n)
        figures[world] = {"changes": changes, "pairs": len(pairs), "rows": {}}
        for m, method, c in rows + (wide if world == "GNSS 3x" else []):
            s, _ = evaluate(method, pairs, c, m, progress=False)
            figures[world]["rows"][m] = s
            print(f"{world}: {m}: RR {s['RR']:.3f}", flush=True)
    print(_table(figures))
    write_json(args, figures, pairs=n, overrides=args.set)


def _table(figures: dict[str, dict[str, Any]]) -> str:
    """RR per method (rows) and world (columns), then each world's drop from the default world
    (times per pair are the peers bench's, measured alone: ``bench.accuracy.peers``)."""
    worlds = list(figures)
    names = list(dict.fromkeys(m for w in worlds for m in figures[w]["rows"]))
    rows = []
    for m in names:
        rr = [figures[w]["rows"].get(m, {}).get("RR") for w in worlds]
        cells = [m] + ["" if r is None else f"{100 * r:.1f}" for r in rr]
        base = rr[0]
        drops = ["" if r is None or base is None else f"{100 * (base - r):+.1f}" for r in rr[1:]]
        rows.append(cells + [" / ".join(drops)])
    header = ["method"] + [f"{w} ({figures[w]['pairs']})" for w in worlds]
    return markdown_table(header + ["drop from default (points)"], rows)


if __name__ == "__main__":
    main()
