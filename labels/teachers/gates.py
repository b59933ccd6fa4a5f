"""Critical-step gates: which states PRLL asks the teacher about (PRLL asks only at critical steps).

A gate reads the coarse slots of a state (``coarse_slots`` of its features: what its caption
shows, so it decides from what the teacher sees). States outside the gate get no suggestion, similarity or preference label, and
so no PRLL term during retraining.
"""

from __future__ import annotations

from typing import Callable


def _critical(s: dict) -> bool:
    """Something to decide: danger ahead, or following a slower car with a side lane that a
    careless change would hit (captioner revision 2: "closing" means following, not danger)."""
    return s["ahead"] == "close" or (s["ahead"] == "closing" and "blocked" in (s["left"], s["right"]))


def _danger_ahead(s: dict) -> bool:
    """Only a car dangerously close ahead (under 10 m, 3 s to collision, tailgating or cutting in)."""
    return s["ahead"] == "close"


GATES: dict[str, Callable[[dict], bool]] = {
    "critical": _critical,
    "danger-ahead": _danger_ahead,
    "all": lambda s: True,
}
DEFAULT_GATE = "critical"


def passes(gate: str, slots: dict) -> bool:
    """Whether a state with these coarse slots is inside the gate."""
    if gate not in GATES:
        raise ValueError(f"unknown gate {gate!r}; use one of {', '.join(GATES)}")
    return GATES[gate](slots)
