"""The method registry: every guidance method defined once, read by every stage.

highway-env keeps its reward terms in one dict; we keep our methods in one registry. A
method is a combination of guidance *terms*; a term says which label tasks it reads,
which ``RetrainConfig`` fields are its weights (and so part of a model's identity), which
of them the experiment grid may sweep, and how it enters training: as a reward wrapper
(``wrap``) or as a PPO loss extension (``loss``). Retrain builds wrappers and the loss
from here, the experiment reads the sweeps, evaluate and the report read names and order,
and the CLI help lists the names. Adding a method touches this file (plus its wrapper or
loss, if new).

Every method trains on a backbone of ``ALGOS`` (``--algo``): PPO by default, DQN (discrete
meta-actions) and SAC (highway-env's ContinuousAction). A term names the backbones it
makes sense on; a model trained on another backbone than PPO is named ``<method>-<algo>``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from labels.teachers.base import PRLL_TASKS, TASKS
from labels.vocab import BACKBONE_ACTIONS, BACKBONES, DEFAULT_BACKBONE, PPO
from pipeline.infra.common import BadInput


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
    algos: tuple[str, ...] = BACKBONES
    """Backbones it is defined on (see ``ALGOS``)."""
    gated: bool = False
    """PRLL's terms: asked (``llmppo label``) and applied (retrain) only at states inside the critical-step
    gate. The others need their labels at every state."""


def env_budget(cfg) -> int:
    """Steps each env of a training takes: a wrapper counts its own env's steps, so a schedule over the
    training's ``timesteps`` spans ``timesteps / n_envs`` of them."""
    return -(-cfg.timesteps // cfg.n_envs_used)


# The wrappers are imported where a method is built: they import gymnasium (0.1 s), and the CLI reads this
# registry for its --help.
def _imitation(cfg, table):
    from trainer.guidance.wrappers import ImitationBonus

    return lambda env: ImitationBonus(env, table, env_budget(cfg), cfg.beta, cfg.alpha, cfg.beta_schedule,
                                      cfg.beta_final)


def _shaping(cfg, table):
    from trainer.guidance.wrappers import CriticShaping

    return lambda env: CriticShaping(env, table, env_budget(cfg), cfg.shaping_gamma)


def _ellm(cfg, table):
    from trainer.guidance.wrappers import SimilarityReward

    return lambda env: SimilarityReward(env, table, env_budget(cfg), cfg.ellm_weight, cfg.ellm_threshold)


def _preference(cfg, table):
    from trainer.guidance.wrappers import PreferenceReward

    return lambda env: PreferenceReward(env, table, env_budget(cfg), cfg.sigma)


# LLM-PPO Driver's terms are defined on the five meta-actions (an expert action, a score per
# action); PRLL's and ELLM's reach SAC's continuous actions through the action captioner
# (labels/caption/action.py), as PRLL ran its own method on SAC.
DISCRETE = tuple(b for b, actions in BACKBONE_ACTIONS.items() if actions == "discrete")
TERMS = {
    t.name: t
    for t in (
        Term("imitation", ("expert",), ("beta", "alpha", "beta_schedule", "beta_final"),
             {"alpha": "alpha", "beta": "beta", "beta_final": "beta_final"}, wrap=_imitation, algos=DISCRETE),
        Term("shaping", ("critic",), ("shaping_gamma",), {"gamma": "shaping_gamma"}, wrap=_shaping, algos=DISCRETE),
        Term("prll_reg", ("suggest",), ("prll_alpha",), {"prll_alpha": "prll_alpha"}, loss=True, gated=True),
        Term("preference", ("prefer",), ("sigma", "preference"), {"sigma": "sigma"}, wrap=_preference, gated=True),
        Term("ellm", ("suggest",), ("ellm_weight", "ellm_threshold"),
             {"ellm_weight": "ellm_weight", "ellm_threshold": "ellm_threshold"}, wrap=_ellm),
        Term("clone", ("expert",), (), algos=(PPO,)),
        Term("kickstart", ("expert",), ("kick_lambda", "kick_final", "kick_warmup"),
             {"kick_lambda": "kick_lambda", "kick_final": "kick_final", "kick_warmup": "kick_warmup"}, algos=(PPO,)),
    )
}


@dataclass(frozen=True)
class Algo:
    """A training backbone (``--algo``)."""

    name: str
    display: str
    actions: str
    """discrete (DiscreteMetaAction, the five meta-actions) | continuous (ContinuousAction)."""


ALGOS: dict[str, Algo] = {
    a.name: a
    for a in (
        Algo(name, name.upper(), actions) for name, actions in BACKBONE_ACTIONS.items()
    )
}
DEFAULT_ALGO = DEFAULT_BACKBONE


@dataclass(frozen=True)
class Method:
    name: str
    display: str
    """Its row name in tables and figures."""
    terms: tuple[str, ...]
    """Guidance terms, applied in this order (wrappers innermost first)."""
    paper: str
    """Where it comes from."""
    learner: str = "rl"
    """How the model is trained: rl (the backbone on the env, with the terms), bc (behaviour cloning of
    the expert labels on the stored trajectory steps: no env step, trainer/algos/bc.py) or kickstart (bc
    first, then PPO with a value warm-up and a decaying cross-entropy to the teacher, trainer/algos/kickstart.py);
    ``rounds`` says which steps the cloning reads."""
    rounds: bool = False
    """Trained on the aggregate of its own labelling rounds (bc as the rounds' learner), which the experiment
    stage runs before the cell (dagger; dagger+ppo kickstarts PPO from that DAgger policy)."""

    @property
    def parts(self) -> list[Term]:
        return [TERMS[t] for t in self.terms]

    @property
    def tasks(self) -> list[str]:
        """The label tasks its terms read, each once (bc+ppo's two terms both read expert)."""
        return list(dict.fromkeys(task for t in self.parts for task in t.tasks))

    @property
    def settings(self) -> list[str]:
        return [s for t in self.parts for s in t.settings]

    @property
    def label_needs(self) -> dict[str, bool]:
        """Label task -> whether it is needed only inside the gate (True) or at every state (False)."""
        needs: dict[str, bool] = {}
        for t in self.parts:
            for task in t.tasks:
                needs[task] = needs.get(task, True) and t.gated
        return needs

    @property
    def uses_labels(self) -> bool:
        return bool(self.terms)

    @property
    def uses_prll_loss(self) -> bool:
        return any(t.loss for t in self.parts)

    @property
    def clones(self) -> bool:
        """Trained by behaviour cloning alone (no env step in training)."""
        return self.learner == "bc"

    def check_algo(self, algo: str) -> None:
        """BadInput unless every term of the method is defined on this backbone."""

        if algo not in ALGOS:
            raise BadInput(f"unknown algo {algo!r}; use one of {', '.join(ALGOS)}")
        wrong = [t.name for t in self.parts if algo not in t.algos]
        if wrong:
            fits = sorted(set.intersection(*(set(t.algos) for t in self.parts)))
            where = ("the five meta-actions only" if all(set(TERMS[t].algos) == set(DISCRETE) for t in wrong)
                     else " and ".join(sorted(set.intersection(*(set(TERMS[t].algos) for t in wrong)))) + " only")
            raise BadInput(f"method {self.name!r} cannot train on {algo}: its {', '.join(wrong)} term is defined on "
                           f"{where}; use --algo {' or '.join(fits)}"
                           + (", or a PRLL/ELLM method" if where.startswith("the five") else ""))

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


BASELINE = "baseline"
"""The plain-PPO method: every grid's and protocol's reference cell."""

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method(BASELINE, "PPO baseline", (), "PPO on the env reward"),
        Method("rs", "PPO + reward shaping (rs)", ("shaping",), "LLM-PPO Driver eq. 2"),
        Method("il", "PPO + imitation (il)", ("imitation",), "LLM-PPO Driver eq. 1"),
        Method("il+rs", "PPO + imitation + shaping", ("imitation", "shaping"), "LLM-PPO Driver eq. 1 + 2"),
        Method("prll-pr", "PRLL policy regulariser", ("prll_reg",), "PRLL eq. 5-7"),
        Method("prll-rs", "PRLL preference reward", ("preference",), "PRLL eq. 8-10"),
        Method("prll", "PRLL (regulariser + reward)", ("prll_reg", "preference"), "PRLL eq. 5-10"),
        Method("ellm", "ELLM similarity reward", ("ellm",), "ELLM (Du et al. 2023), PRLL's baseline"),
        Method("bc", "behaviour cloning (bc)", ("clone",), "cross-entropy on the cached expert labels", learner="bc"),
        Method("dagger", "DAgger (bc on its own rounds)", ("clone",),
               "bc on the rollout's and its own rounds' states, each round labelled (Ross et al. 2011)", learner="bc",
               rounds=True),
        Method("bc+ppo", "kickstarted PPO (bc+ppo)", ("clone", "kickstart"),
               "bc, then PPO with a decaying cross-entropy to the teacher (Schmitt et al. 2018)", learner="kickstart"),
        Method("dagger+ppo", "DAgger then PPO (dagger+ppo)", ("clone", "kickstart"),
               "bc+ppo started from DAgger: the clone of its own rounds' aggregate, then kickstarted PPO on those "
               "labels", learner="kickstart", rounds=True),
    )
}
METHOD_NAMES = tuple(METHODS)
"""Registry order: the order of every table and figure."""
ALL_SETTINGS = tuple(dict.fromkeys(s for t in TERMS.values() for s in t.settings))


