"""Region proposals and region features V^R (paper section III-A).

A proposer turns an RGB image into a *partition*: an int64 label map where every pixel belongs
to exactly one region ``0..R-1``. Two proposers share that interface:

- ``OverSegmentationProposer`` (default, no weights needed): scikit-image felzenszwalb or SLIC
  superpixels, deliberately over-segmented so that merging (``perception.merge``) can rebuild
  whole objects;
- ``SamProposer``: Segment Anything's automatic mask generator from a local checkpoint
  (vit_b / vit_l / vit_h; MobileSAM's vit_t when the ``mobile_sam`` package is installed).
  SAM masks overlap and leave holes; they are painted largest first (small masks stay on top)
  and the uncovered rest is split into connected components, so the result is a partition too.

``region_max_pool`` computes V^R, the max over each region of a pixel feature map, vectorised
with ``Tensor.scatter_reduce`` for a whole batch at once (differentiable).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from pydantic import Field
from scipy import ndimage

from stack.config import Section

__all__ = [
    "OverSegmentationProposer",
    "ProposalConfig",
    "RegionProposer",
    "SamProposer",
    "load_sam_model",
    "make_proposer",
    "masks_to_partition",
    "region_areas",
    "region_boxes",
    "region_majority",
    "region_max_pool",
    "register_sam_arch",
    "relabel_consecutive",
]

log = logging.getLogger(__name__)


class ProposalConfig(Section):
    """Which proposer and its parameters. ``sam_checkpoint_path`` set means SAM."""

    method: Literal["felzenszwalb", "slic"] = "felzenszwalb"
    felzenszwalb_scale: float = Field(150.0, gt=0)
    felzenszwalb_sigma: float = Field(0.8, ge=0)
    min_region_frac: float = Field(0.0008, ge=0, lt=1)  # min region area / image area
    slic_n_segments: int = Field(120, gt=1)
    slic_compactness: float = Field(10.0, gt=0)
    sam_checkpoint_path: str | None = None
    sam_model_type: str = "vit_b"  # vit_b / vit_l / vit_h, vit_t (MobileSAM), or registered
    sam_points_per_side: int = Field(16, gt=0)
    sam_pred_iou_thresh: float = Field(0.8, ge=0, le=1)
    sam_stability_score_thresh: float = Field(0.85, ge=0, le=1)
    max_regions: int = Field(400, gt=0)


@runtime_checkable
class RegionProposer(Protocol):
    """``propose(image)``: (H, W, 3) uint8 -> (H, W) int64 partition with labels 0..R-1."""

    def propose(self, image: np.ndarray) -> np.ndarray:
        """Split the image into regions; every pixel gets exactly one label."""
        ...


def relabel_consecutive(labels: np.ndarray) -> np.ndarray:
    """Map arbitrary region ids to 0..R-1 in order of first appearance of sorted ids."""
    _, inv = np.unique(labels, return_inverse=True)
    return inv.reshape(labels.shape).astype(np.int64)


def _limit_regions(labels: np.ndarray, max_regions: int) -> np.ndarray:
    """Fold the smallest regions into their largest neighbour until ``max_regions`` remain."""
    labels = relabel_consecutive(labels)
    n = int(labels.max()) + 1
    if n <= max_regions:
        return labels
    areas = np.bincount(labels.ravel(), minlength=n)
    keep = np.zeros(n, dtype=bool)
    keep[np.argsort(-areas)[:max_regions]] = True
    dropped = ~keep[labels]
    # nearest kept pixel for every dropped pixel
    _, (iy, ix) = ndimage.distance_transform_edt(dropped, return_indices=True)
    return relabel_consecutive(labels[iy, ix])


class OverSegmentationProposer:
    """Built-in over-segmentation (felzenszwalb or SLIC): the default proposer."""

    def __init__(self, cfg: ProposalConfig | None = None) -> None:
        self.cfg = cfg or ProposalConfig()

    def propose(self, image: np.ndarray) -> np.ndarray:
        """Superpixel partition of ``image`` ((H, W, 3) uint8)."""
        from skimage.segmentation import felzenszwalb, slic

        cfg = self.cfg
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) image, got shape {image.shape}")
        h, w = image.shape[:2]
        min_size = max(1, round(cfg.min_region_frac * h * w))
        if cfg.method == "felzenszwalb":
            labels = felzenszwalb(
                image,
                scale=cfg.felzenszwalb_scale,
                sigma=cfg.felzenszwalb_sigma,
                min_size=min_size,
            )
        else:
            labels = slic(
                image,
                n_segments=cfg.slic_n_segments,
                compactness=cfg.slic_compactness,
                start_label=0,
            )
        return _limit_regions(labels, cfg.max_regions)


def masks_to_partition(masks: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Turn possibly overlapping binary masks into a partition.

    Masks are painted from largest to smallest (so small parts stay visible on top of the
    object that contains them); pixels no mask covers are split into connected components,
    each its own region.
    """
    labels = np.full(shape, -1, dtype=np.int64)
    order = sorted(range(len(masks)), key=lambda i: -int(masks[i].sum()))
    for k, i in enumerate(order):
        labels[masks[i].astype(bool)] = k
    hole = labels < 0
    if hole.any():
        comp, _ = ndimage.label(hole)
        labels[hole] = len(masks) + comp[hole] - 1
    return relabel_consecutive(labels)


