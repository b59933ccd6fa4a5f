"""``llmppo``: a thin typer CLI over the stage functions (each stage is ``pipeline.<stage>.run``).

Every option can also be set from an ``LLMPPO_*`` environment variable. Exit codes: 0 ok,
1 the run failed, 2 bad usage or bad input (a one-line message, no traceback unless --debug),
130 Ctrl-C. What costs time to import is imported inside the command that needs it (the stages
that import torch: 2.5 s; the http teacher's httpx and asyncio: 0.2 s), so ``llmppo --help``
stays well under a second.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import traceback
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import click
import typer

from labels.store.errors import BadQueryError, BadSettingError, BadStoreError, ReadOnlyQueryError, StoreBusyError, StoreError
from labels.table import MISS_POLICIES
from labels.teachers.degraded import KINDS as DERIVED_TEACHERS
from labels.teachers.prompts import DEFAULT_PROMPT_SET
from labels.vocab import (
    ACTION_NAMES,
    CURVE,
    DEFAULT_ENV,
    DEFAULT_GRANULARITY,
    DEFAULT_POLICY_OBS,
    DEFAULT_SIM,
    EPISODE_STEPS,
    EVALUATION,
    POLICY_OBSERVATIONS,
    PPO,
    SUPPORTED_ENVS,
    VALIDATION,
)
from pipeline import defaults
from pipeline.infra import llm_server
from pipeline.infra.common import Artifacts, BadInput
from pipeline.infra.llm_server import DEFAULT_PORT as LLM_PORT
from pipeline.infra.llm_server import DEFAULT_PROMPTS as LLM_PROMPTS
from pipeline.infra.llm_server import LlmServerConfig, LlmServerError
from pipeline.methods import ALGOS, DEFAULT_ALGO, METHOD_NAMES
from trainer.algos.hyperparams import EXTRACTORS
from pipeline.stages import degrade, shuffle

try:  # Typer 0.29 vendors click as typer._click; earlier ones use the installed click
    from typer import _click as vendored_click
except ImportError:
    vendored_click = None

ALGO_NAMES = tuple(ALGOS)

app = typer.Typer(
    help="LLM-guided PPO for highway-env: rollout -> label -> retrain -> evaluate, with a DuckDB label cache.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
STATE = {"debug": False}

Home = Annotated[Path, typer.Option("--home", envvar="LLMPPO_HOME", help="Artifacts folder.")]
EnvId = Annotated[str, typer.Option("--env", envvar="LLMPPO_ENV", help=f"{' or '.join(SUPPORTED_ENVS)} (default {DEFAULT_ENV}, the paper's).")]
Seed = Annotated[int, typer.Option("--seed", envvar="LLMPPO_SEED", help="Training seed.")]
Timesteps = Annotated[int, typer.Option("--timesteps", envvar="LLMPPO_TIMESTEPS", help="PPO training budget in env steps.")]
Granularity = Annotated[str, typer.Option("--granularity", envvar="LLMPPO_GRANULARITY", help="Captioner granularity: coarse or fine.")]
Sim = Annotated[str, typer.Option("--sim", envvar="LLMPPO_SIM", help="Simulator: fast (exact fast core, same trajectories) or stock (highway-env's own code); envpool (EnvPool's C++ port: close, not identical; needs envpool==1.2.5) trains only (retrain, experiment, and the trainings of rollout and rounds): every evaluation and recorded episode runs on the fast core.")]
RolloutSim = Annotated[str, typer.Option("--sim", envvar="LLMPPO_SIM", help="Simulator: fast (exact fast core, same trajectories) or stock (highway-env's own code); envpool (EnvPool's C++ port: close, not identical; needs envpool==1.2.5) trains the baseline PPO on EnvPool (its own identity) and still records every episode on the exact fast core.")]
RoundsSim = Annotated[str, typer.Option("--sim", envvar="LLMPPO_SIM", help="Simulator: fast (exact fast core, same trajectories) or stock (highway-env's own code); envpool (EnvPool's C++ port: close, not identical; needs envpool==1.2.5) retrains each round on EnvPool (part of the round's identity) and still records its rollout on the exact fast core.")]
EvalSeeds = Annotated[str, typer.Option("--eval-seeds", envvar="LLMPPO_EVAL_SEEDS", help=f"Seed range of the final evaluation: evaluation ({EVALUATION.base}+i, the numbers to report) or validation ({VALIDATION.base}+i, where settings are chosen: never tune on the evaluation seeds).")]
OnMiss = Annotated[str, typer.Option("--on-miss", envvar="LLMPPO_ON_MISS", help="A state without a label gets: none (no guidance term, a miss) or nearest (the closest labelled state's label by the caption's features, counted apart as a nearest hit).")]
Backend = Annotated[str, typer.Option("--backend", envvar="LLMPPO_BACKEND", help="Where the work runs: local (processes on this machine) or ray (Ray tasks; needs the ray extra).")]
RayAddress = Annotated[Optional[str], typer.Option("--ray-address", envvar="LLMPPO_RAY_ADDRESS", help="Ray cluster to join: auto (this node's, as under `ray job submit`), host:6379 or ray://host:10001; unset: --backend ray starts a local Ray with --jobs CPUs.")]
NEnvs = Annotated[Optional[int], typer.Option("--n-envs", envvar="LLMPPO_N_ENVS", show_default=False, help=f"Envs trained on at once; on the fast simulator they step as one batch (the same trajectory per env). PPO's rollout per env is n_steps / n-envs, so each update sees as many steps; DQN and SAC take n-envs times the gradient steps per vector step. Default: each backbone's own ({', '.join(f'{a} {n}' for a, n in defaults.N_ENVS.items())}), chosen on the validation seeds. Recorded in the model's identity when not 1.")]
PolicyObs = Annotated[str, typer.Option("--policy-obs", envvar="LLMPPO_POLICY_OBS", help=f"What the policy sees: {' or '.join(POLICY_OBSERVATIONS)} (highway-env's Kinematics observation plus the caption's slots at --granularity: what the teacher saw). Recorded in the model's card; evaluate reads it from there.")]
MaxSteps = Annotated[int, typer.Option("--max-steps", envvar="LLMPPO_MAX_STEPS", help="Policy steps per episode at most (paper: 30).")]


@app.callback()
def main(debug: Annotated[bool, typer.Option("--debug", envvar="LLMPPO_DEBUG", help="Show tracebacks on errors.")] = False) -> None:
    STATE["debug"] = debug


def err(msg: str) -> None:
    print(msg, file=sys.stderr)


@app.command()
def rollout(
    home: Home = Path(defaults.HOME),
    env: EnvId = DEFAULT_ENV,
    timesteps: Timesteps = defaults.ROLLOUT_TIMESTEPS,
    episodes: Annotated[int, typer.Option(envvar="LLMPPO_EPISODES", help="Episodes to roll out and write to Parquet.")] = defaults.ROLLOUT_EPISODES,
    seed: Seed = 0,
    max_steps: MaxSteps = EPISODE_STEPS,
    deterministic: Annotated[bool, typer.Option(help="Greedy actions instead of sampled ones.")] = False,
    granularity: Granularity = DEFAULT_GRANULARITY,
    sim: RolloutSim = DEFAULT_SIM,
    policy_obs: PolicyObs = DEFAULT_POLICY_OBS,
    n_envs: NEnvs = None,
) -> None:
    """Train (or reuse) the baseline PPO, roll it out, write trajectories/run=<id>/part-<n>.parquet."""
    from pipeline.stages.rollout import RolloutConfig, run  # here: it imports torch (--help stays fast)

    run(RolloutConfig(home=str(home), env_id=env, timesteps=timesteps, episodes=episodes, seed=seed,
                      max_steps=max_steps, deterministic=deterministic, granularity=granularity, sim=sim,
                      policy_obs=policy_obs, n_envs=defaults.n_envs_of(PPO, n_envs)), log=err)


@app.command()
def label(
    home: Home = Path(defaults.HOME),
    teacher: Annotated[str, typer.Option(envvar="LLMPPO_TEACHER", help="rules (embedded, not an LLM), http (an OpenAI-compatible server), shuffled (a control: --from's labels permuted across states, no call), or a teacher of declared quality made from --from's labels, no call: noisy (keeps its choice with probability --agreement, else another action) or biased (else --bias).")] = "rules",
    source: Annotated[Optional[str], typer.Option("--from", help="shuffled, noisy, biased: the stored teacher whose labels make teacher shuffled:<name>, noisy:<name>@<A> or biased:<name>:<ACTION>@<A>.")] = None,
    agreement: Annotated[Optional[float], typer.Option("--agreement", help="noisy, biased: the probability A in [0, 1] that a state keeps --from's choice (drawn from a hash of the state key, --seed and A: two runs give the same labels).")] = None,
    bias: Annotated[Optional[str], typer.Option("--bias", help=f"biased: the action a dropped label becomes ({', '.join(ACTION_NAMES)}).")] = None,
    seed: Annotated[int, typer.Option("--seed", help="noisy, biased: the draws' seed; another seed than 0 is part of the teacher's name (+s<seed>).")] = 0,
    tasks: Annotated[str, typer.Option(envvar="LLMPPO_TASKS", help="Comma-separated tasks: expert,critic,suggest,prefer (the last two are PRLL's).")] = ",".join(defaults.LABEL_TASKS),
    for_methods: Annotated[Optional[str], typer.Option("--for", envvar="LLMPPO_LABEL_FOR", help="Ask what these methods need, e.g. il,rs,ellm,prll (replaces --tasks): each task once per state, ELLM's suggestions at every state, PRLL's only inside --gate.")] = None,
    k: Annotated[int, typer.Option("--k", envvar="LLMPPO_K", help="PRLL: suggestions per state.")] = 3,
    preference: Annotated[list[str], typer.Option("--preference", envvar="LLMPPO_PREFERENCE", help="PRLL: preference(s) to ask about (cautious, urgent); repeat for several.")] = [defaults.PREFERENCE],
    gate: Annotated[str, typer.Option(envvar="LLMPPO_GATE", help="PRLL: which states get suggest/prefer: critical | danger-ahead | all.")] = "critical",
    base_url: Annotated[str, typer.Option(envvar="LLMPPO_BASE_URL", help="http teacher: server root with /v1, e.g. http://localhost:8000/v1.")] = "http://127.0.0.1:8000/v1",
    model: Annotated[str, typer.Option(envvar="LLMPPO_MODEL", help="http teacher: the model name the server serves.")] = "default",
    concurrency: Annotated[int, typer.Option(envvar="LLMPPO_CONCURRENCY", help="http teacher: requests in flight at once.")] = 8,
    deadline: Annotated[float, typer.Option(envvar="LLMPPO_DEADLINE", help="http teacher: seconds one attempt may take in all.")] = 60.0,
    max_attempts: Annotated[int, typer.Option(envvar="LLMPPO_MAX_ATTEMPTS", help="http teacher: attempts per request (retries on 408/409/429/5xx, timeouts, resets).")] = 4,
    structured: Annotated[str, typer.Option(envvar="LLMPPO_STRUCTURED", help="http teacher: how to send the answer schema: auto (the first the server accepts) | json_schema (vLLM, Ollama, OpenAI, llama-server) | json_object (llama-cpp-python's server) | off.")] = "auto",
    breaker: Annotated[int, typer.Option(envvar="LLMPPO_BREAKER", help="http teacher: stop after this many calls in a row fail the same way (unreachable, timeout, one HTTP status; not bad answers); 0: never.")] = 10,
    joint: Annotated[bool, typer.Option(envvar="LLMPPO_JOINT", help="http teacher: ask every task in one call per state.")] = False,
    prompts: Annotated[str, typer.Option(envvar="LLMPPO_PROMPTS", help="http teacher: prompt set: chat (instruction-tuned models) | base (a short zero-shot document for a small base model) | base-fewshot-rules (base after five examples answered by the rules teacher: partly the rules). Each has its own prompt versions.")] = DEFAULT_PROMPT_SET,
    batch_size: Annotated[int, typer.Option(envvar="LLMPPO_BATCH_SIZE", help="Answers per committed transaction.")] = 64,
    commit_seconds: Annotated[float, typer.Option(envvar="LLMPPO_COMMIT_SECONDS", help="http teacher: commit what has arrived at least this often.")] = 1.0,
    retry_failed: Annotated[bool, typer.Option(help="Ask again for states whose earlier call failed.")] = False,
    dry_run: Annotated[bool, typer.Option(help="Print the calls and prompt tokens a run would make; send nothing.")] = False,
    export_batch: Annotated[Optional[Path], typer.Option(help="Write pending requests as OpenAI Batch JSONL instead of calling.")] = None,
    import_batch: Annotated[Optional[Path], typer.Option(help="Store the results of an OpenAI Batch / vllm run-batch output file.")] = None,
) -> None:
    """Ask the teacher once per state key that has no label yet; a second run asks nothing.

    Exits 0 only when every requested label exists; 1 when some are missing (counted by
    the reason of their last failed call), or when the server cannot do the job (unreachable,
    key refused, unknown model, a run of failures): one line with the cause and what to do.
    The API key of the http teacher comes from LLMPPO_API_KEY (or OPENAI_API_KEY) only.
    Ctrl-C keeps every answer received, says so in one line and exits 130; the same command
    then asks only the rest. A second run on the same home stops at once with "store is busy"
    (LLMPPO_STORE_WAIT=<seconds> makes it wait for the first).
    """
    if teacher in DERIVED_TEACHERS:
        degrade.run(str(home), teacher, source or "", agreement, bias, seed, log=err)
        return
    if agreement is not None or bias is not None or seed != 0:
        raise BadInput(f"--agreement, --bias and --seed go with --teacher {' or '.join(DERIVED_TEACHERS)}")
    if teacher == "shuffled" or source is not None:
        if teacher != "shuffled":
            raise BadInput("--from goes with --teacher shuffled, noisy or biased")
        shuffle.run(str(home), source or "", log=err)
        return
    from labels.teachers.http import HttpTeacherConfig  # here: it imports httpx and asyncio (0.2 s; --help stays fast)

    http = HttpTeacherConfig(base_url=base_url, model=model, concurrency=concurrency, deadline_s=deadline,
                             max_attempts=max_attempts, structured=structured, joint=joint, breaker=breaker,
                             prompts=prompts)
    _run_label(dict(home=str(home), teacher=teacher, tasks=[t.strip() for t in tasks.split(",") if t.strip()],
                    for_methods=[m.strip() for m in (for_methods or "").split(",") if m.strip()],
                    k=k, preferences=[p for item in preference for p in item.replace(",", " ").split()],
                    gate=gate, batch_size=batch_size, commit_seconds=commit_seconds,
                    retry_failed=retry_failed, dry_run=dry_run,
                    export_batch=str(export_batch) if export_batch else None,
                    import_batch=str(import_batch) if import_batch else None, http=http))


def _run_label(settings: dict) -> None:
    """The label stage with these LabelConfig settings, and its exit codes: 1 when a label is missing or
    the server cannot do the job, 130 on Ctrl-C (after the stage's own line)."""
    # here, as in `label`: the stage and the http teacher import httpx and asyncio (0.2 s; --help stays fast)
    from labels.teachers.http import TeacherUnavailable
    from pipeline.stages import label as label_stage

    try:
        summary = label_stage.run(label_stage.LabelConfig(**settings), log=err)
    except TeacherUnavailable as exc:
        if STATE["debug"]:
            raise
        err(f"error: {exc}")
        sys.exit(1)
    except label_stage.LabelInterrupted:
        sys.exit(130)  # the stage has said what it stored and how to go on
    if summary.get("complete") is False:
        sys.exit(1)  # the missing labels, by reason, are printed above


@app.command()
def retrain(
    method: Annotated[list[str], typer.Option("--method", "-m", envvar="LLMPPO_METHOD",
                                              help=f"{' | '.join(METHOD_NAMES)} (pipeline/methods.py); repeat for several.")] = ["il"],
    home: Home = Path(defaults.HOME),
    env: EnvId = DEFAULT_ENV,
    timesteps: Timesteps = defaults.TIMESTEPS,
    seed: Seed = 0,
    max_steps: MaxSteps = EPISODE_STEPS,
    teacher: Annotated[str, typer.Option("--teacher", help="Whose labels to use: rules, or http:<model>.")] = "rules",
    prompt_version: Annotated[Optional[str], typer.Option(help="Label prompt version (default: the only one stored).")] = None,
    beta: Annotated[float, typer.Option(help="Imitation weight beta (eq. 1).")] = defaults.BETA,
    alpha: Annotated[float, typer.Option(help="Imitation penalty ratio alpha (eq. 1).")] = defaults.ALPHA,
    beta_schedule: Annotated[str, typer.Option(help="constant | linear | exponential decay of beta.")] = defaults.BETA_SCHEDULE,
    beta_final: Annotated[float, typer.Option(help="beta at the end of training, as a fraction of beta.")] = defaults.BETA_FINAL,
    shaping_gamma: Annotated[float, typer.Option(help="Reward-shaping weight gamma (eq. 2).")] = defaults.SHAPING_GAMMA,
    prll_alpha: Annotated[float, typer.Option(help="PRLL regulariser weight alpha.")] = defaults.PRLL_ALPHA,
    sigma: Annotated[float, typer.Option(help="PRLL preference reward weight sigma in [0, 1].")] = defaults.SIGMA,
    preference: Annotated[str, typer.Option(help="PRLL preference rewarded by prll-rs (cautious, urgent).")] = defaults.PREFERENCE,
    ellm_weight: Annotated[float, typer.Option(help="ELLM similarity reward weight: r + w * cos.")] = defaults.ELLM_WEIGHT,
    ellm_threshold: Annotated[float, typer.Option(help="ELLM: a suggestion pays (once per episode) only above this cosine.")] = defaults.ELLM_THRESHOLD,
    kick_lambda: Annotated[float, typer.Option(help="bc+ppo: cross-entropy weight to the teacher's action, decaying linearly to --kick-final.")] = defaults.KICK_LAMBDA,
    kick_final: Annotated[float, typer.Option(help="bc+ppo: the cross-entropy weight at the end of training, as a fraction of --kick-lambda.")] = defaults.KICK_FINAL,
    kick_warmup: Annotated[float, typer.Option(help="bc+ppo: share of --timesteps spent on value-only updates first.")] = defaults.KICK_WARMUP,
    algo: Annotated[str, typer.Option("--algo", envvar="LLMPPO_ALGO",
                                      help=f"Backbone: {' | '.join(ALGO_NAMES)} (sac drives with ContinuousAction); "
                                           "models are named <method>-<algo> off PPO.")] = DEFAULT_ALGO,
    granularity: Granularity = DEFAULT_GRANULARITY,
    name: Annotated[Optional[str], typer.Option(help="Model name under models/ (one method only).")] = None,
    jobs: Annotated[int, typer.Option(envvar="LLMPPO_JOBS", help="Methods trained side by side (processes).")] = 1,
    force: Annotated[bool, typer.Option(help="Train even if an up-to-date model exists.")] = False,
    sim: Sim = DEFAULT_SIM,
    on_miss: OnMiss = MISS_POLICIES[0],
    policy_obs: PolicyObs = DEFAULT_POLICY_OBS,
    n_envs: NEnvs = None,
    extractor: Annotated[str, typer.Option("--extractor", help=f"PPO's features extractor under its heads: {' | '.join(EXTRACTORS)} (ego attention over the vehicles, highway-env's transformer example). Recorded in the model's identity when not mlp.")] = EXTRACTORS[0],
) -> None:
    """Train PPO (or DQN, SAC: --algo) with guidance looked up in the label store; the teacher is never called."""
    from pipeline.stages.retrain import RetrainConfig, run  # here: it imports torch (--help stays fast)

    methods = [m for item in method for m in item.replace(",", " ").split()]
    if name and len(methods) > 1:
        raise BadInput("--name works with one --method only")
    cfg = RetrainConfig(home=str(home), method=methods[0] if methods else "", env_id=env, timesteps=timesteps,
                        seed=seed, max_steps=max_steps, teacher=teacher, prompt_version=prompt_version, beta=beta, alpha=alpha,
                        beta_schedule=beta_schedule, beta_final=beta_final, shaping_gamma=shaping_gamma, prll_alpha=prll_alpha, sigma=sigma, preference=preference,
                        ellm_weight=ellm_weight, ellm_threshold=ellm_threshold, algo=algo, granularity=granularity, name=name, force=force, sim=sim,
                        on_miss=on_miss, policy_obs=policy_obs, kick_lambda=kick_lambda, kick_final=kick_final,
                        kick_warmup=kick_warmup, n_envs=n_envs)
    cfg.ppo = replace(cfg.ppo, extractor=extractor)
    run(cfg, methods=methods, jobs=jobs, log=err)


@app.command()
def rounds(
    rounds: Annotated[int, typer.Option("--rounds", envvar="LLMPPO_ROUNDS", help="Rounds after round 0 (the rollout's states).")] = defaults.ROUNDS,
    method: Annotated[str, typer.Option("--method", "-m", envvar="LLMPPO_METHOD", help="The guided method retrained and rolled out each round; its label tasks are asked.")] = "il",
    home: Home = Path(defaults.HOME),
    env: EnvId = DEFAULT_ENV,
    timesteps: Timesteps = defaults.TIMESTEPS,
    seed: Seed = 0,
    max_steps: MaxSteps = EPISODE_STEPS,
    episodes: Annotated[int, typer.Option("--episodes", envvar="LLMPPO_EPISODES", help="Episodes of the retrained policy rolled out per round (seeds of its own).")] = defaults.ROLLOUT_EPISODES,
    teacher: Annotated[str, typer.Option("--teacher", help="rules, http:<model> (the server at --base-url), or a teacher of declared quality made from one of them (noisy:rules@0.80, biased:rules:SLOWER@0.50): each round asks its source for the new keys and derives it again.")] = "rules",
    base_url: Annotated[Optional[str], typer.Option(envvar="LLMPPO_BASE_URL", help="The http teacher's server, including /v1.")] = None,
    granularity: Granularity = DEFAULT_GRANULARITY,
    on_miss: OnMiss = MISS_POLICIES[0],
    training_misses: Annotated[bool, typer.Option(help="Also label the states each round's training found no label for.")] = True,
    name: Annotated[Optional[str], typer.Option("--name", help="Series name (rounds.series); default <method>-<granularity>-s<seed> (<method>-<algo>-... off PPO).")] = None,
    sim: RoundsSim = DEFAULT_SIM,
    algo: Annotated[str, typer.Option("--algo", envvar="LLMPPO_ALGO", help=f"Backbone retrained and rolled out each round ({', '.join(ALGO_NAMES)}): label a SAC learner's own states.")] = DEFAULT_ALGO,
    policy_obs: PolicyObs = DEFAULT_POLICY_OBS,
) -> None:
    """Labelling rounds: retrain, roll out the retrained policy, label only its new keys; repeat.

    Each round is recorded in the `rounds` table (hit rate of its training, new keys,
    teacher calls). The teacher is asked once per key over all rounds; re-running costs 0
    calls, and a killed round resumes. Needs `llmppo rollout` and `llmppo label` first.
    """
    from pipeline.stages.rounds import RoundIncomplete, RoundsConfig, run  # here: it imports torch (--help stays fast)

    try:
        run(RoundsConfig(home=str(home), rounds=rounds, method=method, env_id=env, timesteps=timesteps, seed=seed,
                         max_steps=max_steps, episodes=episodes, teacher=teacher, base_url=base_url,
                         granularity=granularity, on_miss=on_miss, training_misses=training_misses, name=name,
                         sim=sim, algo=algo, policy_obs=policy_obs), log=err)
    except RoundIncomplete as exc:
        if STATE["debug"]:
            raise
        err(f"error: {exc}")
        sys.exit(1)


@app.command()
def evaluate(
    home: Home = Path(defaults.HOME),
    env: EnvId = DEFAULT_ENV,
    episodes: Annotated[int, typer.Option("--episodes", envvar="LLMPPO_EVAL_EPISODES", help=f"Episodes per policy (seeds {EVALUATION.base}+i).")] = defaults.EVAL_EPISODES,
    seeds: EvalSeeds = "evaluation",
    max_steps: MaxSteps = EPISODE_STEPS,
    policy: Annotated[Optional[list[str]], typer.Option("--policy", help="Model name, teacher:rules (teacher:<name> for stored teachers) or ref:always-slower / ref:always-idle / ref:random; repeat; default: all of them.")] = None,
    granularity: Granularity = DEFAULT_GRANULARITY,
    jobs: Annotated[int, typer.Option(envvar="LLMPPO_JOBS", help="Policies evaluated side by side (processes).")] = 1,
    sim: Sim = DEFAULT_SIM,
    backend: Backend = defaults.BACKEND,
    ray_address: RayAddress = None,
) -> None:
    """Evaluate every policy, the teachers and the reference drivers on the same seeds; rank by env return."""
    from pipeline.stages.evaluate import EvaluateConfig, run  # here: it imports torch (--help stays fast)

    result = run(EvaluateConfig(home=str(home), env_id=env, episodes=episodes, max_steps=max_steps,
                                policies=list(policy or []), granularity=granularity, sim=sim, seed_range=seeds),
                 jobs=jobs, log=err, backend=backend, ray_address=ray_address)
    typer.echo(result["table"])


def _split(items: list[str] | None) -> list[str]:
    """Options that take lists accept repeats, commas and spaces: -m il -m rs, "il,rs", "0 1"."""
    return [x for item in items or [] for x in item.replace(",", " ").split()]


RUN_OPTIONS = ("home", "jobs", "backend", "ray_address", "protocol", "results")
"""``llmppo experiment``'s options that say where and how a grid runs; every other one is the grid itself,
which a protocol file declares instead (``--protocol`` refuses them)."""


@app.command()
def experiment(
    ctx: typer.Context,
    home: Home = Path(defaults.HOME),
    name: Annotated[str, typer.Option("--name", envvar="LLMPPO_EXPERIMENT", help="Experiment name (models/exp/<name>/, experiment_cells.experiment).")] = "main",
    methods: Annotated[Optional[list[str]], typer.Option("--methods", "-m", envvar="LLMPPO_METHODS", help=f"Methods of the registry ({', '.join(METHOD_NAMES)}), comma-separated or repeated; default: {','.join(defaults.EXPERIMENT_METHODS)}.")] = None,
    seeds: Annotated[str, typer.Option("--seeds", envvar="LLMPPO_SEEDS", help="Training seeds, e.g. 0,1,2,3,4.")] = ",".join(map(str, defaults.EXPERIMENT_SEEDS)),
    algos: Annotated[str, typer.Option("--algos", envvar="LLMPPO_ALGOS", help=f"Backbones ({', '.join(ALGO_NAMES)}), comma-separated; each method runs on those it is defined on.")] = DEFAULT_ALGO,
    sweep: Annotated[Optional[list[str]], typer.Option("--sweep", help="A setting to sweep, e.g. alpha=0.1,0.2,0.5 or gamma=0.1,0.3,1.0, or agreement=0.8,0.5 (every guided method also on noisy copies of --teacher: the teacher-quality curve); repeat for several.")] = None,
    env: EnvId = DEFAULT_ENV,
    timesteps: Timesteps = defaults.TIMESTEPS,
    max_steps: MaxSteps = EPISODE_STEPS,
    eval_episodes: Annotated[int, typer.Option(envvar="LLMPPO_EVAL_EPISODES", help=f"Final evaluation episodes per cell (seeds {EVALUATION.base}+i).")] = defaults.EVAL_EPISODES,
    eval_seeds: EvalSeeds = "evaluation",
    curve_every: Annotated[int, typer.Option(help=f"Learning-curve interval in env steps (0: timesteps/{defaults.CURVE_POINTS}).")] = 0,
    curve_episodes: Annotated[int, typer.Option(help=f"Episodes per learning-curve point (seeds {CURVE.base}+i).")] = defaults.CURVE_EPISODES,
    teacher: Annotated[str, typer.Option("--teacher", help="Whose labels to use: rules, or http:<model>.")] = "rules",
    granularity: Granularity = DEFAULT_GRANULARITY,
    sim: Sim = DEFAULT_SIM,
    jobs: Annotated[int, typer.Option(envvar="LLMPPO_JOBS", help="Cells trained side by side (processes; with --backend ray and no address, the local Ray's CPUs).")] = defaults.JOBS,
    on_miss: OnMiss = MISS_POLICIES[0],
    backend: Backend = defaults.BACKEND,
    ray_address: RayAddress = None,
    policy_obs: PolicyObs = DEFAULT_POLICY_OBS,
    n_envs: NEnvs = None,
    protocol: Annotated[Optional[Path], typer.Option("--protocol", help="Run a declared protocol (protocols/<name>.toml, docs/protocols.md): each training seed with its own baseline, rollout and labels, evaluated on the held-out test seeds; writes RESULTS/<name>.json. The file declares the grid, so the grid options above are refused with it.")] = None,
    results: Annotated[Path, typer.Option("--results", help="With --protocol: the folder of its results file.")] = Path("results"),
) -> None:
    """Train and evaluate a grid of methods x seeds x sweeps on the stored labels; resumable.

    Needs `llmppo rollout` and `llmppo label` first (make experiment runs both). A finished
    cell is skipped, a killed one trained again. `llmppo report` turns the results into
    reports/report.md. --backend ray runs the cells as Ray tasks (docs/ray.md):
    the same numbers, this process still the only writer of the store. Experiments started
    together on one home take turns at the store: each open waits up to 120 s for it
    (LLMPPO_STORE_WAIT=<seconds> sets how long).
    """
    if protocol is not None:
        given = [p.name for p in ctx.command.params if p.name not in RUN_OPTIONS
                 and getattr(ctx.get_parameter_source(p.name), "name", None) == "COMMANDLINE"]
        if given:
            raise BadInput(f"--protocol declares the grid; drop {', '.join('--' + n.replace('_', '-') for n in given)} "
                           "(a changed grid is a new protocol file)")
        from pipeline.stages.protocol import ProtocolRunConfig  # here: it imports torch (--help stays fast)
        from pipeline.stages.protocol import run as run_protocol

        run_protocol(ProtocolRunConfig(file=str(protocol), home=str(home), results=str(results), jobs=jobs,
                                       backend=backend, ray_address=ray_address), log=err)
        return
    from pipeline.stages.experiment import (  # here: it imports torch (--help stays fast)
        ExperimentConfig,
        parse_sweep,
        run,
    )

    try:
        seed_list = [int(s) for s in _split([seeds])]
    except ValueError:
        raise BadInput(f"bad --seeds {seeds!r}: use integers, e.g. 0,1,2") from None
    sweeps = dict(parse_sweep(s) for s in sweep or [])
    run(ExperimentConfig(home=str(home), name=name, methods=_split(methods) or list(defaults.EXPERIMENT_METHODS), seeds=seed_list,
                         algos=_split([algos]), sweeps=sweeps, env_id=env, timesteps=timesteps, max_steps=max_steps,
                         eval_episodes=eval_episodes, curve_every=curve_every, curve_episodes=curve_episodes,
                         teacher=teacher, granularity=granularity, sim=sim, jobs=jobs, eval_seeds=eval_seeds,
                         on_miss=on_miss, backend=backend, ray_address=ray_address, policy_obs=policy_obs,
                         n_envs=n_envs), log=err)


@app.command()
def report(
    home: Home = Path(defaults.HOME),
    experiment: Annotated[Optional[list[str]], typer.Option("--experiment", envvar="LLMPPO_EXPERIMENT", help="Experiment to report on (default main); repeat for more: the first goes to OUT/report.md, the others to OUT/<name>/report.md.")] = None,
    out: Annotated[Path, typer.Option("--out", help="Folder for report.md and the PNG figures.")] = Path("reports"),
    readme: Annotated[Optional[Path], typer.Option("--readme", help="Also rewrite this README's results section (between its results markers).")] = None,
    full_results: Annotated[Optional[Path], typer.Option("--full-results", help="With --readme: write the section compact (the headline per experiment) and link to this file for the full tables (make readme: docs/results.md).")] = None,
) -> None:
    """Write reports/report.md and figures from the store: Table 1 beside the paper, learning
    curves, sample efficiency, sweeps, the PRLL ablation and the teacher cost. Trains nothing."""
    from pipeline.report.markdown import ReportConfig, run  # here: rliable, scipy and matplotlib (--help stays fast)

    names = _split(experiment) or ["main"]
    run(ReportConfig(home=str(home), experiment=names[0], also=names[1:], out=str(out),
                     readme=str(readme) if readme else None,
                     full_results=str(full_results) if full_results else None), log=err)


results_app = typer.Typer(help="Move an experiment's finished results between homes (a small JSON file).",
                          no_args_is_help=True)
app.add_typer(results_app, name="results")


@results_app.command("export")
def results_export(
    home: Home = Path(defaults.HOME),
    experiment: Annotated[str, typer.Option("--experiment", envvar="LLMPPO_EXPERIMENT", help="Experiment to export.")] = "main",
    out: Annotated[Path, typer.Option("--out", help="Results file to write.")] = Path("results/main.json"),
) -> None:
    """Write an experiment's cells, learning curves and evaluations (no models) to a JSON file."""
    from pipeline.infra.results_io import ResultsConfig, export  # here: it opens the store (duckdb, 0.3 s)

    export(ResultsConfig(home=str(home), experiment=experiment, path=str(out)), log=err)


@results_app.command("import")
def results_import(
    path: Annotated[Path, typer.Argument(help="Results file written by `llmppo results export`.")],
    home: Home = Path(defaults.HOME),
) -> None:
    """Add an exported experiment to this home; `llmppo experiment` then skips its finished cells."""
    from pipeline.infra.results_io import ResultsConfig, import_  # here: it opens the store (duckdb, 0.3 s)

    import_(ResultsConfig(home=str(home), path=str(path)), log=err)


llm_app = typer.Typer(help="A real LLM teacher on this machine: llama.cpp's server with Gemma 3 270M (make llm-server).",
                      no_args_is_help=True)
app.add_typer(llm_app, name="llm")
LlmCache = Annotated[Optional[Path], typer.Option("--cache", envvar="LLMPPO_LLM_CACHE", help="Folder outside the repo for the build, the GGUF, the pid file and logs (default ~/.cache/llmppo).")]
LlmPort = Annotated[int, typer.Option("--port", envvar="LLMPPO_LLM_PORT", help="Port on 127.0.0.1.")]


def _llm_config(cache: Path | None, port: int, **kw) -> LlmServerConfig:
    return LlmServerConfig(cache=str(cache or ""), port=port, **kw)


@llm_app.command("build")
def llm_build(cache: LlmCache = None) -> None:
    """Compile llama-cpp-python and its server from the sdist into its own venv (once; 12-25 min on 2 cores)."""
    llm_server.build(_llm_config(cache, LLM_PORT), log=err)


@llm_app.command("start")
def llm_start(
    cache: LlmCache = None,
    port: LlmPort = LLM_PORT,
    threads: Annotated[int, typer.Option(envvar="LLMPPO_LLM_THREADS", help="CPU threads of the model (2 only on otherwise idle cores: llama.cpp's threads spin).")] = LlmServerConfig.threads,
) -> None:
    """Build if needed, assemble the GGUF, start the server in the background; prints the label line."""
    llm_server.start(_llm_config(cache, port, threads=threads), log=err)


@llm_app.command("label")
def llm_label(
    home: Home = Path(defaults.HOME),
    cache: LlmCache = None,
    port: LlmPort = LLM_PORT,
    prompts: Annotated[str, typer.Option(envvar="LLMPPO_PROMPTS", help="Prompt set (see `llmppo label --help`).")] = LLM_PROMPTS,
    retry_failed: Annotated[bool, typer.Option(help="Ask again for states whose earlier call failed.")] = False,
) -> None:
    """Label the home's states with the served model: what il, rs and prll need (make label-llm)."""
    from labels.teachers.http import API_KEY_VARS  # here: it imports httpx (0.2 s; --help stays fast)

    cfg = _llm_config(cache, port)
    err("llm: " + llm_server.label_command(cfg, prompts) + (" --retry-failed" if retry_failed else ""))
    keys = {k: os.environ.pop(k) for k in API_KEY_VARS if k in os.environ}  # the local server needs none: not sent
    try:
        label(home=home, retry_failed=retry_failed, **llm_server.label_options(cfg, prompts))
    finally:
        os.environ.update(keys)


@llm_app.command("stop")
def llm_stop(cache: LlmCache = None, port: LlmPort = LLM_PORT) -> None:
    """Stop the server that `llmppo llm start` started (by its pid file); nothing else is touched."""
    llm_server.stop(_llm_config(cache, port), log=err)


@app.command()
def sql(
    query: Annotated[str, typer.Argument(help="One read-only SQL statement.")],
    home: Home = Path(defaults.HOME),
    format: Annotated[str, typer.Option("--format", "-f", help="table | csv | json.")] = "table",
) -> None:
    """Run one read-only SQL query on the label store (tables: states, expert_actions, ..., view trajectories).

    The query runs in DuckDB's own sandbox: the store opened read-only, no file, URL or other
    database reachable, no extensions, settings locked; whatever the statement, it can neither
    write nor read anything outside the store and this home's trajectories.
    """
    if format not in ("table", "csv", "json"):
        raise BadInput(f"unknown format {format!r}; use table, csv or json")
    from pipeline.records import Store  # here: duckdb and pyarrow (0.3 s; --help stays fast)

    art = Artifacts(home)
    with Store(art.store, sandbox=True) as store:
        store.attach_trajectories(art.trajectories)
        names, rows = store.query(query)
    typer.echo(render(names, rows, format))


def render(names: list[str], rows: list[tuple], fmt: str) -> str:
    if fmt == "json":
        return json.dumps([dict(zip(names, r)) for r in rows], default=str, indent=1)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(names)
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    cells = [[str(c) for c in names]] + [["NULL" if v is None else str(v) for v in r] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(names))]
    fmt_row = lambda r: "  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip()  # noqa: E731
    out = [fmt_row(cells[0]), "  ".join("-" * w for w in widths)] + [fmt_row(r) for r in cells[1:]]
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


