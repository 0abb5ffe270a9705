"""The open-vocabulary teacher: region-language matching with bi-directional cross-attention.

Paper section III. A vision backbone gives pixel features V; region features V^R are their max
over each proposal (``perception.regions``). The frozen text encoder gives word/prompt
embeddings E. Two MLPs lift them to M_Vision and M_Text; an interaction transformer applies
eq. 1 (vision as anchor: every region attends over the words) and then eq. 2 (text as anchor:
every word attends over the regions), each followed by a feed-forward layer, giving F_V and F_L.
A region's score for a query is cos(F_V, F_L) / tau.

Training losses (``pretrain_loss``), all pure functions with hand-checkable tests:
- ``regional_contrastive_loss``: L_I->T + L_T->I with temperature tau; for every caption word
  its positives are the top-K (K = 3) regions by cosine similarity among its candidates;
- ``sigmoid_focal_loss`` over region-word alignment logits, ``l2_box_loss`` and ``giou_loss``
  over a detection head's boxes: L_loc; L_pretrain = L_loc + L_ctra;
- ``align_loss`` (our addition): a projection of F_V back into the text encoder's space, so a
  stored region embedding can later be matched against *any* text embedded by the same encoder
  (the object map and goal resolver do this) without re-running the image.

``Teacher.pixel_logits`` paints region logits back to pixels: the per-pixel distribution the
student distils (eq. 8).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from perception.regions import OverSegmentationProposer, ProposalConfig, region_max_pool
from stack.config import Section

__all__ = [
    "BiDirectionalBlock",
    "ClipBackbone",
    "CrossAttention",
    "RegionPrediction",
    "SmallCNN",
    "Teacher",
    "TeacherConfig",
    "TeacherOutput",
    "align_loss",
    "box_cxcywh_to_xyxy",
    "free_space_probability",
    "giou_loss",
    "l2_box_loss",
    "load_teacher",
    "pretrain_loss",
    "regional_contrastive_loss",
    "save_teacher",
    "sigmoid_focal_loss",
]

log = logging.getLogger(__name__)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class TeacherConfig(Section):
    """Teacher architecture and loss settings (defaults: the small CPU-trainable model)."""

    backbone: Literal["cnn", "clip"] = "cnn"
    clip_checkpoint_path: str | None = None
    clip_model_name: str = "ViT-B-32"
    pixel_dim: int = Field(64, gt=0)
    cnn_widths: tuple[int, int, int, int] = (24, 32, 48, 64)
    embed_dim: int = Field(128, gt=0)
    text_dim: int = Field(384, gt=0)
    n_heads: int = Field(4, gt=0)
    n_layers: int = Field(1, ge=0)
    ffn_mult: int = Field(2, gt=0)
    tau: float = Field(0.07, gt=0)
    top_k: int = Field(3, gt=0)
    work_width_px: int = Field(240, gt=15)  # images are resized to this width for inference
    focal_alpha: float = Field(0.25, ge=0, le=1)
    focal_gamma: float = Field(2.0, ge=0)
    w_ctra: float = Field(1.0, ge=0)
    w_focal: float = Field(1.0, ge=0)
    w_l2: float = Field(1.0, ge=0)
    w_giou: float = Field(1.0, ge=0)
    w_align: float = Field(0.5, ge=0)


# --------------------------------------------------------------------------- backbones


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        nn.GroupNorm(min(8, cout), cout),
        nn.ReLU(inplace=True),
    )


class SmallCNN(nn.Module):
    """A small encoder-decoder CNN: pixel features at stride 4 (plus coordinate channels).

    Four stride-2 stages reach stride 16 for context; a top-down path with skip connections
    brings them back to stride 4. Normalised (x, y) coordinates are appended before the output
    convolution because image position is a strong cue for street-scene classes.
    """

    def __init__(self, widths: tuple[int, int, int, int], out_dim: int) -> None:
        super().__init__()
        w1, w2, w3, w4 = widths
        self.s1 = nn.Sequential(_conv(3, w1, 2), _conv(w1, w1, 1))  # /2
        self.s2 = nn.Sequential(_conv(w1, w2, 2), _conv(w2, w2, 1))  # /4
        self.s3 = nn.Sequential(_conv(w2, w3, 2), _conv(w3, w3, 1))  # /8
        self.s4 = nn.Sequential(_conv(w3, w4, 2), _conv(w4, w4, 1))  # /16
        self.lat3 = nn.Conv2d(w3, w4, 1)
        self.lat2 = nn.Conv2d(w2, w4, 1)
        self.fuse = _conv(w4 + 2, out_dim, 1)
        self.out = nn.Conv2d(out_dim, out_dim, 1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, out_dim, H/4, W/4)."""
        x = (images - self.mean) / self.std
        c2 = self.s2(self.s1(x))
        c3 = self.s3(c2)
        c4 = self.s4(c3)
        p3 = self.lat3(c3) + F.interpolate(c4, size=c3.shape[-2:], mode="bilinear")
        p2 = self.lat2(c2) + F.interpolate(p3, size=c2.shape[-2:], mode="bilinear")
        b, _, h, w = p2.shape
        ys = torch.linspace(-1, 1, h, device=p2.device).view(1, 1, h, 1).expand(b, 1, h, w)
        xs = torch.linspace(-1, 1, w, device=p2.device).view(1, 1, 1, w).expand(b, 1, h, w)
        return self.out(self.fuse(torch.cat([p2, xs, ys], 1)))


