"""Named human preferences for PRLL's preference reward, versioned like prompts.

The id (``cautious-1``) is stored in ``preferences.preference``; change a text and bump
its version, and the label stage asks again under the new id while old verdicts stay.
"""

from __future__ import annotations

PREFERENCES = {
    "cautious-1": "a cautious, safety-first driver who keeps large gaps and avoids risky lane changes",
    "urgent-1": "an urgent driver who must arrive soon and overtakes whenever it is safe",
}
DEFAULT_PREFERENCE = "cautious-1"


def resolve(name: str) -> str:
    """Accept ``cautious`` or ``cautious-1``; return the versioned id."""
    if name in PREFERENCES:
        return name
    matches = sorted(p for p in PREFERENCES if p.rsplit("-", 1)[0] == name)
    if not matches:
        raise ValueError(f"unknown preference {name!r}; use one of {', '.join(PREFERENCES)}")
    return matches[-1]