def _click_errors() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """(UsageError, ClickException) classes of every click the parser may raise.

    Typer 0.29 vendors click as ``typer._click``; its parser raises that copy's classes, which
    are not the installed click's, so both are checked.
    """
    usage, other = [click.exceptions.UsageError], [click.exceptions.ClickException]
    if vendored_click is not None:
        usage.append(vendored_click.exceptions.UsageError)
        other.append(vendored_click.exceptions.ClickException)
    return tuple(usage), tuple(other)


def _fail(code: int, message: str) -> None:
    """One line on stderr (the traceback first with --debug), then exit with ``code``."""
    if STATE["debug"]:
        traceback.print_exc()
    err(message)
    sys.exit(code)


def run() -> None:
    """Console entry point: map our errors to exit codes 2 (bad usage or input) and 1 (failed run).

    Every error is one line on stderr; ``--debug`` adds the traceback and keeps the code.
    """
    usage_errors, click_errors = _click_errors()
    try:
        code = app(standalone_mode=False)  # without standalone mode click returns a typer.Exit's code
        if code == 130:  # what Typer makes of a Ctrl-C in a command
            err("interrupted")
        if isinstance(code, int) and code:
            sys.exit(code)
    except (BadInput, BadQueryError, BadSettingError, BadStoreError, StoreBusyError, ReadOnlyQueryError) as exc:
        _fail(2, f"error: {exc}")
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", getattr(exc, "code", 0))
        sys.exit(code)
    except typer.Abort:
        _fail(1, "aborted")
    except usage_errors as exc:
        command = exc.ctx.command_path if getattr(exc, "ctx", None) else "llmppo"
        _fail(2, f"error: {exc.format_message()} (see `{command} --help`)")
    except click_errors as exc:
        _fail(exc.exit_code, f"error: {exc.format_message()}")
    except KeyboardInterrupt:
        err("interrupted")
        sys.exit(130)
    except Exception as exc:  # noqa: BLE001  (the CLI's last line of defence)
        kind = "error" if isinstance(exc, (StoreError, LlmServerError)) else f"error ({type(exc).__name__})"
        _fail(1, f"{kind}: " + " ".join(str(exc).split()))


if __name__ == "__main__":
    run()
