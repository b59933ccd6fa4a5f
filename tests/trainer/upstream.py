"""Diffing a verbatim copy of SB3 code against the installed upstream (the sb3-contrib way)."""

import difflib
import inspect


def marked_diff(upstream_fn, ours_fn) -> tuple[list[str], list[str]]:
    """(upstream lines ours replaced or dropped, lines ours added)."""
    upstream = inspect.getsource(upstream_fn).splitlines()
    ours = inspect.getsource(ours_fn).splitlines()
    ops = difflib.SequenceMatcher(a=upstream, b=ours, autojunk=False).get_opcodes()
    changed = [(tag, upstream[i1:i2], ours[j1:j2]) for tag, i1, i2, j1, j2 in ops if tag != "equal"]
    replaced = [line for _, old, _ in changed for line in old]
    added = [line for _, _, new in changed for line in new]
    return replaced, added
