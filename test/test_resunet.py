"""The FCGF ResUNet on the pure-torch sparse conv: shapes, row alignment, batching, training."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from direg_core.config import DiregConfig, ModelConfig
from direg_core.config_io import load_config
from direg_core.errors import DiregInputError
from direg_core.model import ResUNet, build_model, extract_features
from direg_core.sparse import SparseTensor, batch_voxels
from direg_core.voxelize import Voxels, voxelize_points

SMALL = ModelConfig(
    encoder_channels=[8, 12, 16, 16],
    decoder_channels=[8, 8, 12, 16],
    conv1_kernel_size=3,
    out_channels=16,
)


def _cloud(dim: int, n: int, seed: int, channels: int = 1) -> Voxels:
    """A few hundred voxels of clustered points (structure at every stride of the UNet)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-20, 20, (8, dim))
    pts = centres[rng.integers(0, 8, n)] + rng.normal(scale=3.0, size=(n, dim))
    feats = rng.normal(size=(n, channels)).astype(np.float32)
    return voxelize_points(pts, feats, 1.0)


def _model(dim: int, cfg: ModelConfig = SMALL, channels: int = 1, seed: int = 0) -> ResUNet:
    torch.manual_seed(seed)
    return ResUNet(channels, dim, cfg)


@pytest.mark.parametrize("dim", [2, 3])
def test_output_rows_unit_norm_any_rotation(dim):
    model = _model(dim).eval()
    base = _cloud(dim, 600, seed=dim)
    for angle in (0.0, 0.7, 2.1):
        c, s = np.cos(angle), np.sin(angle)
        R = np.eye(dim)
        R[:2, :2] = [[c, -s], [s, c]]
        v = voxelize_points(base.points @ R.T, base.features, 1.0)
        (out,) = extract_features(model, [v], "cpu")
        assert out.shape == (len(v), SMALL.out_channels)
        assert not out.requires_grad
        torch.testing.assert_close(out.norm(dim=1), torch.ones(len(v)), rtol=0, atol=1e-5)


def test_fcgf_layout_2d():
    """The paper's ResUNetBN2C (the ``wide`` preset's widths): 32-64-128-256 encoder,
    64-64-64-128 decoder, 32-D output."""
    model = build_model(load_config("wide")).eval()
    assert model.enc1.conv.weight.shape == (25, 1, 32)  # conv1 kernel 5, 2-D, rcs channel
    assert model.enc4.conv.weight.shape == (9, 128, 256)
    assert model.dec4.conv.weight.shape == (9, 256, 128) and model.dec4.conv.transposed
    assert model.dec3.conv.weight.shape == (9, 128 + 128, 64)
    assert model.dec2.conv.weight.shape == (9, 64 + 64, 64)
    assert model.conv1_tr.weight.shape == (1, 64 + 32, 64)
    assert model.final.weight.shape == (1, 64, 32) and model.final.bias is not None
    (out,) = extract_features(model, [_cloud(2, 400, seed=5)], "cpu")
    assert out.shape[1] == 32


def test_default_layout_2d_is_fcgfs_with_narrower_coarse_levels():
    """The default: FCGF's layout, 64 and 128 channels at strides 4 and 8, decoder 64 wide."""
    model = build_model(DiregConfig()).eval()
    assert model.enc1.conv.weight.shape == (25, 1, 32)
    assert model.enc4.conv.weight.shape == (9, 64, 128)
    assert model.dec4.conv.weight.shape == (9, 128, 64) and model.dec4.conv.transposed
    assert model.final.weight.shape == (1, 64, 32)
    (out,) = extract_features(model, [_cloud(2, 400, seed=5)], "cpu")
    assert out.shape[1] == 32


def test_build_model_reads_voxel_config():
    cfg = DiregConfig()
    cfg.voxel.dim = 3
    cfg.voxel.feature_fields, cfg.voxel.feature_offset, cfg.voxel.feature_scale = [], [], []
    cfg.model = SMALL
    model = build_model(cfg)
    assert model.dim == 3 and model.in_channels == 1


