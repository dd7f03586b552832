"""The four losses of the GeoText-1652 baseline, each a plain function of tensors.

- ITC: symmetric InfoNCE over image/text features with ``temp``; every pair of the same image id
  is a positive (targets spread evenly over the positives), features gathered across ranks.
- ITM: the match head on positives and on in-batch hard negatives, sampled with probability
  softmax(similarity) among pairs of *other* image ids, one negative image per text and one
  negative text per image (labels 1 / 0 / 0).
- Grounding: the box head's (cx, cy, w, h) against the region box: L1 summed over the 4 values
  plus 1 - GIoU, each averaged over boxes.
- Spatial relation of box A to box B in one image, from the box centres: horizontal left / centre /
  right (|dx| < w_A / 2 is centre) x vertical upper / middle / lower, 9 classes. The head predicts
  the two 3-way factors; the loss CE_h + CE_v equals the 9-class cross-entropy of the factorised
  joint distribution. Averaged over the ordered pairs of an image, then over images.

``total = itc + itm + grounding_weight * grounding + spatial_weight * spatial`` with both weights
0.1 (the paper). The official script weights grounding by 0.1 and spatial by 1.0
(``Method/models/model_re_bbox.py`` ``loss_bb = 0.1 * loss_bb / n``; ``Method/re_bbox.py``
``loss = loss_itc + loss_itm + loss_bb + loss_spatial``): set ``spatial_weight=1.0`` to match it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn.functional as F

from ..encoders.geotext.model import cxcywh_to_xyxy


class _GatherWithGrad(torch.autograd.Function):
    """all_gather whose backward hands each rank the gradient of its own slice (the X-VLM scheme)."""

    @staticmethod
    def forward(ctx, tensor: torch.Tensor) -> torch.Tensor:
        world, rank = dist.get_world_size(), dist.get_rank()
        parts = [torch.empty_like(tensor) for _ in range(world)]
        dist.all_gather(parts, tensor.contiguous())
        ctx.rank, ctx.n = rank, tensor.shape[0]
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        return grad[ctx.rank * ctx.n:(ctx.rank + 1) * ctx.n]


def gather(tensor: torch.Tensor) -> torch.Tensor:
    """Concatenate ``tensor`` over the ranks (itself when not distributed)."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return _GatherWithGrad.apply(tensor)
    return tensor


def itc_loss(image_feat: torch.Tensor, text_feat: torch.Tensor, temp: torch.Tensor | float,
             idx: torch.Tensor | None = None) -> torch.Tensor:
    """Contrastive loss of normalised features; ``idx`` (image ids) groups the positives."""
    image_all, text_all = gather(image_feat), gather(text_feat)
    logits = image_all @ text_all.t() / temp
    # without ids every pair is its own positive (one-hot targets: the plain cross-entropy)
    ids = torch.arange(len(logits), device=logits.device).view(-1, 1) if idx is None else gather(idx.view(-1, 1))
    positives = (ids == ids.t()).float()
    targets = positives / positives.sum(dim=1, keepdim=True)
    loss_i2t = -(F.log_softmax(logits, dim=1) * targets).sum(dim=1).mean()
    loss_t2i = -(F.log_softmax(logits.t(), dim=1) * targets).sum(dim=1).mean()
    return (loss_i2t + loss_t2i) / 2


