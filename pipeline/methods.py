"""The method registry: every guidance method defined once, read by every stage.

highway-env keeps its reward terms in one dict; we keep our methods in one registry. A
method is a combination of guidance *terms*; a term says which label tasks it reads,
which ``RetrainConfig`` fields are its weights (and so part of a model's identity), which
of them the experiment grid may sweep, and how it enters training: as a reward wrapper
(``wrap``) or as a PPO loss extension (``loss``). Retrain builds wrappers and the loss
from here, the experiment reads the sweeps, evaluate and the report read names and order,
and the CLI help lists the names. Adding a method touches this file (plus its wrapper or
loss, if new).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable


@dataclass(frozen=True)
class Term:
    """One guidance term of the papers."""

    name: str
    """Its key in ``info["guidance"]`` and in the logger (``guidance/<name>``)."""
    tasks: tuple[str, ...]
    """Label tasks it reads from the store."""
    settings: tuple[str, ...]
    """RetrainConfig fields it uses: part of the model's identity only when the term is used."""
    sweeps: dict[str, str] = field(default_factory=dict)
    """Sweep name (``--sweep name=...``) -> RetrainConfig field."""
    wrap: Callable | None = None
    """``wrap(cfg, table)`` -> a function env -> wrapped env (reward-side terms)."""
    loss: bool = False
    """True when the term lives in the loss (PRLLPPO's regulariser), not in the reward."""


def _imitation(cfg, table):
    from trainer.guidance import ImitationBonus

    return lambda env: ImitationBonus(env, table, cfg.timesteps, cfg.beta, cfg.alpha, cfg.beta_schedule,
                                      cfg.beta_final)


def _shaping(cfg, table):
    from trainer.guidance import CriticShaping

    return lambda env: CriticShaping(env, table, cfg.timesteps, cfg.shaping_gamma)


def _preference(cfg, table):
    from trainer.guidance import PreferenceReward

    return lambda env: PreferenceReward(env, table, cfg.timesteps, cfg.sigma)


TERMS = {
    t.name: t
    for t in (
        Term("imitation", ("expert",), ("beta", "alpha", "beta_schedule", "beta_final"),
             {"alpha": "alpha", "beta": "beta", "beta_final": "beta_final"}, wrap=_imitation),
        Term("shaping", ("critic",), ("shaping_gamma",), {"gamma": "shaping_gamma"}, wrap=_shaping),
        Term("prll_reg", ("suggest",), ("prll_alpha",), {"prll_alpha": "prll_alpha"}, loss=True),
        Term("preference", ("prefer",), ("sigma", "preference"), {"sigma": "sigma"}, wrap=_preference),
    )
}


@dataclass(frozen=True)
class Method:
    name: str
    display: str
    """Its row name in tables and figures."""
    terms: tuple[str, ...]
    """Guidance terms, applied in this order (wrappers innermost first)."""
    paper: str
    """Where it comes from."""

    @property
    def parts(self) -> list[Term]:
        return [TERMS[t] for t in self.terms]

    @property
    def tasks(self) -> list[str]:
        return [task for t in self.parts for task in t.tasks]

    @property
    def settings(self) -> list[str]:
        return [s for t in self.parts for s in t.settings]

    @property
    def uses_labels(self) -> bool:
        return bool(self.terms)

    @property
    def uses_prll_loss(self) -> bool:
        return any(t.loss for t in self.parts)

    def wrapper(self, cfg, table):
        """env -> env with this method's reward terms, or None when it has none."""
        wraps = [t.wrap(cfg, table) for t in self.parts if t.wrap is not None]
        if not wraps:
            return None

        def wrap(env):
            for w in wraps:
                env = w(env)
            return env

        return wrap


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("baseline", "PPO baseline", (), "PPO on the env reward"),
        Method("rs", "PPO + reward shaping (rs)", ("shaping",), "LLM-PPO Driver eq. 2"),
        Method("il", "PPO + imitation (il)", ("imitation",), "LLM-PPO Driver eq. 1"),
        Method("il+rs", "PPO + imitation + shaping", ("imitation", "shaping"), "LLM-PPO Driver eq. 1 + 2"),
        Method("prll-pr", "PRLL policy regulariser", ("prll_reg",), "PRLL eq. 5-7"),
        Method("prll-rs", "PRLL preference reward", ("preference",), "PRLL eq. 8-10"),
        Method("prll", "PRLL (regulariser + reward)", ("prll_reg", "preference"), "PRLL eq. 5-10"),
    )
}
METHOD_NAMES = tuple(METHODS)
"""Registry order: the order of every table and figure."""
ALL_SETTINGS = tuple(dict.fromkeys(s for t in TERMS.values() for s in t.settings))


def get(name: str) -> Method:
    from pipeline.common import BadInput

    if name not in METHODS:
        raise BadInput(f"unknown method {name!r}; use one of {', '.join(METHODS)}")
    return METHODS[name]


def sweepable() -> dict[str, tuple[str, set[str]]]:
    """Sweep name -> (RetrainConfig field, names of the methods that use it)."""
    out: dict[str, tuple[str, set[str]]] = {}
    for m in METHODS.values():
        for t in m.parts:
            for sweep, field_name in t.sweeps.items():
                out.setdefault(sweep, (field_name, set()))[1].add(m.name)
    return out


def display(policy: str) -> str:
    """A policy's row name: a method's display name, else the policy name itself."""
    return METHODS[policy].display if policy in METHODS else policy


def rank(policy: str) -> tuple:
    """Sort key: registry order, then anything else by name."""
    return (METHOD_NAMES.index(policy) if policy in METHODS else len(METHODS), policy)