_SAM_ARCHS: dict[str, Callable[[], torch.nn.Module]] = {}


def register_sam_arch(name: str, builder: Callable[[], torch.nn.Module]) -> None:
    """Add a SAM architecture (a builder of a randomly initialised ``Sam``) by name.

    The segment_anything registry (vit_b, vit_l, vit_h) is always available; this is for
    variants such as a smaller image encoder.
    """
    _SAM_ARCHS[name] = builder


def _unwrap_state_dict(obj: Any) -> dict[str, torch.Tensor]:
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise ValueError("checkpoint is not a state dict")
    return {k.removeprefix("module."): v for k, v in obj.items()}


def load_sam_model(path: str | Path, model_type: str = "vit_b") -> torch.nn.Module:
    """Build a SAM of ``model_type`` and load a local checkpoint into it (strict).

    Accepts the original SAM files and MobileSAM-style dicts (optionally wrapped in ``model`` /
    ``state_dict``, with ``module.`` prefixes). A TinyViT (MobileSAM vit_t) checkpoint needs
    the ``mobile_sam`` package, which provides that encoder; the error says so.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: SAM checkpoint not found")
    state = _unwrap_state_dict(torch.load(str(path), map_location="cpu", weights_only=True))
    tiny = any(k.startswith("image_encoder.patch_embed.seq") for k in state)
    if model_type in _SAM_ARCHS and not tiny:
        model = _SAM_ARCHS[model_type]()
    elif model_type == "vit_t" or tiny:
        try:
            from mobile_sam import sam_model_registry as registry  # type: ignore[import-not-found]
        except ImportError as exc:
            raise ValueError(
                f"{path}: a MobileSAM TinyViT (vit_t) checkpoint needs the mobile_sam package"
            ) from exc
        model = registry["vit_t"](checkpoint=None)
        model_type = "vit_t"
    else:
        from segment_anything import sam_model_registry

        if model_type not in sam_model_registry or model_type == "default":
            raise ValueError(f"unknown SAM model type {model_type!r}")
        model = sam_model_registry[model_type](checkpoint=None)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not match SAM {model_type}: {exc}") from exc
    model.eval()
    return model


class SamProposer:
    """Segment Anything automatic masks, as a partition (see ``masks_to_partition``)."""

    def __init__(self, cfg: ProposalConfig, model: torch.nn.Module | None = None) -> None:
        from segment_anything import SamAutomaticMaskGenerator

        if model is None:
            if not cfg.sam_checkpoint_path:
                raise ValueError("SamProposer needs sam_checkpoint_path or a model")
            model = load_sam_model(cfg.sam_checkpoint_path, cfg.sam_model_type)
        self.cfg = cfg
        self.model = model
        self._gen = SamAutomaticMaskGenerator(
            model,
            points_per_side=cfg.sam_points_per_side,
            pred_iou_thresh=cfg.sam_pred_iou_thresh,
            stability_score_thresh=cfg.sam_stability_score_thresh,
        )

    def propose(self, image: np.ndarray) -> np.ndarray:
        """SAM masks of ``image`` turned into a partition."""
        with torch.no_grad():
            anns = self._gen.generate(np.ascontiguousarray(image))
        masks = [a["segmentation"] for a in anns]
        return _limit_regions(masks_to_partition(masks, image.shape[:2]), self.cfg.max_regions)


def make_proposer(cfg: ProposalConfig | None = None) -> RegionProposer:
    """SAM when a checkpoint is configured, else the built-in over-segmentation."""
    cfg = cfg or ProposalConfig()
    if cfg.sam_checkpoint_path:
        return SamProposer(cfg)
    return OverSegmentationProposer(cfg)


def region_max_pool(
    features: torch.Tensor, labels: torch.Tensor, n_regions: int | None = None
) -> torch.Tensor:
    """V^R: the per-region max of pixel features.

    ``features`` (B, D, H, W) and ``labels`` (B, H, W) int with values 0..R-1 per image (or
    (D, H, W) and (H, W)). Returns (B, R, D) with R = ``n_regions`` (default: max label + 1);
    regions with no pixel in an image are zero. Differentiable (gradient to the arg-max pixel).
    """
    squeeze = features.dim() == 3
    if squeeze:
        features, labels = features[None], labels[None]
    b, d, h, w = features.shape
    if labels.shape != (b, h, w):
        raise ValueError(f"labels {tuple(labels.shape)} do not match features {(b, h, w)}")
    labels = labels.long()
    r = int(labels.max().item()) + 1 if n_regions is None else int(n_regions)
    flat = features.permute(0, 2, 3, 1).reshape(b * h * w, d)
    index = (labels + torch.arange(b, device=labels.device).view(b, 1, 1) * r).reshape(-1)
    out = flat.new_full((b * r, d), float("-inf"))
    out = out.scatter_reduce(0, index[:, None].expand(-1, d), flat, "amax", include_self=True)
    out = torch.where(torch.isfinite(out), out, torch.zeros_like(out)).view(b, r, d)
    return out[0] if squeeze else out


def region_areas(labels: np.ndarray, n_regions: int | None = None) -> np.ndarray:
    """Pixel count per region."""
    n = int(labels.max()) + 1 if n_regions is None else n_regions
    return np.bincount(labels.ravel(), minlength=n)


def region_boxes(labels: np.ndarray, n_regions: int | None = None) -> np.ndarray:
    """Bounding box (x0, y0, x1, y1), exclusive upper corner, per region: float (R, 4)."""
    n = int(labels.max()) + 1 if n_regions is None else n_regions
    h, w = labels.shape
    ys, xs = np.mgrid[0:h, 0:w]
    flat = labels.ravel()
    boxes = np.zeros((n, 4), dtype=np.float64)
    boxes[:, 0] = w
    boxes[:, 1] = h
    np.minimum.at(boxes[:, 0], flat, xs.ravel())
    np.minimum.at(boxes[:, 1], flat, ys.ravel())
    np.maximum.at(boxes[:, 2], flat, xs.ravel() + 1)
    np.maximum.at(boxes[:, 3], flat, ys.ravel() + 1)
    empty = boxes[:, 2] <= boxes[:, 0]
    boxes[empty] = 0
    return boxes


def region_majority(
    labels: np.ndarray,
    values: np.ndarray,
    n_regions: int | None = None,
    n_values: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Most frequent ``values`` id inside each region and its pixel fraction: ((R,), (R,))."""
    n = int(labels.max()) + 1 if n_regions is None else n_regions
    v = values.astype(np.int64).ravel()
    m = int(v.max()) + 1 if n_values is None else n_values
    hist = np.bincount(labels.ravel() * m + v, minlength=n * m).reshape(n, m)
    best = hist.argmax(1)
    tot = np.maximum(hist.sum(1), 1)
    return best, hist[np.arange(n), best] / tot
