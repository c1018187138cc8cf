"""The M3TR detector: BEV encoder + MapTRv2 decoder fed with prior queries.

``build_model(cfg)`` wires the injected parts (BEV encoder, query encoder, decoder,
segmentation head) and returns ``(model, criterion)``; ``model(batch)`` follows the
model batch contract of the project; ``model.postprocess(outputs)`` (argmax per query, for
mAP^C and the completion) and ``model.postprocess_topk(outputs, max_num)`` (top-k over
query x class, for AP over all elements) turn the O2O predictions into per-sample element
lists in metres.

With ``point_encoder: none`` the model is MapTRv2; ``A`` + ``o2m_prior: smp`` is MapEX;
``C`` + ``mmp`` is M3TR.
"""

from __future__ import annotations

import torch
from torch import nn

from m3tr.model.bev import BEVFeatures, build_bev_encoder
from m3tr.model.config import ModelConfig
from m3tr.model.decoder import MapDecoder
from m3tr.model.losses import SetCriterion
from m3tr.model.matching import PriorAwareMatcher
from m3tr.model.queries import QueryEncoder, denormalize_points, prior_from_batch


class SegmentationHead(nn.Module):
    """Auxiliary BEV segmentation on the finest BEV level: ``num_classes`` logit maps (MapTRv2's
    ``seg_head``, ``seg_classes`` 1 or one per class)."""

    def __init__(self, dim: int, num_classes: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(dim, dim, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(dim, num_classes, 1))

    def forward(self, bev: BEVFeatures) -> torch.Tensor:
        return self.net(bev.finest)


class M3TR(nn.Module):
    """MapTRv2-style vector-map detector with optional prior queries.

    Args:
        cfg: the model configuration.
        bev_encoder: module ``batch -> BEVFeatures``.
        queries: the :class:`~m3tr.model.queries.QueryEncoder`.
        decoder: the :class:`~m3tr.model.decoder.MapDecoder`.
        seg_head: auxiliary BEV segmentation head (or ``None``).
    """

    def __init__(self, cfg: ModelConfig, bev_encoder: nn.Module, queries: QueryEncoder, decoder: MapDecoder,
                 seg_head: nn.Module | None) -> None:
        super().__init__()
        self.cfg = cfg
        self.bev_encoder = bev_encoder
        self.queries = queries
        self.decoder = decoder
        self.seg_head = seg_head

    def forward(self, batch: dict) -> dict:
        """Predict vector-map elements.

        Args:
            batch: the model batch contract dict (sensor inputs of the configured BEV
                encoder; ``gt_points``, ``gt_labels``, ``gt_in_prior`` to build prior
                queries when ``point_encoder != none``).

        Returns:
            A dict with

            * ``pred_logits`` ``(B, Q, num_classes)``: last-layer O2O class logits (sigmoid);
            * ``pred_points`` ``(B, Q, P, D)``: last-layer O2O points, normalised to [0, 1]
              over ``pc_range_m``;
            * ``aux_outputs``: list over the earlier layers of ``{"pred_logits", "pred_points"}``;
            * ``one2many`` (training with ``o2m_k > 0`` only): ``{"pred_logits" (B, kQ, C),
              "pred_points" (B, kQ, P, D), "aux_outputs", "is_prior_query" (B, kQ)}``;
            * ``is_prior_query`` ``(B, Q)`` bool: O2O slot carries a prior element;
            * ``prior_gt_index``: per sample ``(n_i,)`` int64 GT row of the prior in O2O
              slot ``j`` (empty without prior queries);
            * ``bev_seg`` ``(B, seg_classes, H, W)`` segmentation logits (when the head exists)
              and ``bev_extent_m`` ``(x_min, y_min, x_max, y_max)``;
            * ``image_view`` (camera encoder only): the encoder's
              :class:`~m3tr.model.bev.ImageView` (depth distribution and image-view
              segmentation logits for the auxiliary losses, when they are on).
        """
        cfg = self.cfg
        bev = self.bev_encoder(batch)
        b = bev.finest.shape[0]
        prior = None
        if cfg.use_prior:
            prior = prior_from_batch(batch, cfg.num_queries, cfg.point_dims, cfg.pc_range_m)
            prior.points_n = prior.points_n.to(bev.finest.device)
            prior.labels, prior.mask = prior.labels.to(bev.finest.device), prior.mask.to(bev.finest.device)
        with_o2m = self.training and cfg.o2m_k > 0
        qs = self.queries(b, prior, with_o2m)
        layers = self.decoder(qs, bev)
        n = qs.num_o2o
        o2o = [{"pred_logits": lg[:, :n], "pred_points": pt[:, :n]} for lg, pt in layers]
        outputs = {
            "pred_logits": o2o[-1]["pred_logits"],
            "pred_points": o2o[-1]["pred_points"],
            "aux_outputs": o2o[:-1],
            "is_prior_query": qs.is_prior[:, :n],
            "prior_gt_index": prior.gt_index if prior is not None else [torch.zeros(0, dtype=torch.long) for _ in range(b)],
            "bev_extent_m": bev.extent_m,
        }
        if with_o2m:
            o2m = [{"pred_logits": lg[:, n:], "pred_points": pt[:, n:]} for lg, pt in layers]
            outputs["one2many"] = {
                "pred_logits": o2m[-1]["pred_logits"],
                "pred_points": o2m[-1]["pred_points"],
                "aux_outputs": o2m[:-1],
                "is_prior_query": qs.is_prior[:, n:],
            }
        if self.seg_head is not None:
            outputs["bev_seg"] = self.seg_head(bev)
        if bev.image_view is not None:
            outputs["image_view"] = bev.image_view
        return outputs

    @torch.no_grad()
    def postprocess(self, outputs: dict) -> list[dict]:
        """Argmax decoding: one prediction per O2O query, sorted by descending score.

        The decoding of M3TR's mAP^C (``output_to_vecs`` of the released AV2 dataset) and of
        the completion: each query keeps only its most probable class.

        Returns:
            Per sample ``{"scores" (Q,) float, "labels" (Q,) int64, "points" (Q, P, D) metres
            (ego frame), "from_prior_query" (Q,) bool, "query" (Q,) int64}``; a query's score
            is its highest class probability, its label that class and ``query`` its O2O slot.
        """
        prob = outputs["pred_logits"].sigmoid()
        scores, labels = prob.max(-1)
        points = denormalize_points(outputs["pred_points"], self.cfg.pc_range_m)
        result = []
        for i in range(len(scores)):
            order = scores[i].argsort(descending=True)
            result.append(
                {
                    "scores": scores[i, order],
                    "labels": labels[i, order],
                    "points": points[i, order],
                    "from_prior_query": outputs["is_prior_query"][i, order],
                    "query": order,
                }
            )
        return result

    @torch.no_grad()
    def postprocess_prior(self, outputs: dict) -> list[dict]:
        """What the prior queries made of their prior elements (prior element ``j`` is O2O query ``j``).

        Returns:
            Per sample ``{"probs" (n, C) float, "points" (n, P, D) metres (ego frame)}`` for its
            ``n`` prior queries, in prior order: every class's probability and the refined element.
        """
        prob = outputs["pred_logits"].sigmoid()
        points = denormalize_points(outputs["pred_points"], self.cfg.pc_range_m)
        result = []
        for i in range(len(prob)):
            n = int(outputs["is_prior_query"][i].sum())
            result.append({"probs": prob[i, :n], "points": points[i, :n]})
        return result

    @torch.no_grad()
    def postprocess_topk(self, outputs: dict, max_num: int) -> list[dict]:
        """Top-k decoding over query x class scores (MapTRv2's ``MapTRNMSFreeCoder``).

        The ``max_num`` highest sigmoid scores over all (O2O query, class) pairs of a sample
        are kept, so one query can yield predictions of several classes, each with that
        query's points. The decoding of AP over all elements in MapTRv2 and M3TR.

        Returns:
            Per sample the keys of :meth:`postprocess`, each of length
            ``min(max_num, Q * num_classes)``, sorted by descending score.
        """
        if max_num < 1:
            raise ValueError(f"max_num must be >= 1, got {max_num}")
        prob = outputs["pred_logits"].sigmoid()
        b, q, c = prob.shape
        points = denormalize_points(outputs["pred_points"], self.cfg.pc_range_m)
        scores, flat = prob.reshape(b, q * c).topk(min(max_num, q * c), dim=-1)
        queries, labels = flat // c, flat % c
        return [
            {
                "scores": scores[i],
                "labels": labels[i],
                "points": points[i, queries[i]],
                "from_prior_query": outputs["is_prior_query"][i, queries[i]],
                "query": queries[i],
            }
            for i in range(b)
        ]


def set_reference_kernels(model: nn.Module, enabled: bool = True) -> nn.Module:
    """Switch every submodule that has a faster and a reference implementation of the same
    computation (``reference_kernels`` attribute: the pillar scatter-max, the grouped
    self-attention) to the reference one (``enabled``) or back; returns ``model``.

    The reference is the straightforward formulation the fast one is tested against and
    benchmarked with (``benchmarks/bench_train.py``); outputs and gradients agree to float
    rounding.
    """
    for module in model.modules():
        if hasattr(type(module), "reference_kernels"):
            module.reference_kernels = enabled
    return model


def build_model(cfg: ModelConfig) -> tuple[M3TR, SetCriterion]:
    """The detector and its criterion (:class:`~m3tr.model.losses.SetCriterion`) for ``cfg``."""
    seg = SegmentationHead(cfg.embed_dim, cfg.loss.seg_classes) if cfg.loss.seg > 0 else None
    model = M3TR(cfg, build_bev_encoder(cfg), QueryEncoder(cfg), MapDecoder(cfg), seg)
    lc = cfg.loss
    matcher = PriorAwareMatcher(lc.cost_cls, lc.cost_pts, lc.focal_alpha, lc.focal_gamma)
    return model, SetCriterion(cfg, matcher)
