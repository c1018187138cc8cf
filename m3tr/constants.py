"""Names shared by every part of m3tr: element classes, map-prior scenarios, splits, decodings.

The order of ``CLASSES`` is the class index used everywhere (labels, model heads,
evaluation tables).
"""

from __future__ import annotations

from enum import Enum, unique

from m3tr.errors import FieldError


@unique
class MapClass(str, Enum):
    """The five vector-map element classes of the M3TR benchmark."""

    DIVIDER_DASHED = "divider_dashed"
    DIVIDER_SOLID = "divider_solid"
    BOUNDARY = "boundary"
    CENTERLINE = "centerline"
    PED_CROSSING = "ped_crossing"


CLASSES: tuple[str, ...] = tuple(c.value for c in MapClass)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
DIVIDER_CLASSES: tuple[str, ...] = (MapClass.DIVIDER_DASHED.value, MapClass.DIVIDER_SOLID.value)


@unique
class Scenario(str, Enum):
    """Map-prior scenarios: which ground-truth elements the prior keeps."""

    EGO_LANE_MASKED = "ego_lane_masked"
    EGO_ROAD_MASKED = "ego_road_masked"
    BOUNDARIES_ONLY = "boundaries_only"
    CENTERLINES_ONLY = "centerlines_only"
    NO_PRIOR = "no_prior"
    NO_CENTERLINES = "no_centerlines"
    NO_PED_CROSSINGS = "no_ped_crossings"
    NO_BOUNDARIES = "no_boundaries"
    NO_DIVIDERS = "no_dividers"


SCENARIOS: tuple[str, ...] = tuple(s.value for s in Scenario)
#: Scenarios that need the ego lanelet; only datasets with lane topology (AV2-style) have them.
EGO_SCENARIOS: tuple[str, ...] = (Scenario.EGO_LANE_MASKED.value, Scenario.EGO_ROAD_MASKED.value)
#: The 7 scenarios of nuScenes-style datasets.
CLASS_SCENARIOS: tuple[str, ...] = tuple(s for s in SCENARIOS if s not in EGO_SCENARIOS)

SPLITS: tuple[str, ...] = ("train", "val", "test")


@unique
class Decoding(str, Enum):
    """How a detector's O2O queries become prediction rows (``predictions.decoding``).

    ``argmax``: one row per query, its most probable class (M3TR's mAP^C, the completion).
    ``topk``: the highest scores over query x class (MapTRv2's NMS-free coder; AP over all
    elements): a query can give rows of several classes.
    """

    ARGMAX = "argmax"
    TOPK = "topk"


DECODINGS: tuple[str, ...] = tuple(d.value for d in Decoding)


def check_scenarios(names, where: str) -> list[str]:
    """Return ``names`` as a list; an unknown one raises :class:`~m3tr.errors.FieldError` naming
    ``where`` (a key, e.g. the field of a configuration dataclass)."""
    names = list(names)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise FieldError(where, f"unknown scenario(s) {unknown}; known: {list(SCENARIOS)}")
    return names


def check_classes(names, where: str) -> list[str]:
    """Return ``names`` as a list; an unknown one raises :class:`~m3tr.errors.FieldError` naming ``where``."""
    names = list(names)
    unknown = [n for n in names if n not in CLASSES]
    if unknown:
        raise FieldError(where, f"unknown class(es) {unknown}; known: {list(CLASSES)}")
    return names


#: Map changes, named by what happened on the road (the stale prior still shows the road before).
CHANGE_TYPES: tuple[str, ...] = (
    "divider_shifted",       # a divider re-striped to one side: the prior has the old position
    "divider_type_changed",  # a white divider turned dashed <-> solid: the prior has the old type
    "crossing_removed",      # a crossing was removed: the prior still has it
    "crossing_added",        # a crossing was painted: the prior lacks it
    "lane_added",            # a lane added at a road's right edge: the prior lacks it
    "boundary_moved",        # a stretch of road edge moved: the prior has the old edge
)

#: Changes whose outdated prior element is in the prior (the rest leave a gap in it instead).
CHANGES_IN_PRIOR: tuple[str, ...] = ("divider_shifted", "divider_type_changed", "crossing_removed", "lane_added",
                                     "boundary_moved")

#: Changes that only annotations of real drives have (never made for a stale prior): the lane
#: geometry or paint changed in a way no type above names (a divider painted or removed, lanes
#: re-divided; TbV's ``lane_geometry_change`` without such detail, ``m3tr.changes.tbv``).
ANNOTATED_ONLY_CHANGE_TYPES: tuple[str, ...] = ("lane_geometry_changed",)
#: Every type a list of changes may hold: the stale priors' and the annotated-only ones.
ANNOTATED_CHANGE_TYPES: tuple[str, ...] = (*CHANGE_TYPES, *ANNOTATED_ONLY_CHANGE_TYPES)

#: ``change_type`` of a prior element: a change type, ``none`` (current) or ``other`` (outdated, no change near).
ELEMENT_CHANGE_TYPES: tuple[str, ...] = (*ANNOTATED_CHANGE_TYPES, "none", "other")
