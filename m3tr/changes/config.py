"""Typed configuration of the ``stale:`` and ``changes:`` sections of ``params.yaml``.

``stale:`` says how the stale priors are made from the true maps of a split's logs
(:mod:`m3tr.changes.stale`); ``changes:`` how the prior elements are scored for being
outdated and how the scores are evaluated (:mod:`m3tr.changes.detect`,
:mod:`m3tr.changes.evaluate`). Both are parsed strictly: unknown keys and values outside
their ranges raise :class:`m3tr.errors.ConfigError` naming the key path.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

from m3tr.config import Ascending, Checked, Range, Unique
from m3tr.constants import ANNOTATED_CHANGE_TYPES, CHANGE_TYPES, CHANGES_IN_PRIOR  # noqa: F401 (the section's vocabulary)
from m3tr.errors import FieldError


@dataclass(frozen=True)
class StaleConfig(Checked):
    """The ``stale:`` section: stale priors of one split's logs.

    Attributes:
        datasets: the AV2-layout datasets that get stale priors, one ``stale@<dataset>``
            stage each (``changes@`` reads ``av2``'s); empty: none.
        split: the split whose logs get a stale prior.
        seed: the same seed and maps give the same stale priors.
        rates: per change type, the chance that each candidate element of a log changes
            (candidates: elements within ``near_m`` of the log's trajectory).
        near_m: how close to the trajectory a changed element is (so that samples see it).
        shift_m: (min, max) lateral displacement of a shifted divider or a moved road edge;
            a divider moves by at most 40 % of its narrower lane.
        stretch_m: length of a moved road-edge stretch (tapered to zero at its ends).
        crossing_width_m: width of a crossing that the prior has and the road lost.
        min_spacing_m: changes of a log are at least this far apart, so each outdated prior
            element is explained by one change.
    """

    datasets: Annotated[tuple[str, ...], Unique()] = ("av2",)
    split: Literal["train", "val", "test"] = "val"
    seed: int = 0
    rates: Annotated[dict[str, float], Range(ge=0.0, le=1.0)] = field(
        default_factory=lambda: {t: 0.2 for t in CHANGE_TYPES})
    near_m: Annotated[float, Range(gt=0.0)] = 20.0
    shift_m: Annotated[tuple[float, float], Range(ge=0.05, le=5.0), Ascending(strict=False)] = (0.5, 2.0)
    stretch_m: Annotated[float, Range(ge=4.0)] = 30.0
    crossing_width_m: Annotated[float, Range(gt=0.0)] = 4.0
    min_spacing_m: Annotated[float, Range(ge=0.0)] = 15.0

    def __post_init__(self) -> None:
        super().__post_init__()
        unknown = sorted(set(self.rates) - set(CHANGE_TYPES))
        if unknown:
            raise FieldError("rates", f"unknown change type(s) {unknown}; allowed: {list(CHANGE_TYPES)}")

    def rate(self, change_type: str) -> float:
        return float(self.rates.get(change_type, 0.0))


@dataclass(frozen=True)
class ChangesConfig(Checked):
    """The ``changes:`` section: change detection on the stale priors and its evaluation.

    Attributes:
        models: the prior models scored, one ``changes@<model>`` stage each (keys of
            ``models:``); empty: no change-detection stage.
        baseline: the prior-free model whose predictions the baseline compares the prior with.
        displacement_scale_m: a refined (or predicted) element this far from the prior
            element counts ``1/e`` as much as one on top of it.
        threshold: a prior element whose outdated score reaches this is judged outdated.
        outdated_m: ground truth: a prior element of a sample is outdated when one of its
            points lies farther than this from every true element of its class in that sample.
        attribution_m: an outdated element is explained by the nearest change within this
            distance (else its change type is ``other``).
        point_spacing_m: spacing of the points the ground-truth rule tests.
        annotation_m: ground truth on logs with annotated changes and no true map (TbV): a
            prior element is outdated when it comes within this distance of an annotated
            change that outdates its class (:func:`m3tr.changes.detect.annotated_outdated`).
    """

    models: Annotated[tuple[str, ...], Unique()] = ("m3tr_generalist",)
    baseline: str = "maptrv2"
    displacement_scale_m: Annotated[float, Range(gt=0.0)] = 1.0
    threshold: Annotated[float, Range(ge=0.0, le=1.0)] = 0.5
    outdated_m: Annotated[float, Range(gt=0.0)] = 0.25
    attribution_m: Annotated[float, Range(gt=0.0)] = 3.0
    point_spacing_m: Annotated[float, Range(gt=0.0)] = 0.5
    annotation_m: Annotated[float, Range(gt=0.0)] = 2.0
    device: Literal["auto", "cpu", "cuda"] = "auto"
