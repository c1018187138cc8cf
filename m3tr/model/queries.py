"""Decoder queries: MapTRv2 hierarchical queries and M3TR's prior queries.

MapTRv2 (Liao et al., 2023) builds the query of point ``i`` of instance ``q`` as an
instance embedding plus a point embedding, both learned, for the content and for the
positional part; its reference point is a linear projection of the positional query
passed through a sigmoid. Queries come in two groups: ``num_queries`` one-to-one (O2O)
and ``o2m_k * num_queries`` one-to-many (O2M) queries, the latter arranged as ``o2m_k``
tiles of ``num_queries`` slots.

Prior queries (MapEX, Sun et al. 2024; M3TR, Immel et al. 2025): prior element ``j`` (the
``j``-th ground-truth row with ``gt_in_prior``, capped at ``num_queries``) occupies O2O
slot ``j``. Its points are normalised to [0, 1] by the perception range, mapped with the
inverse sigmoid and written into the first ``point_dims`` entries of a zero vector of
width ``embed_dim``, followed by the one-hot of its class ("zero-padded prior"). The
point-query encoders then set, for a prior slot:

* ``A`` (MapEX): content = zero-padded prior; positional = learned (as a plain query);
  reference = sigmoid(linear(positional)).
* ``B``: content = zero-padded prior + a learned prior embedding (zero-initialised, one
  per O2O slot and point); positional and reference as ``A``.
* ``C`` (M3TR): content as ``B``; positional = zero-padded prior + a second learned prior
  embedding; reference = the prior points themselves.

``o2m_prior = smp`` keeps prior queries in the O2O group only; ``mmp`` also writes the
prior into slot ``j`` of every O2M tile (sharing the per-slot prior embeddings).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

INVERSE_SIGMOID_EPS = 1e-5


def inverse_sigmoid(x: torch.Tensor, eps: float = INVERSE_SIGMOID_EPS) -> torch.Tensor:
    """``log(x / (1 - x))`` with ``x`` clamped to [0, 1] and both terms to ``>= eps``."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def normalize_points(points_m: torch.Tensor, pc_range_m) -> torch.Tensor:
    """Metres ``(..., D)`` -> [0, 1] coordinates over the perception range (not clamped)."""
    d = points_m.shape[-1]
    lo = points_m.new_tensor(pc_range_m[:3][:d])
    hi = points_m.new_tensor(pc_range_m[3:][:d])
    return (points_m - lo) / (hi - lo)


def denormalize_points(points_n: torch.Tensor, pc_range_m) -> torch.Tensor:
    """[0, 1] coordinates ``(..., D)`` -> metres in the ego frame."""
    d = points_n.shape[-1]
    lo = points_n.new_tensor(pc_range_m[:3][:d])
    hi = points_n.new_tensor(pc_range_m[3:][:d])
    return points_n * (hi - lo) + lo


def zero_padded_prior(points_n: torch.Tensor, labels: torch.Tensor, embed_dim: int, num_classes: int) -> torch.Tensor:
    """The "zero-padded point information" of prior elements.

    Args:
        points_n: ``(..., P, D)`` points normalised to [0, 1].
        labels: ``(...)`` class indices.
        embed_dim: width ``C`` of the vector.
        num_classes: length of the one-hot.

    Returns:
        ``(..., P, C)``: entries ``[:D]`` = inverse sigmoid of the point, ``[D:D + num_classes]``
        = one-hot of the class (the same for every point), the rest zero.
    """
    d = points_n.shape[-1]
    out = points_n.new_zeros(points_n.shape[:-1] + (embed_dim,))
    out[..., :d] = inverse_sigmoid(points_n)
    onehot = F.one_hot(labels.long(), num_classes).to(points_n.dtype)
    out[..., d : d + num_classes] = onehot[..., None, :].expand(out.shape[:-1] + (num_classes,))
    return out


@dataclass
class PriorSet:
    """The prior elements of a batch laid out by O2O slot.

    Attributes:
        points_n: ``(B, num_queries, P, D)`` normalised prior points (zero in empty slots).
        labels: ``(B, num_queries)`` class index (0 in empty slots).
        mask: ``(B, num_queries)`` bool, slot holds a prior element (slots ``0..n_i-1``).
        gt_index: per sample ``(n_i,)`` int64 GT row of the prior element in slot ``j``.
    """

    points_n: torch.Tensor
    labels: torch.Tensor
    mask: torch.Tensor
    gt_index: list[torch.Tensor]


@dataclass
class QuerySet:
    """Decoder input for all query groups (O2O first, then the O2M tiles).

    Attributes:
        content: ``(B, Q_total, P, C)`` query content ("point embedding").
        pos: ``(B, Q_total, P, C)`` positional query.
        ref: ``(B, Q_total, P, D)`` initial reference points in [0, 1].
        is_prior: ``(B, Q_total)`` bool, the slot carries a prior element.
        num_o2o: number of O2O queries (the first ``num_o2o`` of ``Q_total``).
    """

    content: torch.Tensor
    pos: torch.Tensor
    ref: torch.Tensor
    is_prior: torch.Tensor
    num_o2o: int


