"""Shared vocabulary: the facts every package reads, defined once.

It lives in ``labels`` (the bottom layer) so that ``trainer`` and ``pipeline`` can import
it without breaking the one-way layering. Nothing here imports anything of ours.

- The five highway-env ``DiscreteMetaAction`` actions, their names and sentences.
- The seed ranges of the protocol, disjoint (checked at import time), so that no curve or
  evaluation runs on episodes that were labelled. Any setting chosen by comparing runs is
  chosen on ``VALIDATION`` seeds, never on ``EVALUATION`` ones.
- The envs, their lanes, the simulators, granularities, policy observations and call tasks.
"""

from __future__ import annotations

from dataclasses import dataclass

ACTION_NAMES = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""highway-env's ``DiscreteMetaAction`` order."""
N_ACTIONS = len(ACTION_NAMES)
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(N_ACTIONS)
ACTION_SENTENCES = (
    "change to the left lane",
    "keep the current lane and speed",
    "change to the right lane",
    "accelerate to drive faster",
    "brake to drive slower",
)
"""The action captioner: one sentence per action, used in prompts and in PRLL similarity."""


PREFER_PREFIX = "prefer:"


def call_task(task: str, preference: str | None = None) -> str:
    """``teacher_calls.task`` of a call: the task, with the preference for a prefer call ("prefer:cautious-1")."""
    return f"{PREFER_PREFIX}{preference}" if task == "prefer" and preference else task


def split_call_task(task: str) -> tuple[str, str | None]:
    """``call_task``'s inverse: ("prefer", "cautious-1") for "prefer:cautious-1", (task, None) otherwise."""
    if task.startswith(PREFER_PREFIX):
        return "prefer", task[len(PREFER_PREFIX):]
    return task, None


@dataclass(frozen=True)
class SeedRange:
    """Episode i of a stage is seeded ``base + i``, for i below ``size``."""

    name: str
    base: int
    size: int = 10_000

    def seed(self, i: int) -> int:
        if not 0 <= i < self.size:
            raise ValueError(f"{self.name} episode {i} is outside its seed range (0..{self.size - 1})")
        return self.base + i

    def seeds(self, n: int) -> list[int]:
        return [self.seed(i) for i in range(n)]


EVALUATION = SeedRange("evaluation", 10_000)
"""Final evaluation of every policy (the numbers that are reported)."""
ROLLOUT = SeedRange("rollout", 20_000)
"""Episodes rolled out to be labelled."""
VALIDATION = SeedRange("validation", 30_000)
"""Where settings (budgets, weights) are chosen by comparing runs."""
CURVE = SeedRange("curve", 40_000)
"""Learning-curve points during training."""
TEST = SeedRange("test", 50_000)
"""Held-out test episodes: a declared protocol's final evaluations (``llmppo experiment --protocol``) and
nothing else: no selection, no curves, no ad-hoc ``evaluate`` (it refuses this range without a protocol)."""
PROTOCOL_SEEDS = range(100, 190)
"""Training seeds a declared protocol may use, and nothing else: disjoint from every selection grid's and
ad-hoc experiment's seeds (below 100), so no protocol result reuses a selection run."""
DATA_BASE = 100_000
"""Protocol training seed s rolls out (and labels) its own data on ``data_range(s)``: episodes
DATA_BASE + (s - 100) * 10000 + i; its labelling rounds use r * ROUND_EPISODES + i of that range."""
ROUND_EPISODES = 1_000
"""Labelling round r (pipeline/stages/rounds.py) rolls out episodes r * ROUND_EPISODES + i of ``ROLLOUT``;
round 0 is the rollout stage's own (episodes 0..), so no two rounds share a seed."""


def round_first_episode(round_no: int) -> int:
    first = round_no * ROUND_EPISODES
    if not 0 <= first < ROLLOUT.size:
        raise ValueError(f"round {round_no} is outside the rollout seed range (rounds 0..{ROLLOUT.size // ROUND_EPISODES - 1})")
    return first


def data_range(seed: int) -> SeedRange:
    """The rollout seeds of protocol training seed ``seed``: its own, disjoint from every other range."""
    if seed not in PROTOCOL_SEEDS:
        raise ValueError(f"training seed {seed} is not a protocol seed ({PROTOCOL_SEEDS.start}..{PROTOCOL_SEEDS.stop - 1}, "
                         "labels/vocab.py PROTOCOL_SEEDS)")
    return SeedRange(f"data-{seed}", DATA_BASE + (seed - PROTOCOL_SEEDS.start) * 10_000)


