"""Teacher: losses on hand-computed cases, cross-attention shapes/masking, CLIP tower loading."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from perception.vlm import (
    CrossAttention,
    Teacher,
    TeacherConfig,
    align_loss,
    giou_loss,
    l2_box_loss,
    load_teacher,
    pretrain_loss,
    regional_contrastive_loss,
    save_teacher,
    sigmoid_focal_loss,
)

torch.set_num_threads(1)

TINY_CLIP = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "patch_size": 8, "head_width": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}

SMALL = TeacherConfig(pixel_dim=16, cnn_widths=(8, 8, 16, 16), embed_dim=32, text_dim=24)


def test_contrastive_loss_by_hand() -> None:
    eye = torch.eye(2)[None]  # one image, 2 regions, 2 words, orthogonal unit embeddings
    valid = torch.ones(1, 2, dtype=torch.bool)
    total, i2t, t2i, pos = regional_contrastive_loss(eye, eye, valid, valid, tau=1.0, top_k=1)
    expect = math.log(1 + math.exp(-1))  # -log(e / (e + 1))
    assert i2t.item() == pytest.approx(expect, abs=1e-6)
    assert t2i.item() == pytest.approx(expect, abs=1e-6)
    assert total.item() == pytest.approx(2 * expect, abs=1e-6)
    assert pos[0].tolist() == [[True, False], [False, True]]


def test_contrastive_top_k_picks_most_similar_candidates() -> None:
    r = torch.nn.functional.normalize(torch.tensor([[[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]]]), dim=-1)
    t = torch.tensor([[[1.0, 0.0]]])
    rv = torch.ones(1, 3, dtype=torch.bool)
    tv = torch.ones(1, 1, dtype=torch.bool)
    _, _, _, pos = regional_contrastive_loss(r, t, rv, tv, tau=0.5, top_k=2)
    assert pos[0, :, 0].tolist() == [True, True, False]
    cand = torch.tensor([[[False], [True], [True]]])
    _, _, _, pos = regional_contrastive_loss(r, t, rv, tv, cand, tau=0.5, top_k=1)
    assert pos[0, :, 0].tolist() == [False, True, False]
    # two positives, tau 0.5: L_T->I = mean over positives of -log softmax over all 3 regions
    _, i2t, t2i, _ = regional_contrastive_loss(r, t, rv, tv, tau=0.5, top_k=2)
    s = (r[0] @ t[0, 0]) / 0.5
    lsm = torch.log_softmax(s, 0)
    assert t2i.item() == pytest.approx(-(lsm[0] + lsm[1]).item() / 2, abs=1e-6)
    assert i2t.item() == pytest.approx(0.0, abs=1e-6)  # one word: softmax over words is 1


def test_contrastive_excludes_false_negatives_across_images() -> None:
    # image 0 and image 1 each have one region of the same class and one word for it
    r = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])
    t = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])
    v = torch.ones(2, 1, dtype=torch.bool)
    _, _, t2i, _ = regional_contrastive_loss(r, t, v, v, tau=1.0, top_k=1)
    assert t2i.item() == pytest.approx(math.log(1 + math.exp(-1)), abs=1e-6)
    excl = torch.ones(2, 1, 2, 1, dtype=torch.bool)  # every region is "same class"
    _, _, t2i, _ = regional_contrastive_loss(r, t, v, v, tau=1.0, top_k=1, exclude=excl)
    assert t2i.item() == pytest.approx(0.0, abs=1e-6)


def test_contrastive_generic_and_colour_words_by_hand() -> None:
    # one region (a red door) and the words "door" (generic), "red door", "blue door"
    region = torch.tensor([[[1.0, 0.0, 0.0]]])
    words = torch.tensor([[[1.0, 0.0, 0.0], [0.5, math.sqrt(0.75), 0.0], [0.0, 0.0, 1.0]]])
    rv = torch.ones(1, 1, dtype=torch.bool)
    tv = torch.ones(1, 3, dtype=torch.bool)
    match = torch.tensor([[[True, True, False]]])
    specific = torch.tensor([[False, True, True]])
    _, i2t, _, pos = regional_contrastive_loss(
        region, words, rv, tv, match, tau=1.0, top_k=1, word_match=match, word_specific=specific
    )
    assert pos[0, 0].tolist() == [True, True, False]
    e = math.e
    # "door": only itself and the true negative "blue door" (sim 0) in the denominator
    l_door = -(1.0 - math.log(e + 1.0))
    # "red door" (sim 0.5): also competes with the matching generic "door"
    l_red = -(0.5 - math.log(1.0 + e + math.exp(0.5)))
    assert i2t.item() == pytest.approx((l_door + l_red) / 2, abs=1e-5)
    # without word_match both matching words are in each other's denominator
    _, plain, _, _ = regional_contrastive_loss(region, words, rv, tv, match, tau=1.0, top_k=1)
    den = math.log(e + math.exp(0.5) + 1.0)
    assert plain.item() == pytest.approx(((den - 1.0) + (den - 0.5)) / 2, abs=1e-5)


def test_pretrain_loss_colour_words_match_only_their_colour() -> None:
    torch.manual_seed(0)
    model = Teacher(SMALL)
    img = torch.rand(1, 3, 16, 24)
    labels = torch.arange(3).repeat_interleave(8)[None, None].expand(1, 16, 24).contiguous()
    text = torch.randn(3, SMALL.text_dim)
    tv = torch.ones(1, 3, dtype=torch.bool)
    out = model(img, labels, text, tv)
    region_class = torch.tensor([[0, 0, 1]])  # two doors (red, colour unknown) and a wall
    region_attr = torch.tensor([[2, -1, -1]])
    text_class = torch.tensor([[0, 0, 0]])  # "door", "red door", "blue door"
    text_attr = torch.tensor([[-1, 2, 5]])
    terms = pretrain_loss(
        out, SMALL, tv, region_class, text_class, region_attr=region_attr, text_attr=text_attr
    )
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_focal_loss_by_hand() -> None:
    logits = torch.zeros(2)
    targets = torch.tensor([1.0, 0.0])
    got = sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0)
    # p = 0.5: (0.25 + 0.75) * 0.5**2 * log 2, divided by one positive
    assert got.item() == pytest.approx(0.25 * math.log(2), abs=1e-6)
    # gamma 0, alpha 0.5 is half the BCE sum
    got = sigmoid_focal_loss(torch.tensor([2.0]), torch.tensor([1.0]), alpha=0.5, gamma=0.0)
    assert got.item() == pytest.approx(0.5 * math.log(1 + math.exp(-2)), abs=1e-6)
    masked = sigmoid_focal_loss(logits, targets, valid=torch.tensor([True, False]))
    assert masked.item() == pytest.approx(0.25 * 0.25 * math.log(2), abs=1e-6)


def test_box_losses_by_hand() -> None:
    pred = torch.tensor([[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0]])
    tgt = torch.tensor([[0.0, 0.0, 2.0, 1.0], [2.0, 0.0, 3.0, 1.0]])
    # overlap: IoU 1/2, hull = union -> GIoU 1/2; disjoint: IoU 0, hull 3, union 2 -> -1/3
    assert giou_loss(pred[:1], tgt[:1]).item() == pytest.approx(0.5, abs=1e-6)
    assert giou_loss(pred[1:], tgt[1:]).item() == pytest.approx(4 / 3, abs=1e-6)
    assert giou_loss(pred, tgt).item() == pytest.approx((0.5 + 4 / 3) / 2, abs=1e-6)
    assert giou_loss(pred[:1], pred[:1]).item() == pytest.approx(0.0, abs=1e-6)
    assert l2_box_loss(pred, tgt).item() == pytest.approx((1 + 4 + 4) / 2, abs=1e-6)
    assert l2_box_loss(pred[:0], tgt[:0]).item() == 0.0


def test_align_loss_by_hand() -> None:
    e = torch.eye(2)
    got = align_loss(e[:1], e, torch.tensor([0]), tau=1.0)
    assert got.item() == pytest.approx(math.log(1 + math.exp(-1)), abs=1e-6)


@torch.no_grad()
def test_cross_attention_shapes_and_masking() -> None:
    torch.manual_seed(0)
    att = CrossAttention(16, 4)
    a, b = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    mask = torch.ones(2, 7, dtype=torch.bool)
    mask[0, 4:] = False
    out, w = att(a, b, mask)
    assert out.shape == (2, 5, 16) and w.shape == (2, 4, 5, 7)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 4, 5))
    assert float(w[0, :, :, 4:].abs().max()) == 0.0
    b2 = b.clone()
    b2[0, 4:] += 100.0  # masked keys cannot change the result
    out2, _ = att(a, b2, mask)
    torch.testing.assert_close(out2[0], out[0])
    out3, _ = att(a, b2, None)
    assert not torch.allclose(out3[0], out[0])
    none = torch.zeros(2, 7, dtype=torch.bool)
    zero_upd, wz = att(a, b, none)
    assert float(wz.abs().max()) == 0.0
    torch.testing.assert_close(zero_upd, att.o.bias.expand(2, 5, 16))
    with pytest.raises(ValueError):
        CrossAttention(10, 4)


def test_teacher_forward_masks_padding_regions_and_words() -> None:
    torch.manual_seed(0)
    m = Teacher(SMALL).eval()
    images = torch.rand(2, 3, 32, 40)
    labels = torch.randint(0, 6, (2, 32, 40))
    labels[1][labels[1] == 5] = 0  # region 5 absent in image 1
    text = torch.randn(3, 24)
    tv = torch.tensor([[True, True, True], [True, True, False]])
    out = m(images, labels, text, tv, n_regions=8)
    assert out.sim.shape == (2, 8, 3) and out.boxes.shape == (2, 8, 4)
    assert out.region_valid[1, 5].item() is False and out.region_valid[0, 6].item() is False
    torch.testing.assert_close(out.region_emb.norm(dim=-1), torch.ones(2, 8))
    assert out.text_space.shape == (2, 8, 24)
    # a masked word does not influence the regions of its image
    text2 = torch.randn(2, 3, 24)
    text2[:, :2] = text[:2]
    text2b = text2.clone()
    text2b[1, 2] += 5.0
    o1 = m(images, labels, text2, tv, 8)
    o2 = m(images, labels, text2b, tv, 8)
    torch.testing.assert_close(o1.region_emb[1], o2.region_emb[1])
    # boxes are valid xyxy in [0, 1]
    assert bool((out.boxes[..., 2] >= out.boxes[..., 0]).all())


def test_pretrain_loss_combines_terms_and_backpropagates() -> None:
    torch.manual_seed(0)
    m = Teacher(SMALL)
    images = torch.rand(2, 3, 32, 40)
    labels = torch.randint(0, 6, (2, 32, 40))
    text = torch.nn.functional.normalize(torch.randn(3, 24), dim=-1)
    tv = torch.ones(2, 3, dtype=torch.bool)
    out = m(images, labels, text, tv, 6)
    rc = torch.randint(-1, 3, (2, 6))
    tc = torch.arange(3)[None].expand(2, -1)
    boxes = torch.tensor([0.1, 0.1, 0.6, 0.7]).expand(2, 6, 4)
    terms = pretrain_loss(out, SMALL, tv, rc, tc, boxes, rc >= 0, None, text)
    total = terms["loc"] + terms["ctra"] + SMALL.w_align * terms["align"]
    torch.testing.assert_close(terms["total"], total)
    torch.testing.assert_close(terms["loc"], terms["focal"] + terms["l2"] + terms["giou"])
    terms["total"].backward()
    assert m.backbone.s1[0][0].weight.grad is not None
    assert m.box_head.net[0].weight.grad.abs().sum() > 0


def test_pixel_logits_shape_and_region_constancy() -> None:
    torch.manual_seed(0)
    m = Teacher(SMALL.model_copy(update={"work_width_px": 20})).eval()
    images = torch.rand(2, 3, 30, 40)
    text = torch.randn(4, 24)
    logits = m.pixel_logits(images, text)
    assert logits.shape == (2, 4, 30, 40) and torch.isfinite(logits).all()
    lab = torch.zeros(2, 15, 20, dtype=torch.long)
    lab[:, :, 10:] = 1
    flat = m.pixel_logits(images, text, lab)
    assert torch.allclose(flat[:, :, :, :15], flat[:, :, :1, :1].expand(-1, -1, 30, 15))


def test_save_and_load_roundtrip(tmp_path) -> None:
    torch.manual_seed(0)
    m = Teacher(SMALL).eval()
    path = tmp_path / "t.pt"
    save_teacher(m, path, {"vocab": ["road"]})
    m2, meta = load_teacher(path)
    assert meta["vocab"] == ["road"]
    images = torch.rand(1, 3, 24, 32)
    lab = torch.randint(0, 3, (1, 24, 32))
    text = torch.randn(2, 24)
    torch.testing.assert_close(m(images, lab, text).logits, m2(images, lab, text).logits)
    with pytest.raises(FileNotFoundError):
        load_teacher(tmp_path / "nope")


def test_clip_image_tower_through_checkpoint_path(tmp_path) -> None:
    import open_clip

    cfg_path = tmp_path / "tiny-clip-vlm.json"
    cfg_path.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(cfg_path)
    torch.manual_seed(0)
    clip = open_clip.create_model("tiny-clip-vlm", pretrained=None)
    ckpt = tmp_path / "clip.pt"
    torch.save(clip.state_dict(), ckpt)
    cfg = TeacherConfig(
        backbone="clip",
        clip_checkpoint_path=str(ckpt),
        clip_model_name="tiny-clip-vlm",
        pixel_dim=16,
        embed_dim=32,
        text_dim=32,
    )
    m = Teacher(cfg).eval()
    w = "conv1.weight"
    torch.testing.assert_close(m.backbone.visual.state_dict()[w], clip.visual.state_dict()[w])
    assert not any(p.requires_grad for p in m.backbone.visual.parameters())
    images = torch.rand(1, 3, 40, 48)
    feats = m.backbone(images)
    assert feats.shape == (1, 16, 4, 4)  # 32 px input, patch 8
    lab = torch.randint(0, 5, (1, 40, 48))
    out = m(images, lab, torch.randn(3, 32))
    assert out.sim.shape == (1, 5, 3)
    # the saved teacher omits the frozen tower and reloads it from the CLIP checkpoint
    path = tmp_path / "teacher_clip.pt"
    save_teacher(m, path)
    blob = torch.load(path, weights_only=False)
    assert not any(k.startswith("backbone.visual.") for k in blob["model"])
    m2, _ = load_teacher(path)
    torch.testing.assert_close(
        m2(images, lab, torch.zeros(3, 32)).sim, m(images, lab, torch.zeros(3, 32)).sim
    )
    with pytest.raises(ValueError):
        Teacher(TeacherConfig(backbone="clip"))
    assert np.isfinite(out.logits.detach().numpy()).all()
