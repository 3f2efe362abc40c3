"""Feature nearest-neighbour correspondences (faiss and torch backends)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import direg_core.matching as matching
from direg_core.errors import DiregInputError
from direg_core.matching import faiss_available, feature_correspondences, nearest_only

BACKENDS = ["torch"] + (["faiss"] if faiss_available() else [])


def brute_force(fs: np.ndarray, ft: np.ndarray) -> np.ndarray:
    d = ((fs[:, None, :].astype(np.float64) - ft[None].astype(np.float64)) ** 2).sum(-1)
    return d.argmin(1)


def features(rng, n, c=32):
    f = rng.normal(size=(n, c)).astype(np.float32)
    return f / np.linalg.norm(f, axis=1, keepdims=True)  # the network's features are L2-normalised


@pytest.mark.parametrize("backend", BACKENDS + ["auto"])
def test_matches_brute_force_nearest_neighbour(backend):
    rng = np.random.default_rng(0)
    fs, ft = features(rng, 300), features(rng, 450)
    corr = feature_correspondences(fs, ft, backend)
    assert corr.shape == (300, 2) and corr.dtype == np.int64
    np.testing.assert_array_equal(corr[:, 0], np.arange(300))  # every source row, in order
    np.testing.assert_array_equal(corr[:, 1], brute_force(fs, ft))


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovers_a_permutation_from_torch_input(backend):
    rng = np.random.default_rng(1)
    ft = features(rng, 500)
    perm = rng.permutation(500)[:200]
    fs = torch.from_numpy(ft[perm] + 1e-3 * rng.normal(size=(200, 32)).astype(np.float32))
    fs.requires_grad_(True)  # features straight from a network: no grad is needed or kept
    corr = feature_correspondences(fs, torch.from_numpy(ft), backend)
    np.testing.assert_array_equal(corr[:, 1], perm)


def test_source_to_target_is_not_mutual():
    # Two source features with the same nearest target both keep it (no mutual filter).
    ft = np.array([[0.0, 0.0], [10.0, 10.0]], np.float32)
    fs = np.array([[0.1, 0.0], [0.0, 0.1], [9.0, 9.0]], np.float32)
    for b in BACKENDS:
        np.testing.assert_array_equal(feature_correspondences(fs, ft, b)[:, 1], [0, 0, 1])


def test_torch_chunking_gives_the_same_answer(monkeypatch):
    rng = np.random.default_rng(2)
    fs, ft = features(rng, 257), features(rng, 100)
    full = feature_correspondences(fs, ft, "torch")
    monkeypatch.setattr(matching, "_TORCH_CHUNK_ELEMENTS", 1000)  # 10 source rows per chunk
    np.testing.assert_array_equal(feature_correspondences(fs, ft, "torch"), full)


def test_auto_prefers_faiss_on_cpu(monkeypatch):
    if not faiss_available():
        pytest.skip("faiss not installed")
    called = []
    real = matching._nn_faiss
    monkeypatch.setattr(matching, "_nn_faiss", lambda a, b, k: called.append(1) or real(a, b, k))
    rng = np.random.default_rng(3)
    feature_correspondences(features(rng, 5), features(rng, 5))
    assert called


def test_missing_faiss_falls_back_or_explains(monkeypatch):
    monkeypatch.setattr(matching, "faiss", None)
    rng = np.random.default_rng(4)
    fs, ft = features(rng, 20), features(rng, 30)
    np.testing.assert_array_equal(
        feature_correspondences(fs, ft, "auto")[:, 1], brute_force(fs, ft)
    )
    with pytest.raises(DiregInputError, match="faiss"):
        feature_correspondences(fs, ft, "faiss")


@pytest.mark.parametrize(
    "fs,ft,match",
    [
        (np.zeros((0, 32), np.float32), np.zeros((5, 32), np.float32), "f_src"),
        (np.zeros((5, 32), np.float32), np.zeros((0, 32), np.float32), "f_tgt"),
        (torch.zeros(0, 32), torch.zeros(5, 32), "f_src"),
        (np.zeros(32, np.float32), np.zeros((5, 32), np.float32), "f_src"),
        (np.zeros((5, 16), np.float32), np.zeros((5, 32), np.float32), "width"),
        (np.full((5, 32), np.nan, np.float32), np.zeros((5, 32), np.float32), "NaN"),
    ],
)
def test_bad_input_raises(fs, ft, match):
    with pytest.raises(DiregInputError, match=match):
        feature_correspondences(fs, ft)


def test_unknown_backend_raises():
    with pytest.raises(DiregInputError, match="backend"):
        feature_correspondences(np.zeros((2, 3)), np.zeros((2, 3)), "annoy")


@pytest.mark.parametrize("backend", BACKENDS)
def test_top_k_lists_the_k_nearest_nearest_first(backend):
    rng = np.random.default_rng(7)
    fs, ft = features(rng, 40), features(rng, 60)
    corr = feature_correspondences(fs, ft, backend, k=4)
    d = ((fs[:, None] - ft[None]) ** 2).sum(-1)
    assert corr.shape == (160, 2)
    np.testing.assert_array_equal(corr[:, 0], np.repeat(np.arange(40), 4))
    np.testing.assert_array_equal(corr[:, 1].reshape(40, 4), np.argsort(d, 1)[:, :4])
    # the nearest of each source is the k = 1 answer, which is what IR and FMR use
    np.testing.assert_array_equal(nearest_only(corr), feature_correspondences(fs, ft, backend))


def test_top_k_is_capped_by_the_target_and_checked():
    rng = np.random.default_rng(8)
    fs, ft = features(rng, 10), features(rng, 3)
    assert feature_correspondences(fs, ft, k=12).shape == (30, 2)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(DiregInputError, match="top_k"):
            feature_correspondences(fs, ft, k=bad)