SEED_RANGES = (EVALUATION, ROLLOUT, VALIDATION, CURVE, TEST, *(data_range(s) for s in PROTOCOL_SEEDS))
EVAL_RANGES = {r.name: r for r in (EVALUATION, VALIDATION, TEST)}
"""Where a final evaluation may run: the reported numbers, the range for choosing settings, or (under a
declared protocol only) the held-out test episodes."""
PROTOCOL_ONLY_RANGES = (TEST.name,)
"""Evaluation ranges only a protocol's run may use (labels/vocab.py TEST)."""


def _check_disjoint() -> None:
    spans = sorted((r.base, r.base + r.size, r.name) for r in SEED_RANGES)
    for (_, end, a), (start, _, b) in zip(spans, spans[1:]):
        if start < end:
            raise AssertionError(f"seed ranges {a} and {b} overlap")


_check_disjoint()


# ---------------------------------------------------------------- the training backbones
PPO, DQN, SAC = "ppo", "dqn", "sac"
BACKBONE_ACTIONS = {PPO: "discrete", DQN: "discrete", SAC: "continuous"}
"""The backbones a policy trains on (``--algo``) and the action space of each: discrete is highway-env's
DiscreteMetaAction (the five meta-actions), continuous its ContinuousAction."""
BACKBONES = tuple(BACKBONE_ACTIONS)
DEFAULT_BACKBONE = PPO
ON_POLICY_BACKBONES = (PPO,)
"""Backbones that collect ``n_steps`` per env before an update, so ``n_steps`` must split over the envs."""


# ---------------------------------------------------------------- the protocol's envs
HIGHWAY, HIGHWAY_FAST = "highway-v0", "highway-fast-v0"
SUPPORTED_ENVS = (HIGHWAY, HIGHWAY_FAST)
LANES = {HIGHWAY: 4, HIGHWAY_FAST: 3}
"""Lanes of each env's road (stock highway-env configs): the captioner needs them to read an observation."""
PAPER_ENV = HIGHWAY
"""The env of the LLM-PPO Driver paper's Table 1."""
DEFAULT_ENV = PAPER_ENV
"""The paper's env, for every stage and for the results; highway-fast-v0 stays available."""
EPISODE_STEPS = 30
"""Policy steps per episode at most: the paper's protocol."""
FAST_SIM, STOCK_SIM, ENVPOOL_SIM = "fast", "stock", "envpool"
EXACT_SIMS = (FAST_SIM, STOCK_SIM)
"""Simulators that give stock highway-env's own trajectories (the fast core bit for bit): the only ones the
episodes a stage records (rollout, rounds) or evaluates (evaluate) run on, whatever the policy trained on."""
TRAINING_ONLY_SIMS = (ENVPOOL_SIM,)
"""Simulators a policy may be trained on but never evaluated on: EnvPool's C++ port of highway-env is close
in distribution, not identical (docs/simulator.md), so a model trained on it has its own identity."""
SIMS = EXACT_SIMS + TRAINING_ONLY_SIMS
DEFAULT_SIM = FAST_SIM


def exact_sim(sim: str) -> str:
    """The simulator evaluation runs on for a stage configured with ``sim``: ``sim`` itself when it is exact,
    else the default exact core (training on EnvPool is evaluated on the fast core)."""
    return sim if sim in EXACT_SIMS else DEFAULT_SIM
GRANULARITIES = ("coarse", "fine")
DEFAULT_GRANULARITY = "coarse"
"""The caption granularity every stage uses unless told otherwise (``--granularity``)."""
KINEMATICS, SCENE = "kinematics", "scene"
POLICY_OBSERVATIONS = (KINEMATICS, SCENE)
"""What a policy sees (``--policy-obs``): highway-env's Kinematics observation, or ``scene``: the same
observation plus the captioner's slots of it (labels/caption/scene.py ``scene_vector``), what the teacher saw."""
DEFAULT_POLICY_OBS = SCENE
"""Chosen on the validation seeds (docs/experiments.md). A model's card names its observation only when it
is not Kinematics, so Kinematics models keep their identities."""
UNRECORDED_POLICY_OBS = KINEMATICS
"""What a model, a run or a rollout that records no policy observation saw (all of them before the setting)."""
KINEMATICS_SHAPE = (5, 5)
"""highway-env's Kinematics observation: the ego and its 4 nearest vehicles, 5 features each."""
KINEMATICS_SIZE = KINEMATICS_SHAPE[0] * KINEMATICS_SHAPE[1]
"""Floats of the flattened Kinematics observation (5 vehicles x 5 features): the head of every policy
observation, so a caption, and a state key, read the same from either."""