@pytest.mark.parametrize("dim", [2, 3])
def test_rows_follow_input_order(dim):
    """Permuting the input voxels permutes the output rows the same way (eval mode)."""
    model = _model(dim).eval()
    v = _cloud(dim, 500, seed=10 + dim)
    perm = np.random.default_rng(0).permutation(len(v))
    vp = Voxels(
        v.coords[perm],
        v.points[perm],
        v.features[perm],
        v.kept[perm],
        v.point_to_voxel,
        v.voxel_size,
    )
    (a,) = extract_features(model, [v], "cpu")
    (b,) = extract_features(model, [vp], "cpu")
    torch.testing.assert_close(b, a[perm], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_eval_output_independent_of_batch(dim):
    model = _model(dim).eval()
    clouds = [_cloud(dim, 400, seed=s) for s in (1, 2, 3)]
    # The clouds overlap in space: only the batch index keeps them apart.
    alone = extract_features(model, clouds[:1], "cpu")[0]
    batched = extract_features(model, [clouds[2], clouds[0], clouds[1]], "cpu")
    assert [len(b) for b in batched] == [len(clouds[2]), len(clouds[0]), len(clouds[1])]
    torch.testing.assert_close(batched[1], alone, rtol=1e-5, atol=1e-5)


def test_backward_step_changes_weights_deterministically():
    def one_step() -> dict[str, torch.Tensor]:
        model = _model(2, seed=3).train()
        opt = torch.optim.SGD(model.parameters(), lr=0.1)
        before = copy.deepcopy(model.state_dict())
        feats = extract_features(
            model, [_cloud(2, 300, seed=7), _cloud(2, 300, seed=8)], "cpu", grad=True
        )
        # Pull the two clouds' mean descriptors apart: every layer feeds the output.
        loss = (feats[0].mean(0) * feats[1].mean(0)).sum() + feats[0].std(0).sum()
        opt.zero_grad()
        loss.backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
        opt.step()
        after = model.state_dict()
        for name, _p in model.named_parameters():
            assert not torch.equal(before[name], after[name]), f"{name} did not change"
        # BatchNorm running statistics moved too (train mode).
        assert not torch.equal(
            before["enc1.norm.bn.running_mean"], after["enc1.norm.bn.running_mean"]
        )
        return {k: v.clone() for k, v in after.items()}

    a, b = one_step(), one_step()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_norm_groups_equal_one_forward_per_group():
    """One train-mode forward with ``norm_groups`` gives what one forward per group gives: the
    features, the gradients and the BatchNorm running statistics (as the student's step needs)."""
    clouds = [_cloud(2, 300, seed=s) for s in (11, 12, 13, 14, 15)]
    groups = (2, 3)

    def run(grouped: bool) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
        model = _model(2, seed=9).train()
        if grouped:
            feats = extract_features(model, clouds, "cpu", grad=True, norm_groups=groups)
        else:
            feats = extract_features(model, clouds[:2], "cpu", grad=True)
            feats += extract_features(model, clouds[2:], "cpu", grad=True)
        # A loss that ties the two groups, so every gradient depends on both.
        (feats[0].mean(0) * feats[4].mean(0)).sum().backward()
        state = {k: v.clone() for k, v in model.state_dict().items()}
        state.update({f"grad.{n}": p.grad.clone() for n, p in model.named_parameters()})
        return [f.detach() for f in feats], state

    (f_one, s_one), (f_sep, s_sep) = run(True), run(False)
    for a, b in zip(f_one, f_sep):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert s_one.keys() == s_sep.keys()
    for k in s_one:
        torch.testing.assert_close(s_one[k], s_sep[k], rtol=1e-4, atol=1e-6, msg=k)
    # Not a no-op: the whole batch as one group normalises differently.
    whole = extract_features(_model(2, seed=9).train(), clouds, "cpu")
    assert not torch.allclose(whole[0], f_one[0], atol=1e-3)


def test_norm_groups_must_cover_the_batch():
    clouds = [_cloud(2, 50, seed=s) for s in (1, 2, 3)]
    for bad in [(1, 1), (2, 2), (3, 0)]:
        with pytest.raises(DiregInputError, match="norm_groups"):
            batch_voxels(clouds, norm_groups=bad)


def test_gradcheck_tiny_network():
    """Finite differences through the whole UNet (every conv kind, BN, skip links), float64."""
    cfg = ModelConfig(
        encoder_channels=[2, 2, 3, 3],
        decoder_channels=[2, 2, 2, 3],
        conv1_kernel_size=3,
        out_channels=3,
        normalize_feature=True,
    )
    model = _model(2, cfg).double().eval()
    v = _cloud(2, 60, seed=4)
    x = batch_voxels([v])
    feats = x.feats.double().requires_grad_(True)

    def f(inp: torch.Tensor) -> torch.Tensor:
        return model(SparseTensor(x.coords, inp, 1, x.cache))

    assert torch.autograd.gradcheck(f, (feats,), eps=1e-6, atol=1e-5)


def test_single_voxel_cloud_trains():
    """A one-voxel cloud reaches a one-voxel coarse level; BatchNorm must not raise."""
    model = _model(2).train()
    v = voxelize_points(np.zeros((1, 2)), np.ones((1, 1), np.float32), 1.0)
    (out,) = extract_features(model, [v], "cpu", grad=True)
    assert out.shape == (1, SMALL.out_channels)
    out.sum().backward()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    model = _model(3).eval()
    clouds = [_cloud(3, 500, seed=s) for s in (1, 2)]
    cpu = extract_features(model, clouds, "cpu")
    gpu = extract_features(model.cuda(), clouds, "cuda")
    for a, b in zip(cpu, gpu):
        assert b.device.type == "cuda"
        torch.testing.assert_close(b.cpu(), a, rtol=1e-4, atol=1e-4)


def _randomise_norms(model: ResUNet, seed: int) -> None:
    """BatchNorm statistics and affine parameters far from their initial (identity) values."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)):
            assert bn.running_mean is not None and bn.running_var is not None
            bn.running_mean.copy_(torch.randn(bn.num_features, generator=g))
            bn.running_var.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
            bn.weight.copy_(torch.rand(bn.num_features, generator=g) + 0.5)
            bn.bias.copy_(torch.randn(bn.num_features, generator=g))


def test_inference_folds_batchnorm_into_the_convs_and_refolds_after_every_update() -> None:
    """In eval mode without autograd every conv-BN pair runs as one conv with the BN folded in:
    the features of the conv-then-BN forward (with autograd) to float rounding, and again after
    an in-place update of the weights (an EMA step), a BN statistic, or a state_dict load."""
    model = _model(2, seed=3).eval()
    _randomise_norms(model, 0)
    x = _cloud(2, 400, seed=1)

    def both() -> tuple[torch.Tensor, torch.Tensor]:
        (folded,) = extract_features(model, [x], "cpu")
        (plain,) = extract_features(model, [x], "cpu", grad=True)
        return folded, plain.detach()

    folded, plain = both()
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-6)
    assert model.enc1.norm._folded is not None  # the inference forward took the folded path
    with torch.no_grad():
        model.enc2.conv.weight.mul_(0.5)  # an EMA step is an in-place update like this
        model.dec3.block.norm1.bn.running_var.mul_(3.0)
    folded2, plain2 = both()
    torch.testing.assert_close(folded2, plain2, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(folded2, folded, atol=1e-3)  # the update changed the features
    other = _model(2, seed=4).eval()
    _randomise_norms(other, 1)
    model.load_state_dict(other.state_dict())
    folded3, _ = both()
    (ref,) = extract_features(other, [x], "cpu", grad=True)
    torch.testing.assert_close(folded3, ref.detach(), rtol=1e-5, atol=1e-6)


def test_a_model_made_in_inference_mode_folds_without_a_cache() -> None:
    """Parameters made under ``torch.inference_mode`` have no version counter, so nothing tells
    when they change: the fold is recomputed every forward, and the features stay right."""
    ref = _model(2, seed=5).eval()
    _randomise_norms(ref, 2)
    with torch.inference_mode():
        model = _model(2, seed=6).eval()
        model.load_state_dict(ref.state_dict())
    x = _cloud(2, 300, seed=2)
    (got,) = extract_features(model, [x], "cpu")
    (want,) = extract_features(ref, [x], "cpu", grad=True)
    torch.testing.assert_close(got, want.detach(), rtol=1e-5, atol=1e-6)
    assert model.enc1.norm._folded is None
