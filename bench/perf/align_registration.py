"""``direg align``'s registration stage: each scan's features once per chunk, against once per pair.

A chunk of ``align.batch_pairs`` pairs of one edge kind reads each scan once, and the registrar's
one batched forward computes each scan's features once however many of the chunk's pairs it is in
(``registrar.source_frame: own``: a scan's voxels are its own, whatever the pair's prior). This
registers the first ``--pairs`` pairs of every edge kind of the default fleet (the align bench's
6-drive store) in one process, alternately with that reuse and with features computed per pair
end (the registrar's cache off), ``--reps`` times each, and prints pairs/s and whether the poses
agree.

    python -m bench.perf.align_registration [--pairs 600] [--reps 2] [--checkpoint CKPT]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from bench.accuracy.align import _default_fleet
from bench.common import add_json_arg, write_json
from direg_core.config import DiregConfig
from direg_core.mapping.align import Fleet
from direg_core.mapping.config import AlignConfig
from direg_core.mapping.edges import Measured, edge_pairs, register_pairs
from direg_core.registrar import Registrar
from direg_core.store.scan_store import ScanStore


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pairs", type=int, default=600, help="pairs of each edge kind")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path, default=None, help="default: the align bench's")
    add_json_arg(ap, "align_registration")
    args = ap.parse_args()
    root, ckpt = _default_fleet(args.checkpoint)
    store = ScanStore(root)
    fleet = Fleet.of(store)
    cfg = dataclasses.replace(AlignConfig(), workers=1)
    rows, kinds = edge_pairs(fleet.table, DiregConfig().data.mining, cfg)
    sel = np.concatenate([np.flatnonzero(kinds == c)[: args.pairs] for c in np.unique(kinds)])
    rows, kinds = fleet.gid[rows[sel]].reshape(-1, 2), kinds[sel]
    print(f"{len(rows)} pairs of {len(np.unique(kinds))} edge kinds, {root}, {ckpt}", flush=True)
    caching = Registrar._caching
    rates: dict[str, list[float]] = {"features once per chunk": [], "features per pair": []}
    last: dict[str, Measured] = {}
    try:
        for _ in range(args.reps):
            for name in rates:
                Registrar._caching = caching if "chunk" in name else lambda self: False  # type: ignore[method-assign]
                t0 = time.perf_counter()
                last[name] = register_pairs(store, ckpt, rows, kinds, cfg, progress=False)
                rates[name].append(len(rows) / (time.perf_counter() - t0))
    finally:
        Registrar._caching = caching  # type: ignore[method-assign]
    print("| registration | pairs/s (each repetition) | registered |\n|---|---|---|")
    for name, r in rates.items():
        got = " / ".join(f"{x:.1f}" for x in r)
        print(f"| {name} | {got} | {int(last[name].ok.sum())} of {len(rows)} |")
    a, b = last.values()
    both = a.ok & b.ok
    dz = np.abs(a.z[both] - b.z[both]).max(axis=0) if both.any() else np.zeros(3)
    print(f"poses: {int((a.ok != b.ok).sum())} pairs registered by one only; max |dz| {dz}")
    write_json(args, {"pairs": len(rows), "pairs_per_s": rates, "max_dz": dz.tolist()})


if __name__ == "__main__":
    main()
