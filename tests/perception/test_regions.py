"""Region proposals: partitions, V^R max-pooling, SAM loading through the real path."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from perception.regions import (
    OverSegmentationProposer,
    ProposalConfig,
    SamProposer,
    load_sam_model,
    make_proposer,
    masks_to_partition,
    region_boxes,
    region_majority,
    region_max_pool,
    register_sam_arch,
)

torch.set_num_threads(1)


def _blocks_image() -> np.ndarray:
    img = np.zeros((60, 80, 3), np.uint8)
    img[:30, :40] = (220, 30, 30)
    img[:30, 40:] = (30, 220, 30)
    img[30:, :] = (30, 30, 220)
    return img


@pytest.mark.parametrize("method", ["felzenszwalb", "slic"])
def test_over_segmentation_is_a_partition_that_respects_edges(method: str) -> None:
    prop = make_proposer(ProposalConfig(method=method, slic_n_segments=12))
    assert isinstance(prop, OverSegmentationProposer)
    lab = prop.propose(_blocks_image())
    assert lab.shape == (60, 80) and lab.dtype == np.int64
    assert set(np.unique(lab)) == set(range(int(lab.max()) + 1))
    # regions follow colour edges: almost every pixel lies in a region of its own block
    blocks = np.zeros((60, 80), int)
    blocks[:30, 40:] = 1
    blocks[30:] = 2
    maj, _ = region_majority(lab, blocks)
    assert (maj[lab] == blocks).mean() > 0.97
    assert int(lab.max()) + 1 >= 3


def test_max_regions_folds_small_regions() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)
    lab = OverSegmentationProposer(ProposalConfig(max_regions=10, min_region_frac=0)).propose(img)
    assert int(lab.max()) + 1 <= 10


def test_region_max_pool_matches_a_loop_and_has_gradients() -> None:
    torch.manual_seed(0)
    feats = torch.randn(2, 5, 6, 7, requires_grad=True)
    labels = torch.randint(0, 4, (2, 6, 7))
    labels[1][labels[1] == 3] = 2  # region 3 empty in image 1
    out = region_max_pool(feats, labels, 4)
    assert out.shape == (2, 4, 5)
    for b in range(2):
        for r in range(4):
            m = labels[b] == r
            expect = feats[b][:, m].max(1).values if m.any() else torch.zeros(5)
            torch.testing.assert_close(out[b, r], expect)
    out.sum().backward()
    # gradient goes only to arg-max pixels: one per (image, present region, channel)
    n_present = sum(int((labels[b] == r).any()) for b in range(2) for r in range(4))
    assert int((feats.grad != 0).sum()) == n_present * 5
    single = region_max_pool(feats[0], labels[0])
    torch.testing.assert_close(single, out[0, : int(labels[0].max()) + 1])


def test_masks_to_partition_and_boxes() -> None:
    big = np.zeros((10, 10), bool)
    big[2:8, 2:8] = True
    small = np.zeros((10, 10), bool)
    small[4:6, 4:6] = True
    lab = masks_to_partition([small, big], (10, 10))
    assert lab[5, 5] != lab[3, 3] != lab[0, 0]  # small on top of big; the hole is its own region
    assert len(np.unique(lab)) == 3
    boxes = region_boxes(lab)
    np.testing.assert_array_equal(boxes[lab[5, 5]], [4, 4, 6, 6])
    np.testing.assert_array_equal(boxes[lab[0, 0]], [0, 0, 10, 10])


def _tiny_sam() -> torch.nn.Module:
    from segment_anything.build_sam import _build_sam

    return _build_sam(
        encoder_embed_dim=32,
        encoder_depth=2,
        encoder_num_heads=2,
        encoder_global_attn_indexes=[1],
    )


def test_tiny_sam_architecture_through_checkpoint_path(tmp_path) -> None:
    torch.manual_seed(0)
    register_sam_arch("tiny-test", _tiny_sam)
    sam = _tiny_sam()
    ckpt = tmp_path / "sam_tiny.pth"
    # MobileSAM-style wrapping: {"model": state} with DDP "module." prefixes
    torch.save({"model": {"module." + k: v for k, v in sam.state_dict().items()}}, ckpt)
    cfg = ProposalConfig(
        sam_checkpoint_path=str(ckpt),
        sam_model_type="tiny-test",
        sam_points_per_side=2,
        sam_pred_iou_thresh=0.0,
        sam_stability_score_thresh=0.0,
    )
    prop = make_proposer(cfg)
    assert isinstance(prop, SamProposer)
    for (k, v), (k2, v2) in zip(
        prop.model.state_dict().items(), sam.state_dict().items(), strict=True
    ):
        assert k == k2
        torch.testing.assert_close(v, v2)
    lab = prop.propose(_blocks_image())
    assert lab.shape == (60, 80)
    assert set(np.unique(lab)) == set(range(int(lab.max()) + 1))


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("CURBSIDE_EXTENDED"), reason="vit_b (94M params): set CURBSIDE_EXTENDED=1"
)
def test_sam_vit_b_registry_loads_random_checkpoint(tmp_path) -> None:
    from segment_anything import sam_model_registry

    torch.manual_seed(1)
    sam = sam_model_registry["vit_b"](checkpoint=None)
    ckpt = tmp_path / "sam_vit_b.pth"
    torch.save(sam.state_dict(), ckpt)
    loaded = load_sam_model(ckpt, "vit_b")
    key = "image_encoder.blocks.0.attn.qkv.weight"
    torch.testing.assert_close(loaded.state_dict()[key], sam.state_dict()[key])
    assert sum(p.numel() for p in loaded.parameters()) == sum(p.numel() for p in sam.parameters())
    with pytest.raises(ValueError, match="do not match"):
        load_sam_model(ckpt, "vit_l")


def test_sam_errors(tmp_path) -> None:
    with pytest.raises(FileNotFoundError):
        load_sam_model(tmp_path / "none.pth")
    bad = tmp_path / "bad.pth"
    torch.save({"x": torch.zeros(1)}, bad)
    with pytest.raises(ValueError):
        load_sam_model(bad, "no-such-type")
