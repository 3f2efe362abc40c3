"""The labeller's pool: candidates labelled a chunk at a time, the first usable ones kept."""

from __future__ import annotations

import numpy as np
import pytest

from direg_core.training.labelling import first_usable, next_chunk_size
from direg_core.training.pseudo_labels import PoseLabel


def test_chunks_after_the_first_ask_for_what_the_usable_share_says_is_missing():
    assert next_chunk_size(8, kept=0, labelled=0, usable=0) == 8
    assert next_chunk_size(8, kept=5, labelled=8, usable=5) == 5  # 3 missing at 5 / 8 usable
    assert next_chunk_size(8, kept=7, labelled=8, usable=7) == 2
    assert next_chunk_size(8, kept=0, labelled=8, usable=0) == 8  # none usable: a whole batch
    assert next_chunk_size(8, kept=1, labelled=8, usable=1) == 8  # never more than a batch


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("share", [0.2, 0.5, 0.8, 1.0])
def test_the_kept_pairs_are_the_first_usable_ones_of_the_whole_pool(seed, share):
    rng = np.random.default_rng(seed)
    idx = rng.permutation(100)[:24]  # batch 8 x label_pool 3
    usable = {int(i): bool(rng.random() < share) for i in idx}
    chunks: list[int] = []

    def label_chunk(chunk):
        chunks.append(len(chunk))
        return [int(i) for i in chunk], [PoseLabel(np.eye(3), usable=usable[int(i)]) for i in chunk]

    kept, made = first_usable(idx, 8, False, label_chunk)
    assert [i for i, _ in kept] == [int(i) for i in idx if usable[int(i)]][:8]
    assert all(lab.usable for _, lab in kept) and len(made) == sum(chunks) <= len(idx)
    assert chunks[0] == 8 and all(c <= 8 for c in chunks)
    # Labelling stopped at the first chunk that filled the batch (or at the pool's end).
    before_last = sum(chunks[:-1])
    assert sum(usable[int(i)] for i in idx[:before_last]) < 8


def test_accept_all_keeps_the_first_batch_whatever_its_labels():
    idx = np.arange(8)
    kept, made = first_usable(
        idx, 8, True, lambda c: (list(c), [PoseLabel(np.eye(3), usable=False) for _ in c])
    )
    assert [int(i) for i, _ in kept] == list(range(8)) and len(made) == 8


def test_second_choices_fill_the_batch_only_where_the_pool_has_too_few_first_choices():
    def pool(preferred):
        def label_chunk(chunk):
            return [int(i) for i in chunk], [
                PoseLabel(np.eye(3), preferred=preferred[int(i)]) for i in chunk
            ]

        return label_chunk

    idx = np.arange(24)
    late = [i % 4 != 0 for i in range(24)]  # three in four first choices: the batch fills
    kept, made = first_usable(idx, 8, False, pool(late))
    assert [i for i, _ in kept] == [i for i in range(24) if late[i]][:8] and len(made) < 24
    early = [i in (5, 17) for i in range(24)]  # two first choices in the whole pool
    kept, made = first_usable(idx, 8, False, pool(early))
    assert [i for i, _ in kept] == [5, 17, 0, 1, 2, 3, 4, 6] and len(made) == 24
