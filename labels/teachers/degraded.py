"""Teachers of declared quality, derived from a stored teacher's labels (no call, no LLM).

``noisy:<source>@<A>`` keeps the source's choice at each state key with probability A, else picks
one of the four other actions; ``biased:<source>:<ACTION>@<A>`` keeps it with probability A, else
says ACTION (a dropped label whose source choice already is ACTION stays as it was, so its
agreement with the source is at least A). Every draw is a blake2b hash of (state key, seed, A), so
two identical runs give identical labels and no random state is involved.

A key's *source choice* is the source's expert action there; where the source has no expert label
for the key, its critic row's top action, else its suggestions' top action (the similarity row).
Once a key's new choice ``c`` is drawn, every task of the source that the key has follows it:

- expert: ``c``.
- critic: the source's row with two scores swapped: ``c``'s and the top one's (the source choice's
  when it holds the top score, else the first action with the top score). So ``c`` gets the
  source's top score, the action that had it gets ``c``'s old score, and the row keeps its values.
- prefer: per preference, the source's verdicts with ``c``'s and the source choice's swapped.
- suggest: the suggestions (texts) and their similarity row of a *donor*: a key of the same
  captioner, with suggestions under the same prompt version, whose source choice is ``c`` (the one
  with the highest hash of (key, donor): rendezvous hashing, so more donors leave a key's donor be).
  The similarity is a function of the texts alone, so the pair stays consistent and every text is
  one the store has embedded. A key with no donor for ``c`` gets no suggestions.

A kept key (``c`` = the source choice) keeps every row as it was.
"""

from __future__ import annotations

import hashlib
import math

from labels.vocab import ACTION_NAMES, N_ACTIONS

NOISY, BIASED = "noisy", "biased"
KINDS = (NOISY, BIASED)
DERIVATION = "degraded-2"
"""The version of these rules; recorded with every run that writes such a teacher."""
DEFAULT_SEED = 0
ONE, PER_SEED = "one", "per-seed"
DRAWS = (ONE, PER_SEED)
"""How a teacher-quality sweep draws its noisy teachers: one draw per agreement (hash seed 0) that every
training seed trains on, or each training seed's own draw (hash seed = the training seed: ``+s<seed>``),
so that a band over training seeds covers the teacher's draw too."""


def check_agreement(agreement: float) -> float:
    """A in [0, 1]; ValueError otherwise (NaN included)."""
    if not isinstance(agreement, (int, float)) or isinstance(agreement, bool) or not math.isfinite(agreement) \
            or not 0.0 <= float(agreement) <= 1.0:
        raise ValueError(f"--agreement must be a number in [0, 1], got {agreement!r}")
    return float(agreement) + 0.0  # -0.0 is 0.0: one name per teacher


def bias_action(name: str) -> int:
    """The action index of an action name (SLOWER, slower, ...); ValueError for another word."""
    upper = (name or "").strip().upper()
    if upper not in ACTION_NAMES:
        raise ValueError(f"unknown --bias action {name!r}; use one of {', '.join(ACTION_NAMES)}")
    return ACTION_NAMES.index(upper)


def agreement_text(agreement: float) -> str:
    """A as the teacher name writes it: two decimals (0.50) where they are exact, else repr (0.333)."""
    a = check_agreement(agreement)
    text = f"{a:.2f}"
    return text if float(text) == a else repr(a)


def teacher_name(kind: str, source: str, agreement: float, bias: int | None = None, seed: int = DEFAULT_SEED) -> str:
    """``noisy:rules@0.50``, ``biased:rules:SLOWER@0.50``; a seed other than 0 adds ``+s<seed>``."""
    if kind not in KINDS:
        raise ValueError(f"unknown derived teacher {kind!r}; use {' or '.join(KINDS)}")
    middle = f"{source}:{ACTION_NAMES[bias]}" if kind == BIASED else source
    return f"{kind}:{middle}@{agreement_text(agreement)}" + (f"+s{seed}" if seed != DEFAULT_SEED else "")


def _draw(purpose: str, key: str, seed: int, agreement: str) -> int:
    """A 64-bit integer from blake2b of (purpose, state key, seed, A)."""
    text = f"{purpose}\x1f{key}\x1f{seed}\x1f{agreement}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "big")


def kept(key: str, agreement: float, seed: int = DEFAULT_SEED) -> bool:
    """Whether the key keeps its source choice: a uniform 64-bit draw below A x 2^64 (always at 1, never at 0)."""
    return _draw("keep", key, seed, agreement_text(agreement)) < agreement * 2.0 ** 64


def choose(kind: str, key: str, source_choice: int, agreement: float, seed: int = DEFAULT_SEED,
           bias: int | None = None) -> int:
    """The derived teacher's choice at ``key`` (see the module's rules)."""
    if kept(key, agreement, seed):
        return source_choice
    if kind == BIASED:
        return bias
    others = [a for a in range(N_ACTIONS) if a != source_choice]
    return others[_draw("other", key, seed, agreement_text(agreement)) % len(others)]


def pick_donor(key: str, donors: list[str], agreement: float, seed: int = DEFAULT_SEED) -> str | None:
    """The donor with the highest hash of (key, donor) (rendezvous hashing: a new donor elsewhere leaves a key's
    donor as it was, so a teacher brought up to date keeps its old keys' rows); None when there are none."""
    if not donors:
        return None
    a = agreement_text(agreement)
    return max(sorted(donors), key=lambda d: _draw("donor", f"{key}\x1f{d}", seed, a))


def top_action(values, prefer: int | None = None) -> int:
    """The action with the top value: ``prefer`` where it holds it, else the first one."""
    best = max(values)
    if prefer is not None and values[prefer] == best:
        return prefer
    return list(values).index(best)


def critic_row(scores: list[float], source_choice: int, choice: int) -> list[float]:
    """The source's critic row made consistent with ``choice``: its score and the top one swapped."""
    out = list(scores)
    if choice == source_choice:
        return out
    top = top_action(out, source_choice)
    out[choice], out[top] = out[top], out[choice]
    return out


def verdict_row(verdicts: list[bool], source_choice: int, choice: int) -> list[bool]:
    """The source's verdicts with ``choice``'s and the source choice's swapped."""
    out = list(verdicts)
    out[choice], out[source_choice] = out[source_choice], out[choice]
    return out


def parse_name(name: str) -> tuple[str, str, float, int | None, int] | None:
    """(kind, source, A, bias action, seed) of a derived teacher's name (``teacher_name``'s inverse); None for a
    name that is no derived teacher's (rules, http:<model>, shuffled:<source>)."""
    kind, sep, rest = name.partition(":")
    if kind not in KINDS or not sep or "@" not in rest:
        return None
    middle, _, tail = rest.rpartition("@")
    text, _, seed_text = tail.partition("+s")
    try:
        agreement = check_agreement(float(text))
        seed = int(seed_text) if seed_text else DEFAULT_SEED
    except ValueError:
        return None
    if seed < 0:
        return None
    bias = None
    if kind == BIASED:
        middle, _, action = middle.rpartition(":")
        if action not in ACTION_NAMES:
            return None
        bias = ACTION_NAMES.index(action)
    if not middle or teacher_name(kind, middle, agreement, bias, seed) != name:
        return None  # not in the canonical spelling: a second name for one teacher would split its labels
    return kind, middle, agreement, bias, seed
