"""Scripted demonstrators for the Fetch and stacking tasks, written against the observation layout.

They read only what the policy sees (``observation``, ``desired_goal``) and act with
``(dx, dy, dz, gripper)`` in ``[-1, 1]``. One module per family:

- :mod:`demos.scripted.base`: :class:`Quality` (Gaussian action noise, "hesitation", an imperfect
  grasp) and :class:`ScriptedDemonstrator`, the base class;
- :mod:`demos.scripted.fetch`: Reach, Push, PickAndPlace, Slide (the Fetch observation's offsets
  are in its docstring); their defaults are deliberately imperfect, like the paper's VR demos;
- :mod:`demos.scripted.stack`: :class:`StackDemonstrator` for ``FetchStack{N}[Step]-v0``, with
  :class:`StackQuality`'s situation-dependent errors (grasp offset, release height, aim);
- :mod:`demos.scripted.person`: the second style, ``"person"`` (:class:`PersonDemonstrator`, for
  Push, Slide and PickAndPlace), whose errors are functions of the situation (where the object and
  the goal are) instead of per-step coin flips, so that behaviour cloning inherits them instead of
  averaging them away; :class:`PersonQuality`'s one knob ``quality`` (0..1) scales them.

:func:`make_demonstrator` picks one by task and style. Measured success and failure breakdowns:
demos/README.md.
"""

from __future__ import annotations

from demos.scripted import fetch, stack
from demos.scripted.base import Quality, ScriptedDemonstrator
from demos.scripted.fetch import PickAndPlaceDemonstrator, PushDemonstrator, ReachDemonstrator, SlideDemonstrator
from demos.scripted.person import (
    DEFAULT_PERSON_QUALITY,
    PERSON_DEMONSTRATORS,
    PersonDemonstrator,
    PersonPickAndPlaceDemonstrator,
    PersonPushDemonstrator,
    PersonQuality,
    PersonSlideDemonstrator,
)
from demos.scripted.stack import StackDemonstrator, StackQuality

__all__ = [
    "Quality",
    "StackQuality",
    "ScriptedDemonstrator",
    "ReachDemonstrator",
    "PushDemonstrator",
    "PickAndPlaceDemonstrator",
    "SlideDemonstrator",
    "StackDemonstrator",
    "DEMONSTRATORS",
    "DEFAULT_QUALITY",
    "make_demonstrator",
    "PersonQuality",
    "PersonDemonstrator",
    "PersonPushDemonstrator",
    "PersonPickAndPlaceDemonstrator",
    "PersonSlideDemonstrator",
    "PERSON_DEMONSTRATORS",
    "DEFAULT_PERSON_QUALITY",
    "STYLES",
]

# task -> factory(quality, seed) of the scripted style, and its default quality per task
DEMONSTRATORS = {**fetch.DEMONSTRATORS, **stack.DEMONSTRATORS}
DEFAULT_QUALITY = {**fetch.DEFAULT_QUALITY, **stack.DEFAULT_QUALITY}
STYLES = ("scripted", "person")


def make_demonstrator(task: str, quality: Quality | None = None, seed: int = 0, style: str = "scripted") -> ScriptedDemonstrator:
    """The demonstrator of ``task`` in ``style``: ``"scripted"`` (``quality`` defaults to
    ``DEFAULT_QUALITY[task]``) or ``"person"`` (Push, Slide, PickAndPlace; ``quality`` a
    :class:`PersonQuality`, default ``DEFAULT_PERSON_QUALITY``)."""
    if style == "person":
        if task not in PERSON_DEMONSTRATORS:
            raise ValueError(f"No person-like demonstrator for {task!r}; available: {sorted(PERSON_DEMONSTRATORS)}.")
        return PERSON_DEMONSTRATORS[task](quality or DEFAULT_PERSON_QUALITY, seed)
    if style != "scripted":
        raise ValueError(f"Unknown demonstrator style {style!r}; expected one of {STYLES}.")
    if task not in DEMONSTRATORS:
        raise ValueError(f"No scripted demonstrator for {task!r}; available: {sorted(DEMONSTRATORS)}.")
    return DEMONSTRATORS[task](quality or DEFAULT_QUALITY[task], seed)
