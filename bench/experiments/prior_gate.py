"""What the 2-D RANSAC prior gate (``ransac.max_correction_m`` / ``max_correction_deg``) and ICP
refinement after RANSAC (``icp``, at tau_1 = 1 m; register_node's ``icp_max_distance_m``) buy.

On the default simulated world's test tiles, scores an untrained network + RANSAC (the gate acts on
RANSAC alone, so any model shows it) on consecutive scans of one drive (the register_node case,
prior = relative GNSS pose) and on cross-drive pairs (the training case), with the gate off (the
paper's global search) and at two widths, each without ICP (the paper's radar setting) and with it.

    python -m bench.experiments.prior_gate [--pairs 120] [--threads 1] [--checkpoint CKPT]

With ``--checkpoint`` a trained model is scored beside the untrained one. The config is
``--config`` (default: the built-in defaults; ``--config paper``: the paper's settings).
"""

from __future__ import annotations

import argparse
import copy
import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bench.common import (
    add_config_arg,
    add_json_arg,
    add_threads_arg,
    checkpoint_step,
    config_label,
    load_bench_config,
    set_threads,
    write_json,
)
from direg_core.evaluation.evaluate import evaluate, icp_refined, learned_method, prior_method
from direg_core.evaluation.metrics import format_table
from direg_core.io.pairs import mine_pairs
from direg_core.model import build_model
from direg_core.registrar import Registrar
from direg_core.sources import simulated_scans
from direg_core.training.checkpoint import load_model_for_inference

GATES = {
    "consecutive": [(0.0, 0.0), (2.0, 3.0), (1.0, 2.0)],
    "cross-drive": [(0.0, 0.0), (15.0, 15.0), (10.0, 10.0)],
}


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=120, help="pairs per kind")
    add_threads_arg(ap)
    ap.add_argument("--checkpoint", type=Path, help="also score this trained model")
    add_config_arg(ap)
    add_json_arg(ap, "prior_gate")
    args = ap.parse_args()
    set_threads(args.threads)
    cfg = load_bench_config(args.config)
    splits = mine_pairs(simulated_scans(cfg), replace(cfg.data.mining, within_drive_gaps=[1]))
    rng = np.random.default_rng(0)
    kinds = {
        "consecutive": [p for p in splits["test"] if p.source.drive == p.target.drive],
        "cross-drive": [p for p in splits["test"] if p.source.drive != p.target.drive],
    }
    kinds = {
        k: [v[i] for i in rng.choice(len(v), min(args.pairs, len(v)), replace=False)]
        for k, v in kinds.items()
    }
    torch.manual_seed(cfg.train.seed)
    models = {"untrained net": (cfg, build_model(cfg).eval())}
    steps: dict[str, int | None] = {"untrained net": 0}
    if args.checkpoint:
        name = f"trained ({args.checkpoint.parent.name})"
        models[name] = load_model_for_inference(args.checkpoint)
        steps[name] = checkpoint_step(args.checkpoint)
    rows: dict[str, dict] = {}
    for kind, pairs in kinds.items():
        s, _ = evaluate(prior_method(), pairs, cfg, kind, progress=False)
        rows[f"{kind}: GNSS prior alone"] = s
        for name, (mcfg, net) in models.items():
            for (gate_m, gate_deg), with_icp in itertools.product(GATES[kind], (False, True)):
                c = copy.deepcopy(icp_refined(mcfg) if with_icp else mcfg)  # icp_refined is shallow
                c.ransac.max_correction_m, c.ransac.max_correction_deg = gate_m, gate_deg
                s, _ = evaluate(learned_method(Registrar(c, net)), pairs, c, kind, progress=False)
                label = "off" if gate_m == 0 else f"{gate_m:g} m / {gate_deg:g} deg"
                label += (
                    f", ICP {c.icp.max_correspondence_distance:g} m" if with_icp else ", no ICP"
                )
                rows[f"{kind}: {name}, gate {label}"] = {**s, "steps": steps[name]}
                print(f"{kind} {name} gate {label}: RR {s['RR']:.3f}", flush=True)
    print()
    print(format_table(rows))
    write_json(
        args, rows, config=config_label(args.config), pairs={k: len(v) for k, v in kinds.items()}
    )


if __name__ == "__main__":
    main()