class ClipBackbone(nn.Module):
    """CLIP's image tower (open_clip ViT, frozen) as a pixel-feature grid, plus a 1x1 adapter.

    The image is resized to the tower's input size; the patch tokens (before the pooled
    projection) form a (width, H/p, W/p) grid, which a trainable 1x1 convolution maps to
    ``out_dim``.
    """

    def __init__(self, checkpoint_path: str | Path, model_name: str, out_dim: int) -> None:
        super().__init__()
        from perception.text import load_open_clip_model

        clip = load_open_clip_model(checkpoint_path, model_name)
        visual = clip.visual
        if not hasattr(visual, "transformer") or not hasattr(visual, "output_tokens"):
            raise ValueError(f"{model_name}: only open_clip ViT image towers give patch tokens")
        visual.output_tokens = True
        for p in visual.parameters():
            p.requires_grad_(False)
        self.visual = visual
        size = visual.image_size
        self.image_size = (size, size) if isinstance(size, int) else tuple(size)
        patch = visual.patch_size
        self.grid = (self.image_size[0] // patch[0], self.image_size[1] // patch[1])
        width = visual.transformer.width
        self.adapter = nn.Conv2d(width, out_dim, 1)
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, out_dim, grid_h, grid_w)."""
        x = F.interpolate(images, size=self.image_size, mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        self.visual.eval()
        with torch.no_grad():
            _, tokens = self.visual(x)
        b = tokens.shape[0]
        grid = tokens.transpose(1, 2).reshape(b, -1, *self.grid)
        return self.adapter(grid)


# ------------------------------------------------------------------ interaction transformer


class MLP(nn.Module):
    """Two-layer perceptron (Linear-GELU-Linear), used for M_Vision, M_Text and heads."""

    def __init__(self, cin: int, hidden: int, cout: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cin, hidden), nn.GELU(), nn.Linear(hidden, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class CrossAttention(nn.Module):
    """softmax((W_q A)(W_k B)^T / sqrt(N)) (W_v B): the anchor A attends over B (eqs. 1-2).

    Multi-head; ``key_mask`` (batch, n_keys) is True where a key is *valid*; anchors whose keys
    are all masked get a zero update.
    """

    def __init__(self, dim: int, n_heads: int) -> None:
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"dim {dim} is not divisible by {n_heads} heads")
        self.h = n_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)

    def forward(
        self, anchor: torch.Tensor, other: torch.Tensor, key_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """anchor (B, Na, D), other (B, Nb, D) -> (update (B, Na, D), weights (B, h, Na, Nb))."""
        b, na, d = anchor.shape
        nb = other.shape[1]
        hd = d // self.h
        q = self.q(anchor).view(b, na, self.h, hd).transpose(1, 2)
        k = self.k(other).view(b, nb, self.h, hd).transpose(1, 2)
        v = self.v(other).view(b, nb, self.h, hd).transpose(1, 2)
        scores = q @ k.transpose(-1, -2) / math.sqrt(hd)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        weights = torch.softmax(scores, dim=-1)
        weights = torch.nan_to_num(weights, nan=0.0)  # all keys masked -> no update
        out = (weights @ v).transpose(1, 2).reshape(b, na, d)
        return self.o(out), weights


class BiDirectionalBlock(nn.Module):
    """Vision as anchor (eq. 1) then text as anchor (eq. 2), each with a feed-forward layer."""

    def __init__(self, dim: int, n_heads: int, ffn_mult: int) -> None:
        super().__init__()
        self.v2l = CrossAttention(dim, n_heads)
        self.l2v = CrossAttention(dim, n_heads)
        self.ffn_v = MLP(dim, dim * ffn_mult, dim)
        self.ffn_l = MLP(dim, dim * ffn_mult, dim)
        self.n1, self.n2, self.n3, self.n4 = (nn.LayerNorm(dim) for _ in range(4))

    def forward(
        self,
        v: torch.Tensor,
        t: torch.Tensor,
        v_mask: torch.Tensor | None = None,
        t_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """v (B, R, D) regions, t (B, C, D) words; masks True = valid."""
        upd, _ = self.v2l(v, t, t_mask)
        v = self.n1(v + upd)
        v = self.n2(v + self.ffn_v(v))
        upd, _ = self.l2v(t, v, v_mask)
        t = self.n3(t + upd)
        t = self.n4(t + self.ffn_l(t))
        return v, t


# --------------------------------------------------------------------------- the teacher


@dataclass
class TeacherOutput:
    """Region-level outputs for a batch (R regions, C words per image)."""

    region_emb: torch.Tensor  # F_V (B, R, D), unit rows
    text_emb: torch.Tensor  # F_L (B, C, D), unit rows
    sim: torch.Tensor  # cos(F_V, F_L) (B, R, C)
    logits: torch.Tensor  # sim / tau (B, R, C)
    det_logits: torch.Tensor  # alignment logits for the focal loss (B, R, C)
    boxes: torch.Tensor  # predicted object box per region, normalised xyxy (B, R, 4)
    text_space: torch.Tensor  # region embedding in the text encoder's space (B, R, Dt), unit
    region_valid: torch.Tensor  # (B, R) bool


@dataclass
class RegionPrediction:
    """Teacher result for one image at the working resolution."""

    labels: np.ndarray  # (h, w) int64 partition
    logits: np.ndarray  # (R, C) float32 region-query logits
    embeddings: np.ndarray  # (R, Dt) float32 unit rows, text-encoder space
    scale: float  # working-resolution / input-resolution


def box_cxcywh_to_xyxy(b: torch.Tensor) -> torch.Tensor:
    cx, cy, w, h = b.unbind(-1)
    return torch.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], -1)


class Teacher(nn.Module):
    """Backbone + M_Vision/M_Text + bi-directional interaction + heads."""

    def __init__(self, cfg: TeacherConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or TeacherConfig()
        if cfg.backbone == "clip":
            if not cfg.clip_checkpoint_path:
                raise ValueError("backbone 'clip' needs clip_checkpoint_path")
            self.backbone: nn.Module = ClipBackbone(
                cfg.clip_checkpoint_path, cfg.clip_model_name, cfg.pixel_dim
            )
        else:
            self.backbone = SmallCNN(cfg.cnn_widths, cfg.pixel_dim)
        d = cfg.embed_dim
        self.m_vision = MLP(cfg.pixel_dim, d * 2, d)
        self.m_text = MLP(cfg.text_dim, d * 2, d)
        self.blocks = nn.ModuleList(
            BiDirectionalBlock(d, cfg.n_heads, cfg.ffn_mult) for _ in range(cfg.n_layers)
        )
        self.proj_v = nn.Linear(d, d)
        self.proj_l = nn.Linear(d, d)
        self.box_head = MLP(d, d, 4)
        self.to_text = MLP(d, d * 2, cfg.text_dim)
        self.det_scale = nn.Parameter(torch.tensor(10.0))
        self.det_bias = nn.Parameter(torch.tensor(-math.log(99.0)))
        self.proposer = OverSegmentationProposer(ProposalConfig())

    # -- training / batch forward -----------------------------------------------------------
    def pixel_features(self, images: torch.Tensor) -> torch.Tensor:
        """V: (B, pixel_dim, H, W) at the input resolution (bilinear from the backbone grid)."""
        feats = self.backbone(images)
        return F.interpolate(feats, size=images.shape[-2:], mode="bilinear", align_corners=False)

    def forward(
        self,
        images: torch.Tensor,
        labels: torch.Tensor,
        text_emb: torch.Tensor,
        text_valid: torch.Tensor | None = None,
        n_regions: int | None = None,
    ) -> TeacherOutput:
        """Score every region of ``labels`` against every text embedding.

        images (B, 3, H, W) in [0, 1]; labels (B, H, W) partitions; text_emb (C, Dt) shared by
        the batch or (B, C, Dt) per image; text_valid (B, C) bool, True = real word.
        """
        b = images.shape[0]
        r = int(labels.max().item()) + 1 if n_regions is None else int(n_regions)
        counts = torch.zeros(b, r, dtype=torch.long, device=labels.device)
        counts.scatter_add_(1, labels.view(b, -1).long(), torch.ones_like(labels.view(b, -1)))
        region_valid = counts > 0
        v = self.m_vision(region_max_pool(self.pixel_features(images), labels, r))
        if text_emb.dim() == 2:
            text_emb = text_emb[None].expand(b, -1, -1)
        t = self.m_text(text_emb.to(v.dtype))
        for blk in self.blocks:
            v, t = blk(v, t, region_valid, text_valid)
        fv = F.normalize(self.proj_v(v), dim=-1)
        fl = F.normalize(self.proj_l(t), dim=-1)
        sim = fv @ fl.transpose(1, 2)
        boxes = box_cxcywh_to_xyxy(torch.sigmoid(self.box_head(v)))
        return TeacherOutput(
            region_emb=fv,
            text_emb=fl,
            sim=sim,
            logits=sim / self.cfg.tau,
            det_logits=sim * self.det_scale + self.det_bias,
            boxes=boxes,
            text_space=F.normalize(self.to_text(v), dim=-1),
            region_valid=region_valid,
        )

    # -- inference ------------------------------------------------------------------------
    def work_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) of the working resolution for an input of ``height`` x ``width``."""
        w = min(self.cfg.work_width_px, width)
        return max(8, round(height * w / width)), w

    def propose(self, images: torch.Tensor) -> torch.Tensor:
        """Built-in over-segmentation of a (B, 3, h, w) batch: (B, h, w) int64 partitions."""
        arr = (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu()
        labels = [torch.from_numpy(self.proposer.propose(a.numpy())) for a in arr]
        return torch.stack(labels).to(images.device)

    @torch.no_grad()
    def pixel_logits(
        self, images: torch.Tensor, text_emb: torch.Tensor, labels: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-pixel query logits (B, C, H, W) for images (B, 3, H, W) in [0, 1].

        Images are resized to the working resolution, over-segmented (unless ``labels``
        (B, h, w) partitions at that resolution are given), scored region by region, painted
        back to pixels and resized (bilinear) to the input size.
        """
        h_in, w_in = images.shape[-2:]
        h, w = self.work_size(h_in, w_in)
        small = F.interpolate(images.float(), size=(h, w), mode="bilinear", align_corners=False)
        if labels is None:
            labels = self.propose(small)
        out = self(small, labels, text_emb.to(small.device).float())
        b, _, c = out.logits.shape
        idx = labels.view(b, -1, 1).expand(-1, -1, c)
        pix = torch.gather(out.logits, 1, idx).view(b, h, w, c).permute(0, 3, 1, 2)
        if (h, w) != (h_in, w_in):
            pix = F.interpolate(pix, size=(h_in, w_in), mode="bilinear", align_corners=False)
        return pix

    @torch.no_grad()
    def predict_regions(
        self,
        image: np.ndarray,
        text_emb: np.ndarray,
        labels: np.ndarray | None = None,
    ) -> RegionPrediction:
        """Region logits and text-space embeddings for one (H, W, 3) uint8 image.

        ``labels``: an (h, w) partition at the working resolution (``work_size``), e.g. SAM
        masks; by default the built-in over-segmentation.
        """
        t = torch.from_numpy(np.array(image, dtype=np.uint8)).permute(2, 0, 1)[None].float() / 255
        h, w = self.work_size(image.shape[0], image.shape[1])
        small = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)
        dev = next(self.parameters()).device
        small = small.to(dev)
        if labels is None:
            lab = self.propose(small)
        else:
            if labels.shape != (h, w):
                raise ValueError(f"labels {labels.shape} must be at the working size {(h, w)}")
            lab = torch.from_numpy(labels.astype(np.int64))[None].to(dev)
        out = self(small, lab, torch.as_tensor(text_emb, dtype=torch.float32, device=dev))
        return RegionPrediction(
            labels=lab[0].cpu().numpy(),
            logits=out.logits[0].cpu().numpy(),
            embeddings=out.text_space[0].cpu().numpy(),
            scale=w / image.shape[1],
        )


@torch.no_grad()
def free_space_probability(
    model: Teacher, images: torch.Tensor, text_emb: torch.Tensor, free_indices: tuple[int, ...]
) -> torch.Tensor:
    """P(free space) per pixel (B, H, W): softmax over the prompts, summed over ``free_indices``.

    With ``perception.text.FREE_SPACE_PROMPTS`` and ``FREE_SPACE_INDICES`` this is the teacher's
    ``/perception/free_space`` until the student replaces it.
    """
    prob = torch.softmax(model.pixel_logits(images, text_emb), dim=1)
    return prob[:, list(free_indices)].sum(1)


# ------------------------------------------------------------------------------- losses


def regional_contrastive_loss(
    region_emb: torch.Tensor,
    text_emb: torch.Tensor,
    region_valid: torch.Tensor,
    text_valid: torch.Tensor,
    candidates: torch.Tensor | None = None,
    tau: float = 0.07,
    top_k: int = 3,
    exclude: torch.Tensor | None = None,
    word_match: torch.Tensor | None = None,
    word_specific: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """L_I->T + L_T->I over a batch, positives by top-K cosine similarity.

    region_emb (B, R, D) and text_emb (B, C, D) are unit rows (F_V, F_L). For each valid word
    (b, c) its positives are the ``top_k`` regions of image b with the highest cosine among
    ``candidates[b, :, c]`` (all valid regions if None). L_T->I: each word against every valid
    region of the batch, averaged over its positives; L_I->T: each positive region against the
    valid words of its image. ``exclude`` (B, C, B, R) bool removes known false negatives from
    the L_T->I denominators (e.g. same-class regions of other images).

    ``word_match`` (B, R, C) bool marks every word a region truly matches (several when the
    vocabulary holds both "door" and "red door"); ``word_specific`` (B, C) bool marks the
    attribute-qualified words ("red door"). With them, L_I->T of a region for a generic word
    leaves its other matching words out of the denominator, and for a specific word leaves out
    only the other matching *specific* words: a red door then scores "red door" above "door"
    above "blue door", instead of the two matching words competing to a tie. Without them,
    every valid word of the image is in the denominator.

    Returns (total, L_I->T, L_T->I, positives (B, R, C) bool).
    """
    b, r, _ = region_emb.shape
    c = text_emb.shape[1]
    sim = region_emb @ text_emb.transpose(1, 2)  # (B, R, C) own image
    cand = region_valid[:, :, None] & text_valid[:, None, :]
    if candidates is not None:
        cand = cand & candidates
    k = min(top_k, r)
    masked = sim.detach().masked_fill(~cand, float("-inf"))
    top_val, top_idx = masked.topk(k, dim=1)  # (B, k, C)
    pos = torch.zeros(b, r, c, dtype=torch.bool, device=sim.device)
    pos.scatter_(1, top_idx, torch.isfinite(top_val))
    zero = sim.sum() * 0.0
    # L_T->I: word (b, c) vs all regions of the batch
    cross = torch.einsum("bcd,ord->bcor", text_emb, region_emb) / tau  # (B, C, B, R)
    allowed = region_valid[None, None].expand(b, c, b, r).clone()
    if exclude is not None:
        allowed &= ~exclude
    own_pos = torch.zeros(b, c, b, r, dtype=torch.bool, device=sim.device)
    bi = torch.arange(b, device=sim.device)
    own_pos[bi, :, bi, :] = pos.transpose(1, 2)
    allowed |= own_pos
    logp = cross.masked_fill(~allowed, float("-inf")).reshape(b, c, b * r)
    logp = torch.log_softmax(logp, dim=-1).reshape(b, c, b, r)
    n_pos_word = own_pos.sum((2, 3))  # (B, C)
    has = n_pos_word > 0
    if has.any():
        per_word = (logp.masked_fill(~own_pos, 0.0)).sum((2, 3)) / n_pos_word.clamp(min=1)
        l_t2i = -per_word[has].mean()
    else:
        l_t2i = zero
    # L_I->T: each positive region vs the words of its image
    logits_i = (sim / tau).masked_fill(~text_valid[:, None, :], float("-inf"))
    if word_match is None:
        logq = torch.log_softmax(logits_i, dim=-1)
    else:
        # finite "minus infinity" keeps every gradient of the log-sum-exps below finite
        ninf = torch.tensor(-1e9, device=sim.device, dtype=logits_i.dtype)
        fin = torch.where(text_valid[:, None, :], sim / tau, ninf)
        match = word_match & text_valid[:, None, :]
        spec = torch.zeros_like(text_valid) if word_specific is None else word_specific & text_valid
        neg = torch.logsumexp(torch.where(match, ninf, fin), dim=-1, keepdim=True)
        gen = torch.logsumexp(
            torch.where(match & ~spec[:, None, :], fin, ninf), dim=-1, keepdim=True
        )
        # generic word: itself + true negatives; specific word: also the matching generic words
        spec_b = spec[:, None, :].expand_as(fin)
        own = torch.where(match, fin, ninf)
        den_gen = torch.logaddexp(neg.expand_as(fin), own)
        den_spec = torch.logaddexp(torch.logaddexp(neg, gen).expand_as(fin), own)
        den = torch.where(spec_b, den_spec, den_gen)
        # a positive outside ``match`` (top-K from candidates only) uses the plain softmax
        plain = torch.log_softmax(logits_i, dim=-1)
        logq = torch.where(match, fin - den, plain)
    l_i2t = -logq[pos].mean() if pos.any() else zero
    return l_i2t + l_t2i, l_i2t, l_t2i, pos


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """RetinaNet focal loss, summed over valid elements and divided by max(1, #positives)."""
    targets = targets.to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    loss = a_t * (1 - p_t) ** gamma * ce
    if valid is not None:
        loss = loss * valid.to(loss.dtype)
        targets = targets * valid.to(targets.dtype)
    return loss.sum() / targets.sum().clamp(min=1.0)


def l2_box_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over boxes of the squared L2 distance between (N, 4) box corner vectors."""
    if pred.numel() == 0:
        return pred.sum() * 0.0
    return ((pred - target) ** 2).sum(-1).mean()


def giou_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Mean of 1 - GIoU over (N, 4) xyxy box pairs."""
    if pred.numel() == 0:
        return pred.sum() * 0.0
    x0 = torch.maximum(pred[:, 0], target[:, 0])
    y0 = torch.maximum(pred[:, 1], target[:, 1])
    x1 = torch.minimum(pred[:, 2], target[:, 2])
    y1 = torch.minimum(pred[:, 3], target[:, 3])
    inter = (x1 - x0).clamp(min=0) * (y1 - y0).clamp(min=0)
    ap = (pred[:, 2] - pred[:, 0]).clamp(min=0) * (pred[:, 3] - pred[:, 1]).clamp(min=0)
    at = (target[:, 2] - target[:, 0]).clamp(min=0) * (target[:, 3] - target[:, 1]).clamp(min=0)
    union = ap + at - inter
    iou = inter / (union + eps)
    cx0 = torch.minimum(pred[:, 0], target[:, 0])
    cy0 = torch.minimum(pred[:, 1], target[:, 1])
    cx1 = torch.maximum(pred[:, 2], target[:, 2])
    cy1 = torch.maximum(pred[:, 3], target[:, 3])
    hull = (cx1 - cx0) * (cy1 - cy0)
    giou = iou - (hull - union) / (hull + eps)
    return (1 - giou).mean()


def align_loss(
    text_space: torch.Tensor, vocab_emb: torch.Tensor, target: torch.Tensor, tau: float
) -> torch.Tensor:
    """Cross-entropy of region text-space embeddings (N, Dt) against raw vocab rows (C, Dt)."""
    if text_space.numel() == 0:
        return text_space.sum() * 0.0
    return F.cross_entropy(text_space @ vocab_emb.T / tau, target)


def pretrain_loss(
    out: TeacherOutput,
    cfg: TeacherConfig,
    text_valid: torch.Tensor,
    region_class: torch.Tensor | None = None,
    text_class: torch.Tensor | None = None,
    box_target: torch.Tensor | None = None,
    box_valid: torch.Tensor | None = None,
    candidates: torch.Tensor | None = None,
    vocab_emb: torch.Tensor | None = None,
    region_attr: torch.Tensor | None = None,
    text_attr: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """L_pretrain = L_loc + L_ctra (+ the embedding alignment term), as a dict of terms.

    region_class (B, R): class index per region (-1 unknown); text_class (B, C): class index
    of each word. When both are known, a word's top-K candidates are regions of its class, the
    focal targets are region-word class agreement, and same-class regions of other images are
    not used as negatives. box_target (B, R, 4) normalised xyxy with box_valid (B, R).
    vocab_emb (K, Dt): raw text embeddings of the class names for the alignment term.
    region_attr (B, R) and text_attr (B, C): an attribute index (a colour) per region and per
    word, -1 = none/unknown. A word with an attribute ("red door") matches the regions of its
    class with that attribute only; a word without one ("door") matches all of its class.
    Regions of the class whose attribute is unknown are neither positives nor negatives of an
    attribute word.
    """
    exclude = None
    focal_t = None
    word_match = word_specific = None
    unsure = None
    if region_class is not None and text_class is not None:
        same = (region_class[:, :, None] == text_class[:, None, :]) & (
            region_class[:, :, None] >= 0
        )
        # a word's same-class regions in other images are not negatives
        exclude = (text_class[:, :, None, None] == region_class[None, None, :, :]) & (
            region_class[None, None] >= 0
        )
        if region_attr is not None and text_attr is not None:
            word_specific = text_attr >= 0
            ta, ra = text_attr[:, None, :], region_attr[:, :, None]
            unsure = same & (ta >= 0) & (ra < 0)
            same = same & ((ta < 0) | (ta == ra))
            ta4, ra4 = text_attr[:, :, None, None], region_attr[None, None, :, :]
            exclude = exclude & ((ta4 < 0) | (ta4 == ra4) | (ra4 < 0))
            word_match = same
        candidates = same if candidates is None else candidates & same
        focal_t = same
    l_ctra, l_i2t, l_t2i, _ = regional_contrastive_loss(
        out.region_emb,
        out.text_emb,
        out.region_valid,
        text_valid,
        candidates,
        cfg.tau,
        cfg.top_k,
        exclude,
        word_match,
        word_specific,
    )
    zero = out.sim.sum() * 0.0
    terms = {"ctra": l_ctra, "i2t": l_i2t, "t2i": l_t2i}
    if focal_t is not None:
        known = (region_class >= 0) & out.region_valid
        valid = known[:, :, None] & text_valid[:, None, :]
        if unsure is not None:
            valid = valid & ~unsure
        terms["focal"] = sigmoid_focal_loss(
            out.det_logits, focal_t, cfg.focal_alpha, cfg.focal_gamma, valid
        )
    else:
        terms["focal"] = zero
    if box_target is not None and box_valid is not None:
        m = box_valid & out.region_valid
        terms["l2"] = l2_box_loss(out.boxes[m], box_target[m])
        terms["giou"] = giou_loss(out.boxes[m], box_target[m])
    else:
        terms["l2"] = terms["giou"] = zero
    if vocab_emb is not None and region_class is not None:
        m = (region_class >= 0) & out.region_valid
        terms["align"] = align_loss(out.text_space[m], vocab_emb, region_class[m], cfg.tau)
    else:
        terms["align"] = zero
    terms["loc"] = (
        cfg.w_focal * terms["focal"] + cfg.w_l2 * terms["l2"] + cfg.w_giou * terms["giou"]
    )
    terms["total"] = terms["loc"] + cfg.w_ctra * l_ctra + cfg.w_align * terms["align"]
    return terms


# --------------------------------------------------------------------------- checkpoints


def save_teacher(model: Teacher, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Weights (without a frozen CLIP tower) + config + metadata, in one torch file."""
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("backbone.visual.")}
    torch.save({"config": model.cfg.model_dump(), "model": state, "meta": meta or {}}, str(path))


def load_teacher(name_or_path: str | Path, device: str = "cpu") -> tuple[Teacher, dict[str, Any]]:
    """Load a teacher saved by ``save_teacher`` (a path, or a name in data/models/)."""
    from stack.paths import MODELS_DIR

    path = Path(name_or_path)
    if not path.exists():
        cand = MODELS_DIR / f"{name_or_path}.pt"
        if not cand.exists():
            raise FileNotFoundError(f"{name_or_path}: no such teacher model (looked in {cand})")
        path = cand
    blob = torch.load(str(path), map_location="cpu", weights_only=False)
    state = blob.get("model", blob)
    cfg = TeacherConfig(**blob.get("config", {}))
    model = Teacher(cfg)
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("backbone.visual.")]
    if missing or unexpected:
        raise ValueError(f"{path}: teacher weights mismatch: missing {missing}, extra {unexpected}")
    model.to(device).eval()
    return model, dict(blob.get("meta", {}))
