"""Start a model from another model's weights: every tensor whose name and shape match.

What a model of the study does with its dataset's shared prior-free base (the ``base:``
section, :class:`m3tr.training.config.BaseConfig`): the BEV encoder, the decoder, the
heads and the learned queries are the base's where they have the base's shape; the
prior-query encoders (MapEX's A, M3TR's B / C and the MMP group, which the prior-free base
lacks) and any tensor of another shape (e.g. another ``num_queries``) keep the fresh
initialisation of :func:`m3tr.model.build_model`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import nn

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InitReport:
    """What :func:`load_matching` did.

    Attributes:
        copied: tensors of the model taken from the source (name and shape match).
        kept: tensors of the model left as initialised: absent from the source, or of another shape.
        unused: tensors of the source the model does not have.
    """

    copied: tuple[str, ...]
    kept: tuple[str, ...]
    unused: tuple[str, ...]

    def summary(self) -> dict[str, int]:
        return {"copied": len(self.copied), "kept": len(self.kept), "unused": len(self.unused)}


def load_matching(model: nn.Module, source: dict[str, torch.Tensor]) -> InitReport:
    """Copy every tensor of ``source`` (a state dict) into ``model`` whose name and shape match.

    Parameters and buffers alike; the rest of ``model`` is left untouched.
    """
    own = model.state_dict()
    copied = tuple(n for n, t in own.items() if n in source and tuple(source[n].shape) == tuple(t.shape))
    kept = tuple(n for n in own if n not in set(copied))
    unused = tuple(n for n in source if n not in own)
    with torch.no_grad():
        for name in copied:
            own[name].copy_(source[name].to(own[name].device, own[name].dtype))
    log.info("initialised %d tensors from the source; %d kept as initialised (%s%s); %d of the source unused",
             len(copied), len(kept), ", ".join(kept[:4]), " ..." if len(kept) > 4 else "", len(unused))
    return InitReport(copied, kept, unused)