@torch.no_grad()
def sample_hard_negatives(image_feat: torch.Tensor, text_feat: torch.Tensor, temp: torch.Tensor | float,
                          idx: torch.Tensor | None = None, generator: torch.Generator | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """(negative image for each text, negative text for each image), drawn with probability
    softmax(sim / temp) + 1e-5 over pairs of another image id; -1 where the batch has none."""
    sim_i2t = image_feat @ text_feat.t() / temp
    weights_i2t = F.softmax(sim_i2t.float(), dim=1) + 1e-5
    weights_t2i = F.softmax(sim_i2t.t().float(), dim=1) + 1e-5
    ids = torch.arange(len(image_feat), device=image_feat.device).view(-1, 1) if idx is None else idx.view(-1, 1)
    same = ids == ids.t()
    weights_i2t = weights_i2t.masked_fill(same, 0)
    weights_t2i = weights_t2i.masked_fill(same, 0)

    def draw(weights: torch.Tensor) -> torch.Tensor:
        has = weights.sum(dim=1) > 0
        out = torch.full((len(weights),), -1, dtype=torch.long, device=weights.device)
        if has.any():
            picks = torch.multinomial(weights[has].cpu(), 1, generator=generator).view(-1)
            out[has] = picks.to(weights.device)
        return out

    return draw(weights_t2i), draw(weights_i2t)


def itm_loss_from_logits(pos_logits: torch.Tensor, neg_logits: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the 2-way match head: label 1 for positives, 0 for negatives."""
    logits = torch.cat([pos_logits, neg_logits])
    labels = torch.cat([torch.ones(len(pos_logits), dtype=torch.long), torch.zeros(len(neg_logits), dtype=torch.long)])
    return F.cross_entropy(logits.float(), labels.to(logits.device))


def matching_loss(model, image_tokens: torch.Tensor, image_feat: torch.Tensor, text_embeds: torch.Tensor,
                  text_atts: torch.Tensor, text_feat: torch.Tensor, idx: torch.Tensor | None = None,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """ITM with in-batch hard negatives (``model`` is a ``GeoTextModel``)."""
    neg_image, neg_text = sample_hard_negatives(image_feat, text_feat, model.temp, idx, generator)
    pos = model.itm_logits(text_embeds, text_atts, image_tokens)
    t_ok = (neg_image >= 0).nonzero().view(-1)       # texts paired with a negative image
    i_ok = (neg_text >= 0).nonzero().view(-1)        # images paired with a negative text
    texts = torch.cat([text_embeds[t_ok], text_embeds[neg_text[i_ok]]])
    atts = torch.cat([text_atts[t_ok], text_atts[neg_text[i_ok]]])
    images = torch.cat([image_tokens[neg_image[t_ok]], image_tokens[i_ok]])
    neg = model.itm_logits(texts, atts, images) if len(texts) else pos[:0]
    return itm_loss_from_logits(pos, neg)


def paired_giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of box a[i] with b[i] (x1, y1, x2, y2)."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    inter_wh = (torch.min(a[:, 2:], b[:, 2:]) - torch.max(a[:, :2], b[:, :2])).clamp(min=0)
    inter = inter_wh[:, 0] * inter_wh[:, 1]
    union = area_a + area_b - inter
    hull_wh = (torch.max(a[:, 2:], b[:, 2:]) - torch.min(a[:, :2], b[:, :2])).clamp(min=0)
    hull = hull_wh[:, 0] * hull_wh[:, 1]
    return inter / union - (hull - union) / hull


def box_losses(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(L1, GIoU loss) of (cx, cy, w, h) boxes: L1 summed over the 4 values and 1 - GIoU, each
    averaged over boxes. A degenerate box (negative width or height) contributes 0 GIoU loss."""
    pred, target = pred.float(), target.float()
    l1 = (pred - target).abs().sum(dim=1)
    a, b = cxcywh_to_xyxy(pred), cxcywh_to_xyxy(target)
    ok = (a[:, 2:] >= a[:, :2]).all(dim=1) & (b[:, 2:] >= b[:, :2]).all(dim=1)
    giou = torch.where(ok, 1 - paired_giou(a, b), torch.zeros_like(l1))
    n = max(len(pred), 1)
    return l1.sum() / n, giou.sum() / n


def relation_targets(box_a: torch.Tensor, box_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(horizontal, vertical) class of A relative to B from (cx, cy, w, h) boxes, as the official
    ``compute_rela``: |dx| < w_A / 2 -> 1 (centre), dx > 0 -> 0, else 2; likewise dy with h_A."""
    dx, dy = box_a[:, 0] - box_b[:, 0], box_a[:, 1] - box_b[:, 1]

    def classify(d: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        return torch.where(d.abs() < half, torch.ones_like(d), torch.where(d > 0, torch.zeros_like(d),
                                                                           torch.full_like(d, 2))).long()

    return classify(dx, 0.5 * box_a[:, 2]), classify(dy, 0.5 * box_a[:, 3])


def spatial_loss_from_scores(scores: torch.Tensor, horizontal: torch.Tensor, vertical: torch.Tensor) -> torch.Tensor:
    """Mean over pairs of CE(scores[:, :3], horizontal) + CE(scores[:, 3:], vertical)."""
    scores = scores.float()
    per_pair = (F.cross_entropy(scores[:, :3], horizontal, reduction="none")
                + F.cross_entropy(scores[:, 3:], vertical, reduction="none"))
    return per_pair.mean()


def spatial_loss(model, feature_maps: torch.Tensor, region_image: torch.Tensor, region_boxes: torch.Tensor
                 ) -> torch.Tensor | None:
    """Relation loss over every ordered pair of regions of the same image; None when no image of
    the batch has two regions. ``feature_maps``: (B, C, g, g); ``region_image``: (R,) batch row."""
    losses = []
    for row in torch.unique(region_image).tolist():
        sel = (region_image == row).nonzero().view(-1)
        if len(sel) < 2:
            continue
        a, b = zip(*[(i, j) for i in sel.tolist() for j in sel.tolist() if i != j])
        boxes_a, boxes_b = region_boxes[list(a)], region_boxes[list(b)]
        horizontal, vertical = relation_targets(boxes_a, boxes_b)
        scores = model.spatial_logits(feature_maps[row], boxes_a, boxes_b)
        losses.append(spatial_loss_from_scores(scores, horizontal, vertical))
    return torch.stack(losses).mean() if losses else None


@dataclass
class LossWeights:
    itc: float = 1.0
    itm: float = 1.0
    grounding: float = 0.1
    spatial: float = 0.1


def total_loss(parts: dict[str, torch.Tensor], weights: LossWeights) -> torch.Tensor:
    """Weighted sum of the parts present (grounding/spatial may be absent for a batch)."""
    return sum(getattr(weights, name) * parts[name] for name in ("itc", "itm", "grounding", "spatial") if name in parts)