def prior_from_batch(batch: dict, num_queries: int, point_dims: int, pc_range_m) -> PriorSet:
    """Collect the prior elements (GT rows with ``gt_in_prior``, in row order, capped).

    Raises:
        ValueError: the GT has fewer point dimensions than ``point_dims``.
    """
    gt_points, gt_labels, gt_in_prior = batch["gt_points"], batch["gt_labels"], batch["gt_in_prior"]
    b = len(gt_points)
    p = gt_points[0].shape[1] if b and gt_points[0].ndim == 3 else 0
    device = gt_points[0].device if b else torch.device("cpu")
    points = torch.zeros(b, num_queries, max(p, 1), point_dims, device=device)
    labels = torch.zeros(b, num_queries, dtype=torch.long, device=device)
    mask = torch.zeros(b, num_queries, dtype=torch.bool, device=device)
    gt_index = []
    for i in range(b):
        pts = gt_points[i]
        if pts.shape[-1] < point_dims:
            raise ValueError(f"batch['gt_points'][{i}]: has {pts.shape[-1]} point dims, model.point_dims is {point_dims}")
        rows = torch.nonzero(gt_in_prior[i].to(torch.bool), as_tuple=False).flatten()[:num_queries].to(device)
        n = len(rows)
        gt_index.append(rows)
        if n:
            points[i, :n] = normalize_points(pts[rows, :, :point_dims].float(), pc_range_m)
            labels[i, :n] = gt_labels[i][rows].to(device)
            mask[i, :n] = True
    return PriorSet(points_n=points, labels=labels, mask=mask, gt_index=gt_index)


class QueryEncoder(nn.Module):
    """Builds the :class:`QuerySet` from learned embeddings and an optional :class:`PriorSet`.

    Args:
        cfg: :class:`~m3tr.model.config.ModelConfig` (``embed_dim``, ``num_queries``,
            ``o2m_k``, ``num_points``, ``point_dims``, ``point_encoder``, ``o2m_prior``).
    """

    def __init__(self, cfg) -> None:
        super().__init__()
        self.embed_dim = cfg.embed_dim
        self.num_queries = cfg.num_queries
        self.o2m_k = cfg.o2m_k
        self.num_points = cfg.num_points
        self.point_dims = cfg.point_dims
        self.num_classes = cfg.num_classes
        self.encoder = cfg.point_encoder
        self.o2m_prior = cfg.o2m_prior
        q_total = cfg.num_queries * (1 + cfg.o2m_k)
        c, p = cfg.embed_dim, cfg.num_points
        self.instance_content = nn.Embedding(q_total, c)
        self.instance_pos = nn.Embedding(q_total, c)
        self.point_content = nn.Embedding(p, c)
        self.point_pos = nn.Embedding(p, c)
        self.ref_proj = nn.Linear(c, cfg.point_dims)
        if self.encoder in ("B", "C"):
            self.prior_content = nn.Parameter(torch.zeros(cfg.num_queries, p, c))
        if self.encoder == "C":
            self.prior_pos = nn.Parameter(torch.zeros(cfg.num_queries, p, c))

    def forward(self, batch_size: int, prior: PriorSet | None, with_o2m: bool) -> QuerySet:
        """Queries for ``batch_size`` samples; O2M tiles only when ``with_o2m``."""
        n_o2o = self.num_queries
        q = n_o2o * (1 + self.o2m_k) if with_o2m else n_o2o
        content = self.instance_content.weight[:q, None] + self.point_content.weight[None]
        pos = self.instance_pos.weight[:q, None] + self.point_pos.weight[None]
        content = content[None].expand(batch_size, -1, -1, -1)
        pos = pos[None].expand(batch_size, -1, -1, -1)
        ref = self.ref_proj(pos).sigmoid()
        device = content.device
        is_prior = torch.zeros(batch_size, q, dtype=torch.bool, device=device)
        if prior is None or self.encoder == "none":
            return QuerySet(content, pos, ref, is_prior, n_o2o)
        if prior.points_n.shape[2] != self.num_points:
            raise ValueError(f"gt_points: have {prior.points_n.shape[2]} points per element, model.num_points is {self.num_points}")
        tiles = 1 + (self.o2m_k if (with_o2m and self.o2m_prior == "mmp") else 0)
        zp = zero_padded_prior(prior.points_n, prior.labels, self.embed_dim, self.num_classes)  # (B, n_o2o, P, C)
        prior_content = zp
        if self.encoder in ("B", "C"):
            prior_content = zp + self.prior_content[None]
        prior_pos = zp + self.prior_pos[None] if self.encoder == "C" else None
        slot = prior.mask.clone()  # (B, n_o2o)
        mask_t = torch.zeros(batch_size, q, dtype=torch.bool, device=device)
        mask_t[:, : n_o2o * tiles] = slot.repeat(1, tiles)
        m = mask_t[..., None, None]
        content = torch.where(m, _tile(prior_content, tiles, q), content)
        if prior_pos is not None:
            pos = torch.where(m, _tile(prior_pos, tiles, q), pos)
            ref = torch.where(mask_t[..., None, None], _tile(prior.points_n.clamp(0.0, 1.0), tiles, q), ref)
        return QuerySet(content, pos, ref, mask_t, n_o2o)


def _tile(x: torch.Tensor, tiles: int, q_total: int) -> torch.Tensor:
    """Repeat ``(B, n, ...)`` ``tiles`` times along dim 1 and zero-pad to ``q_total``."""
    t = x.repeat((1, tiles) + (1,) * (x.ndim - 2))
    if t.shape[1] < q_total:
        pad = t.new_zeros((t.shape[0], q_total - t.shape[1]) + t.shape[2:])
        t = torch.cat([t, pad], dim=1)
    return t
