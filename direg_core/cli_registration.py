"""`direg register`, `eval` and `align`: the verbs that register with a trained checkpoint.

Each takes the checkpoint's configuration; ``--set`` overrides its registration settings only
(``config_io.REGISTRATION_SECTIONS``), anything else is refused by name.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from direg_core.config_io import load_config, parse_overrides
from direg_core.errors import DiregError


def _checkpoint_overrides(args: argparse.Namespace, command: str) -> dict[str, Any]:
    """``--set`` of a command that registers with ``--checkpoint``: registration settings only
    (the checkpoint's config holds the rest), anything else refused by name."""
    from direg_core.config_io import registration_overrides

    return registration_overrides(parse_overrides(getattr(args, "set", None)), command)


def _matrix_str(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v: .6f}" for v in row) for row in T)


def cmd_register(args: argparse.Namespace) -> int:
    from direg_core.io.files import load_cloud, load_matrix_txt
    from direg_core.registrar import Registrar
    from direg_core.training.checkpoint import load_model_for_inference

    overrides = _checkpoint_overrides(args, "direg register --checkpoint")
    cfg, model = load_model_for_inference(args.checkpoint, args.device, overrides=overrides)
    fields = tuple(cfg.voxel.feature_fields)
    source = load_cloud(args.source, feature_names=fields, dim=cfg.voxel.dim)
    target = load_cloud(args.target, feature_names=fields, dim=cfg.voxel.dim)
    prior = load_matrix_txt(args.prior) if args.prior else None  # None: no prior to gate by
    reg = Registrar(cfg, model, args.device).register(source, target, prior)
    out = {
        "T_target_from_source": reg.T_target_from_source.tolist(),
        "inlier_ratio": reg.inlier_ratio,
        "num_correspondences": reg.num_correspondences,
        "num_inliers": reg.num_inliers,
        "ok": reg.ok,
        "reason": reg.reason,
        "runtime_s": reg.runtime_s,
        # null where the solver cannot tell (3-D): strict JSON has no NaN
        "ambiguity": None if np.isnan(reg.ambiguity) else reg.ambiguity,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print("T_target_from_source =")
        print(_matrix_str(reg.T_target_from_source))
        print(f"inlier_ratio = {reg.inlier_ratio:.4f}")
        print(f"correspondences = {reg.num_correspondences} ({reg.num_inliers} inliers)")
        if not np.isnan(reg.ambiguity):
            print(f"ambiguity = {reg.ambiguity:.3f} (best rival pose's inliers / this pose's)")
        if not reg.ok:
            print(f"warning: registration not trusted: {reg.reason}", file=sys.stderr)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from direg_core.evaluation.evaluate import evaluate, fpfh_method, learned_method, prior_method
    from direg_core.evaluation.metrics import format_table
    from direg_core.io.files import load_pairs_csv

    if args.checkpoint is None and args.method is None:
        raise DiregError("give --checkpoint CKPT or --method fpfh|prior|kiss-matcher|small-gicp")
    if args.checkpoint is not None:
        from direg_core.registrar import Registrar
        from direg_core.training.checkpoint import load_model_for_inference

        if args.config is not None:
            raise DiregError(
                "direg eval --checkpoint registers with the checkpoint's own config; --config "
                "does not apply (change a registration setting with --set, e.g. "
                "--set registrar.views=3)"
            )
        overrides = _checkpoint_overrides(args, "direg eval --checkpoint")
        cfg, model = load_model_for_inference(args.checkpoint, args.device, overrides=overrides)
        method, label = learned_method(Registrar(cfg, model, args.device)), "direg"
    else:
        from direg_core.evaluation.peers import PEERS, peer_method

        cfg = load_config(args.config, parse_overrides(args.set))
        label = args.method
        if args.method in PEERS:
            method = peer_method(args.method, cfg)
        else:
            method = fpfh_method(cfg) if args.method == "fpfh" else prior_method()
    if args.rte is not None:
        cfg.eval.rte_threshold = args.rte
    if args.rre is not None:
        cfg.eval.rre_threshold_deg = args.rre
    pairs = load_pairs_csv(
        args.pairs, feature_names=tuple(cfg.voxel.feature_fields), dim=cfg.voxel.dim
    )
    summary, records = evaluate(method, pairs, cfg, label)
    print(format_table({label: summary}))
    print(
        f"(success: RTE < {cfg.eval.rte_threshold} m and RRE < {cfg.eval.rre_threshold_deg} deg; "
        f"FMR: inlier ratio > {cfg.eval.fmr_inlier_ratio} at {cfg.eval.fmr_inlier_distance} m)"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "method": label,
                    "summary": summary,
                    "pairs": [
                        {
                            "name": r.name,
                            "T_est": np.asarray(r.T_est).tolist(),
                            "inlier_ratio": r.inlier_ratio,
                            "runtime_s": r.runtime_s,
                            "num_correspondences": r.num_correspondences,
                        }
                        for r in records
                    ],
                },
                indent=2,
            )
        )
    return 0


def cmd_align(args: argparse.Namespace) -> int:
    from direg_core.config_io import REGISTRATION_SECTIONS
    from direg_core.mapping.align import align_store
    from direg_core.mapping.report import report_line
    from direg_core.store.index import index_recordings
    from direg_core.store.scan_store import ScanStore, is_store

    # --set of the registration sections applies to the checkpoint's config (how each pair is
    # registered), the rest (align.*, data.*) to this command's.
    overrides = parse_overrides(args.set)
    registration = {k: v for k, v in overrides.items() if k in REGISTRATION_SECTIONS}
    cfg = load_config(
        args.config, {k: v for k, v in overrides.items() if k not in REGISTRATION_SECTIONS}
    )
    out = Path(args.out)
    sources = [Path(s) for s in args.sources]
    if len(sources) == 1 and is_store(sources[0]):
        store = ScanStore(sources[0])
    elif any(is_store(s) for s in sources):
        raise DiregError("give one scan store, or recordings (not both)")
    else:  # recordings: indexed once into OUT/store (a later run reuses it)
        print(index_recordings(sources, out / "store", cfg.data, workers=cfg.align.workers))
        store = ScanStore(out / "store")
    result = align_store(
        store, args.checkpoint, out, cfg.align, cfg.data.mining, args.device,
        registration=registration,
    )  # fmt: skip
    print(report_line(result.summary, out))
    return 0
