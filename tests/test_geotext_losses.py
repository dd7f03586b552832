"""Each GeoText loss on a case small enough to check by hand, and one training step lowering the total."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from cgrs.training.losses import (
    LossWeights,
    box_losses,
    itc_loss,
    itm_loss_from_logits,
    matching_loss,
    relation_targets,
    sample_hard_negatives,
    spatial_loss,
    spatial_loss_from_scores,
    total_loss,
)
from test_geotext_helpers import make_train_folder, one_thread, tiny_model, tokenizer  # noqa: F401

E = math.e


def test_itc_loss_by_hand():
    eye = torch.eye(2)
    # distinct images: each row is softmax([1, 0]) -> loss log(1 + e^-1) both ways
    assert itc_loss(eye, eye, 1.0).item() == pytest.approx(math.log(1 + 1 / E), abs=1e-6)
    assert itc_loss(eye, eye, 1.0, torch.tensor([0, 1])).item() == pytest.approx(math.log(1 + 1 / E), abs=1e-6)
    # one image id for both pairs: targets (1/2, 1/2) -> log(1 + e) - 1/2
    assert itc_loss(eye, eye, 1.0, torch.tensor([7, 7])).item() == pytest.approx(math.log(1 + E) - 0.5, abs=1e-6)
    # temperature divides the logits: 0.5 doubles them
    assert itc_loss(eye, eye, 0.5).item() == pytest.approx(math.log(1 + E ** -2), abs=1e-6)


def test_itm_loss_by_hand():
    pos = torch.tensor([[0.0, 2.0]])
    neg = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    expected = (math.log(1 + E ** -2) + math.log(1 + 1 / E) + math.log(2)) / 3
    assert itm_loss_from_logits(pos, neg).item() == pytest.approx(expected, abs=1e-6)


def test_hard_negatives_come_from_other_images():
    # three pairs, the first two of one image; similarities strongly favour image/text 1 for pair 2
    feats = F.normalize(torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.9, 0.1]]), dim=-1)
    idx = torch.tensor([0, 0, 1])
    for seed in range(20):
        neg_img, neg_txt = sample_hard_negatives(feats, feats, 0.05, idx, torch.Generator().manual_seed(seed))
        assert neg_img[:2].tolist() == [2, 2] and neg_txt[:2].tolist() == [2, 2]   # the only other image
        assert neg_img[2].item() == 1 and neg_txt[2].item() == 1                   # the far likelier one
    # a batch of one image id has no negatives at all
    neg_img, neg_txt = sample_hard_negatives(feats, feats, 0.07, torch.tensor([3, 3, 3]))
    assert neg_img.tolist() == [-1, -1, -1] and neg_txt.tolist() == [-1, -1, -1]


def test_matching_loss_is_the_cross_entropy_of_the_batched_pairs():
    model = tiny_model()
    cfg = model.config
    torch.manual_seed(3)
    with torch.no_grad():
        tokens = model.embed_image(torch.randn(4, 3, cfg.image_res, cfg.image_res))
        ids = torch.randint(1000, 3000, (4, 7))
        mask = torch.ones_like(ids)
        text = model.embed_text(ids, mask)
        img_f, txt_f = model.image_feat(tokens), model.text_feat(text)
        idx = torch.tensor([0, 0, 1, 2])
        loss = matching_loss(model, tokens, img_f, text, mask, txt_f, idx, torch.Generator().manual_seed(5))
        neg_img, neg_txt = sample_hard_negatives(img_f, txt_f, model.temp, idx, torch.Generator().manual_seed(5))
        pos = torch.cat([model.itm_logits(text[i:i + 1], mask[i:i + 1], tokens[i:i + 1]) for i in range(4)])
        neg = torch.cat([model.itm_logits(text[t:t + 1], mask[t:t + 1], tokens[neg_img[t]:neg_img[t] + 1]) for t in range(4)]
                        + [model.itm_logits(text[neg_txt[i]:neg_txt[i] + 1], mask[:1], tokens[i:i + 1]) for i in range(4)])
    assert loss.item() == pytest.approx(itm_loss_from_logits(pos, neg).item(), abs=1e-5)


def test_box_losses_by_hand():
    same = torch.tensor([[0.5, 0.5, 0.2, 0.2]])
    l1, giou = box_losses(same, same)
    assert l1.item() == pytest.approx(0.0) and giou.item() == pytest.approx(0.0, abs=1e-6)
    # nested: IoU 0.04/0.16 = 0.25, the hull is the target -> GIoU loss 0.75; L1 0.2 + 0.2
    l1, giou = box_losses(same, torch.tensor([[0.5, 0.5, 0.4, 0.4]]))
    assert l1.item() == pytest.approx(0.4, abs=1e-6) and giou.item() == pytest.approx(0.75, abs=1e-6)
    # disjoint: IoU 0, union 0.08, hull 0.7 x 0.2 -> GIoU -(0.14 - 0.08)/0.14; L1 0.5
    l1, giou = box_losses(torch.tensor([[0.25, 0.5, 0.2, 0.2]]), torch.tensor([[0.75, 0.5, 0.2, 0.2]]))
    assert l1.item() == pytest.approx(0.5, abs=1e-6) and giou.item() == pytest.approx(1 + 0.06 / 0.14, abs=1e-6)
    # averaged over boxes
    l1, giou = box_losses(torch.cat([same, torch.tensor([[0.25, 0.5, 0.2, 0.2]])]),
                          torch.tensor([[0.5, 0.5, 0.4, 0.4], [0.75, 0.5, 0.2, 0.2]]))
    assert l1.item() == pytest.approx(0.45, abs=1e-6) and giou.item() == pytest.approx((0.75 + 1 + 0.06 / 0.14) / 2, abs=1e-6)


def test_spatial_relation_classes_from_box_centres():
    a = torch.tensor([[0.2, 0.5, 0.1, 0.1], [0.5, 0.2, 0.2, 0.2], [0.8, 0.9, 0.1, 0.1], [0.5, 0.5, 0.4, 0.4]])
    b = torch.tensor([[0.8, 0.5, 0.1, 0.1], [0.55, 0.8, 0.1, 0.1], [0.2, 0.1, 0.1, 0.1], [0.6, 0.4, 0.1, 0.1]])
    h, v = relation_targets(a, b)
    # A left of B (dx < 0) -> 2; |dx| < w_A/2 -> 1 (centre); dx > 0 -> 0 ... as the official compute_rela
    assert h.tolist() == [2, 1, 0, 1] and v.tolist() == [1, 2, 0, 1]
    assert (3 * h + v).tolist() == [7, 5, 0, 4]   # the 9-way class
    assert len(set((3 * torch.arange(3).repeat_interleave(3) + torch.arange(3).repeat(3)).tolist())) == 9


def test_spatial_loss_is_the_nine_class_cross_entropy():
    uniform = torch.zeros(2, 6)
    h, v = torch.tensor([0, 2]), torch.tensor([1, 1])
    assert spatial_loss_from_scores(uniform, h, v).item() == pytest.approx(math.log(9), abs=1e-6)
    scores = torch.tensor([[2.0, -1.0, 0.5, 0.0, 1.0, -2.0], [0.3, 0.1, 3.0, -1.0, 2.0, 0.0]])
    joint = (F.log_softmax(scores[:, :3], 1)[:, :, None] + F.log_softmax(scores[:, 3:], 1)[:, None, :]).reshape(2, 9)
    nine_way = F.nll_loss(joint, 3 * h + v)
    assert spatial_loss_from_scores(scores, h, v).item() == pytest.approx(nine_way.item(), abs=1e-6)


def test_spatial_loss_over_the_ordered_pairs_of_each_image():
    model = tiny_model()
    cfg = model.config
    torch.manual_seed(4)
    maps = model.feature_map(model.embed_image(torch.randn(3, 3, cfg.image_res, cfg.image_res)))
    boxes = torch.tensor([[0.3, 0.3, 0.2, 0.2], [0.7, 0.7, 0.3, 0.3], [0.5, 0.2, 0.4, 0.2], [0.5, 0.5, 0.5, 0.5]])
    rows = torch.tensor([0, 0, 0, 2])          # image 0: 3 regions (6 ordered pairs); image 2: one region
    loss = spatial_loss(model, maps, rows, boxes)
    pairs = [(i, j) for i in range(3) for j in range(3) if i != j]
    a, b = boxes[[p[0] for p in pairs]], boxes[[p[1] for p in pairs]]
    h, v = relation_targets(a, b)
    expected = spatial_loss_from_scores(model.spatial_logits(maps[0], a, b), h, v)
    assert loss.item() == pytest.approx(expected.item(), abs=1e-5)
    assert spatial_loss(model, maps, torch.tensor([0, 1]), boxes[:2]) is None
    loss.backward()
    assert model.spatial_head[0].weight.grad is not None and model.model_map.fc.weight.grad is not None


def test_total_weights_grounding_and_spatial_by_a_tenth():
    parts = {"itc": torch.tensor(1.0), "itm": torch.tensor(2.0), "grounding": torch.tensor(3.0), "spatial": torch.tensor(4.0)}
    assert total_loss(parts, LossWeights()).item() == pytest.approx(1 + 2 + 0.1 * (3 + 4))
    assert total_loss({"itc": parts["itc"], "itm": parts["itm"]}, LossWeights()).item() == pytest.approx(3.0)
    assert total_loss(parts, LossWeights(spatial=1.0)).item() == pytest.approx(1 + 2 + 0.3 + 4)


def test_one_training_step_lowers_the_loss(tmp_path):
    from cgrs.training.geotext import compute_losses, param_groups
    from cgrs.training.geotext_data import Collate, GeoTextTrainDataset, read_train_json

    model = tiny_model()
    cfg = model.config
    records = read_train_json(make_train_folder(tmp_path, buildings=3, images_per_building=1, captions=2))
    data = GeoTextTrainDataset(records, cfg.image_res, cfg.image_mean, cfg.image_std, augment=False)
    batch = Collate(tokenizer(), cfg.max_tokens)([data[i] for i in range(len(data))])
    assert {"region_image", "region_ids", "region_boxes"} <= set(batch)
    model.train()
    optimizer = torch.optim.AdamW(param_groups(model, 0.01), lr=1e-4, betas=(0.9, 0.98), eps=1e-8)
    before = compute_losses(model, batch, LossWeights(), torch.Generator().manual_seed(0))
    assert set(before) == {"itc", "itm", "grounding", "spatial", "total"}
    before["total"].backward()
    optimizer.step()
    with torch.no_grad():
        after = compute_losses(model, batch, LossWeights(), torch.Generator().manual_seed(0))
    assert after["total"].item() < before["total"].item()