def label_plan(names: list[str]) -> tuple[list[str], list[str]]:
    """What ``llmppo label --for NAMES`` asks: (the union of the methods' tasks in task order, the tasks of
    those that are needed at every state). A task some method needs everywhere is asked everywhere, once;
    a gated method still applies its gate when it trains."""

    needs: dict[str, bool] = {}
    for name in names:
        for task, gated in get(name).label_needs.items():
            needs[task] = needs.get(task, True) and gated
    tasks = [t for t in TASKS if t in needs]
    return tasks, [t for t in tasks if t in PRLL_TASKS and not needs[t]]


def get(name: str) -> Method:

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


def algo_identity(algo: str) -> dict:
    """The backbone's entry in a recorded identity (a model card, a round): none on PPO.

    Identities recorded before backbones existed name no algo; leaving PPO's out keeps them
    (and every PPO model and round) valid, while a DQN or SAC run can never be mistaken for one.
    """
    return {} if algo == DEFAULT_ALGO else {"algo": algo}


def model_name(method: str, algo: str = DEFAULT_ALGO) -> str:
    """A model's default name: the method on PPO, ``<method>-<algo>`` on another backbone."""
    return method if algo == DEFAULT_ALGO else f"{method}-{algo}"


def method_of(name: str) -> Method:
    """The method of a method name or of a ``<method>-<algo>`` model name (BadInput if neither)."""
    parts = split_name(name)
    return get(parts[0] if parts else name)


def split_name(policy: str) -> tuple[str, str] | None:
    """``model_name``'s inverse: (method, algo), or None for a name it does not make."""
    if policy in METHODS:
        return policy, DEFAULT_ALGO
    method, _, algo = policy.rpartition("-")
    if method in METHODS and algo in ALGOS and algo != DEFAULT_ALGO:
        return method, algo
    return None


def display(policy: str) -> str:
    """A policy's row name: a method's display name (with its backbone), else the policy name itself."""
    parts = split_name(policy)
    if parts is None:
        return policy
    method, algo = parts
    if algo == DEFAULT_ALGO:
        return METHODS[method].display
    return f"{ALGOS[algo].display} baseline" if method == BASELINE else f"{METHODS[method].display} ({ALGOS[algo].display})"


def rank(policy: str) -> tuple:
    """Sort key: backbones in registry order, methods in registry order, then anything else by name."""
    parts = split_name(policy)
    if parts is None:
        return (len(ALGOS), len(METHODS), policy)
    return (list(ALGOS).index(parts[1]), METHOD_NAMES.index(parts[0]), policy)
