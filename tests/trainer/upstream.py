"""What the PRLL backbone tests share: diffing a verbatim copy of SB3 code against the installed
upstream (the sb3-contrib way), and a similarity lookup that favours one action."""

import difflib
import inspect

import numpy as np

from labels.vocab import LANE_RIGHT, N_ACTIONS

FAVOURED = LANE_RIGHT


class FavourOne:
    """Every state gets a similarity row that favours one action (FAVOURED)."""

    def __call__(self, obs):
        sims = np.full((len(obs), N_ACTIONS), 0.2, dtype=np.float32)
        sims[:, FAVOURED] = 1.0
        return sims, np.ones(len(obs), dtype=np.float32)


def marked_diff(upstream_fn, ours_fn) -> tuple[list[str], list[str]]:
    """(upstream lines ours replaced or dropped, lines ours added)."""
    upstream = inspect.getsource(upstream_fn).splitlines()
    ours = inspect.getsource(ours_fn).splitlines()
    ops = difflib.SequenceMatcher(a=upstream, b=ours, autojunk=False).get_opcodes()
    changed = [(tag, upstream[i1:i2], ours[j1:j2]) for tag, i1, i2, j1, j2 in ops if tag != "equal"]
    replaced = [line for _, old, _ in changed for line in old]
    added = [line for _, _, new in changed for line in new]
    return replaced, added


def assert_upstream_plus_marked_lines(upstream_fn, ours_fn, max_added: int, mark: str = "# PRLL") -> None:
    """Ours is upstream with only added lines, each marked ``mark``, and at most ``max_added`` of them.

    Fails when an SB3 upgrade changes the upstream function: re-copy it then.
    """
    replaced, added = marked_diff(upstream_fn, ours_fn)
    assert not replaced, f"upstream lines changed or dropped: {replaced}"
    unmarked = [line for line in added if mark not in line]
    assert not unmarked, f"added lines without a {mark} mark: {unmarked}"
    assert 0 < len(added) <= max_added
