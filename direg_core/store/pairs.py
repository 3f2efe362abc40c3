"""Pairs over a scan store: mined once into ``STORE/pairs/``, read one pair at a time.

``mine_store`` runs the mining rules (``io.mining``) on the store's coarse poses and writes, per
split, the (source, target) global scan ids with the mining settings and the drive list they were
mined on (``mining.json``): training from the store then starts without re-reading recordings,
and a store that gained drives, or a run with other mining settings, mines again.
``StorePairs`` is a ``Sequence[ScanPair]`` that reads the two scans of a pair when asked.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import uuid
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, overload

import numpy as np

from direg_core.cloud import ScanPair
from direg_core.config import PairMiningConfig
from direg_core.io.mining import SPLITS, mine_ids
from direg_core.io.pairs import make_pair
from direg_core.store.scan_store import NpyRows, ScanStore, StoreError, write_json

PAIRS_DIR = "pairs"
MINING_FILE = "mining.json"


def _mining_key(store: ScanStore, cfg: PairMiningConfig) -> dict[str, Any]:
    return {"mining": dataclasses.asdict(cfg), "drives": store.drive_key()}


def mined_for(store: ScanStore, cfg: PairMiningConfig) -> bool:
    """Whether ``STORE/pairs`` holds pairs mined with ``cfg`` over the store's current drives."""
    f = store.root / PAIRS_DIR / MINING_FILE
    if not f.is_file():
        return False
    saved = json.loads(f.read_text())
    return {k: saved.get(k) for k in ("mining", "drives")} == json.loads(
        json.dumps(_mining_key(store, cfg))
    )


def mine_store(store: ScanStore, cfg: PairMiningConfig) -> dict[str, int]:
    """Mine the store's pairs with ``cfg`` into ``STORE/pairs`` (replaced whole); pair counts."""
    t0 = time.perf_counter()
    table = store.table()
    ids = mine_ids(table, cfg)
    # Table rows are global ids: the table lists the drives in the store's order.
    tmp = store.root / f".{PAIRS_DIR}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    for split, rows in ids.items():
        np.save(tmp / f"{split}.npy", rows.astype(np.int64))
    counts = {k: len(v) for k, v in ids.items()}
    write_json(
        tmp / MINING_FILE,
        {
            **_mining_key(store, cfg),
            "pairs": counts,
            "scans": len(table),
            "time_s": time.perf_counter() - t0,
        },
    )
    final = store.root / PAIRS_DIR
    old = None
    if final.exists():
        old = store.root / f".{PAIRS_DIR}-old-{uuid.uuid4().hex[:8]}"
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return counts


class StorePairs(Sequence[ScanPair]):
    """One split's pairs of a store, each built from its two scans when indexed.

    Memory is O(1) in the store's size: pair rows and scans are read from disk (the last
    ``cache`` pairs are kept, since a training step asks for each of its pairs several times).
    Pickles as (store path, split).
    """

    def __init__(self, store: ScanStore | str | Path, split: str, cache: int = 64) -> None:
        self.store = store if isinstance(store, ScanStore) else ScanStore(store)
        if split not in SPLITS:
            raise StoreError(f"unknown split {split!r}; one of {', '.join(SPLITS)}")
        path = self.store.root / PAIRS_DIR / f"{split}.npy"
        if not path.is_file():
            raise StoreError(
                f"{self.store.root} has no mined pairs ({path}); `direg index` or "
                "`direg train --data STORE` mines them"
            )
        self.split, self.cache_size = split, cache
        self.rows = NpyRows.open(path)
        self._cache: OrderedDict[int, ScanPair] = OrderedDict()

    def __reduce__(self) -> tuple[Any, ...]:
        return (StorePairs, (self.store.root, self.split, self.cache_size))

    def __len__(self) -> int:
        return len(self.rows)

    def ids(self, i: int) -> tuple[int, int]:
        """(source, target) global scan ids of pair ``i``."""
        a, b = self.rows.read(i, i + 1)[0].tolist()
        return int(a), int(b)

    @overload
    def __getitem__(self, i: int) -> ScanPair: ...
    @overload
    def __getitem__(self, i: slice) -> list[ScanPair]: ...
    def __getitem__(self, i: int | slice) -> ScanPair | list[ScanPair]:
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"pair {i} out of range ({len(self)} {self.split} pairs)")
        hit = self._cache.get(i)
        if hit is not None:
            self._cache.move_to_end(i)
            return hit
        a, b = self.ids(i)
        pair = make_pair(self.store.scan(a), self.store.scan(b))
        self._cache[i] = pair
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return pair


def store_splits(
    root: str | Path, cfg: PairMiningConfig, mine: bool = True
) -> dict[str, StorePairs]:
    """Every split of the store at ``root``, mining first where the pairs are missing or were
    mined with other settings or drives (``mine=False``: an error instead)."""
    store = ScanStore(root)
    if len(store) == 0:
        raise StoreError(f"{store.root} holds no complete drive; index recordings into it first")
    if not mined_for(store, cfg):
        if not mine:
            raise StoreError(f"{store.root}: pairs missing or mined with other data.mining")
        mine_store(store, cfg)
    return {split: StorePairs(store, split) for split in SPLITS}
