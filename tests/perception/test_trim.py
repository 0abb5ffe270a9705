"""Algorithm 1: the S_total criterion on hand-made filters, and pruning surgery."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch_pruning as tp
from torch import nn

from perception.student import FreeSpaceStudent, StudentConfig
from perception.trim import (
    TotalScoreImportance,
    TrimConfig,
    count_macs,
    filter_scores,
    importance_terms,
    prunable_groups,
    recalibrate_batchnorm,
    select_filters_to_remove,
    trim,
    trim_round,
)

CLASSES = ["walkway", "road", "curb line", "obstacle"]


def _small() -> FreeSpaceStudent:
    torch.manual_seed(0)
    return FreeSpaceStudent(CLASSES, StudentConfig(widths=(12, 16, 16, 16), decoder_width=16))


def test_terms_hand_case() -> None:
    w = np.array([[1.0, 0.0], [0.0, 2.0]])
    t = importance_terms(w)
    np.testing.assert_allclose(t["l1"], [1, 2])
    np.testing.assert_allclose(t["l2"], [1, 2])
    np.testing.assert_allclose(t["euclidean"], [np.sqrt(5), np.sqrt(5)])
    np.testing.assert_allclose(t["cosine"], [1, 1])
    # normalised by the layer means: l1 [2/3, 4/3], l2 the same, both distances 1
    np.testing.assert_allclose(filter_scores(w), [2 / 3 + 2 / 3 + 2, 4 / 3 + 4 / 3 + 2])


def test_duplicated_filter_removed_first_and_only_once() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=(12, 27))
    w[7] = w[3]
    first = select_filters_to_remove(w, 1)
    assert first[0] in (3, 7)
    three = select_filters_to_remove(w, 3)
    assert three[0] in (3, 7)
    assert not {3, 7} <= set(three), "the twin of a removed duplicate is no longer redundant"


def test_zero_filter_removed_first() -> None:
    rng = np.random.default_rng(2)
    w = rng.normal(size=(10, 18))
    w[5] = 0.0
    assert select_filters_to_remove(w, 1) == [5]
    assert int(np.argmin(filter_scores(w))) == 5


def test_scores_are_scale_invariant_and_near_duplicate_is_low() -> None:
    rng = np.random.default_rng(3)
    w = rng.normal(size=(16, 9))
    w[2] = w[9] + 1e-3 * rng.normal(size=9)
    np.testing.assert_allclose(filter_scores(w), filter_scores(10.0 * w), rtol=1e-9)
    assert set(np.argsort(filter_scores(w))[:2]) == {2, 9}


def test_importance_subclass_matches_numpy_criterion() -> None:
    model = _small().eval()
    _dg, groups = prunable_groups(model, torch.zeros(1, 3, 32, 32))
    assert len(groups) == 10  # every conv except the head
    assert all(g[0].dep.target.module is not model.head for g in groups)
    imp = TotalScoreImportance()
    assert isinstance(imp, tp.importance.Importance)
    g = next(g for g in groups if g[0].dep.target.module is model.encoder.stem[0])
    w = model.encoder.stem[0].weight.detach().numpy().reshape(12, -1)
    np.testing.assert_allclose(imp(g).numpy(), filter_scores(w), rtol=1e-5)


def _conv_macs(model: nn.Module, h: int, w: int) -> int:
    """MACs of the convolutions, counted by hand from channel counts and output sizes."""
    total = []

    def hook(m: nn.Conv2d, _inp: tuple, out: torch.Tensor) -> None:
        kh, kw = m.kernel_size
        total.append(out.shape[2] * out.shape[3] * m.out_channels * m.in_channels * kh * kw)
        if m.bias is not None:
            total.append(out.numel())

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        model(torch.zeros(1, 3, h, w))
    for x in hs:
        x.remove()
    return int(sum(total))


def test_pruned_forward_valid_and_flops_drop_matches_count() -> None:
    model = _small().eval()
    before = {n: m.out_channels for n, m in model.named_modules() if isinstance(m, nn.Conv2d)}
    macs0, params0 = tp.utils.count_ops_and_params(model, torch.zeros(1, 3, 96, 128))
    conv0 = _conv_macs(model, 96, 128)
    removed = trim_round(model, torch.zeros(1, 3, 32, 32), filters_per_round=3, min_channels=4)
    after = {n: m.out_channels for n, m in model.named_modules() if isinstance(m, nn.Conv2d)}
    assert set(removed) == set(before) - {"head"}
    for name, idxs in removed.items():
        assert len(idxs) == 3 and after[name] == before[name] - 3
    assert after["head"] == len(CLASSES)
    x = torch.rand(2, 3, 96, 128)
    with torch.no_grad():
        y = model(x)
    assert y.shape == (2, len(CLASSES), 96, 128) and torch.isfinite(y).all()
    macs1, params1 = tp.utils.count_ops_and_params(model, torch.zeros(1, 3, 96, 128))
    conv1 = _conv_macs(model, 96, 128)
    _, _, layer_flops, _ = tp.utils.count_ops_and_params(
        model, torch.zeros(1, 3, 96, 128), layer_wise=True
    )
    tp_conv = sum(v for m, v in layer_flops.items() if isinstance(m, nn.Conv2d) and v)
    assert tp_conv == conv1
    drop = macs0 - macs1
    assert drop > 0 and params1 < params0
    # the convolutions account for the drop, up to the BatchNorm/ReLU elementwise terms
    assert abs(drop - (conv0 - conv1)) <= 0.05 * drop


def test_min_channels_respected() -> None:
    model = _small().eval()
    removed = trim_round(model, torch.zeros(1, 3, 32, 32), filters_per_round=3, min_channels=11)
    assert "encoder.stem.0" in removed and len(removed["encoder.stem.0"]) == 1
    assert "encoder.stage4.0.0" in removed  # 16 -> 13
    removed = trim_round(model, torch.zeros(1, 3, 32, 32), filters_per_round=3, min_channels=11)
    assert "encoder.stem.0" not in removed


def test_algorithm1_loop_reaches_target() -> None:
    model = _small().eval()
    calls = []

    def finetune(m: FreeSpaceStudent, steps: int) -> None:
        calls.append(steps)

    cfg = TrimConfig(
        target_flops_reduction=0.4,
        min_channels=2,
        finetune_steps=2,
        flops_height_px=64,
        flops_width_px=64,
    )
    trimmed, records = trim(model, cfg, finetune, lambda m: 0.5, lambda m: 1.0)
    assert records[0].flops_reduction == 0.0 and records[-1].flops_reduction >= 0.4
    assert records[-2].flops_reduction < 0.4
    red = [r.flops_reduction for r in records]
    assert all(b > a for a, b in itertools.pairwise(red))
    assert calls == [2] * (len(records) - 1)
    assert count_macs(trimmed, 64, 64)[0] == records[-1].macs
    assert model.encoder.stem[0].out_channels == 12, "the input model is left untouched"


@pytest.mark.parametrize("k", [1, 3])
def test_select_never_empties_a_layer(k: int) -> None:
    w = np.ones((2, 4))
    assert len(select_filters_to_remove(w, k)) == 1


def test_batchnorm_recalibration_matches_the_data_statistics() -> None:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 4, 1, bias=False), nn.BatchNorm2d(4))
    model[1].running_mean.fill_(5.0)  # stale statistics, as after a pruning surgery
    model[1].running_var.fill_(9.0)
    images = np.random.default_rng(0).integers(0, 255, (10, 8, 8, 3), dtype=np.uint8)
    w_before = model[0].weight.detach().clone()
    recalibrate_batchnorm(model.eval(), images, batch_size=10)
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():
        y = model[0](x)
    torch.testing.assert_close(model[1].running_mean, y.mean(dim=(0, 2, 3)))
    torch.testing.assert_close(model[1].running_var, y.var(dim=(0, 2, 3), unbiased=True))
    assert model[1].momentum == 0.1 and not model.training
    torch.testing.assert_close(model[0].weight, w_before)
