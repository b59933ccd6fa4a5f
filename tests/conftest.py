"""Shared fixtures: a fresh store, real highway-env observations, and a tiny pipeline run."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLCONFIGDIR", "/tmp/llmppo-mpl")


@pytest.fixture
def store(tmp_path):
    from pipeline.records import Store

    s = Store(tmp_path / "labels.duckdb")
    yield s
    s.close()


@pytest.fixture(scope="session")
def env_observations() -> list[np.ndarray]:
    """Observations from real highway-fast-v0 episodes under a fixed random action sequence."""
    from trainer.envs.factory import make_env

    env = make_env("highway-fast-v0")
    rng = np.random.default_rng(0)
    out = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            out.append(obs.copy())
            obs, _, term, trunc, _ = env.step(int(rng.integers(5)))
            done = term or trunc
    env.close()
    return out


@pytest.fixture(scope="session")
def tiny_home(tmp_path_factory) -> Path:
    """A home with a tiny baseline, its rollout and rules labels on highway-fast-v0 (shared, read-only).

    The fast env: these tests check the pipeline, not driving; pass env_id="highway-fast-v0" to
    every stage that reads this home (retraining refuses labels of another captioner).
    """
    from pipeline.stages import label, rollout

    home = tmp_path_factory.mktemp("home")
    rollout.run(rollout.RolloutConfig(home=str(home), env_id="highway-fast-v0", timesteps=256, episodes=4,
                                      episodes_per_part=2), log=lambda m: None)
    label.run(label.LabelConfig(home=str(home)), log=lambda m: None)
    return home


@pytest.fixture
def teacher_server():
    """A real OpenAI-compatible server on 127.0.0.1 (ephemeral port), answering with the rules."""
    from teacher_server import TeacherServer

    with TeacherServer() as server:
        yield server


@pytest.fixture
def labelled_copy(tiny_home, tmp_path):
    """A private copy of the tiny home (trajectories + rules labels) that a test may change."""
    import shutil

    home = tmp_path / "home"
    shutil.copytree(tiny_home, home)
    return home


@pytest.fixture
def server_as():
    """``server_as(profile, **attributes)``: a started TeacherServer answering as that software."""
    from teacher_server import TeacherServer

    servers = []

    def make(profile: str, **attrs):
        srv = TeacherServer(profile=profile)
        for name, value in attrs.items():
            setattr(srv, name, value)
        servers.append(srv.start())
        return srv

    yield make
    for srv in servers:
        srv.stop()


@pytest.fixture(autouse=True)
def quick_bootstrap(monkeypatch):
    """200 bootstrap resamples instead of the report's 2000: the tests check intervals against cases with
    known answers, not their last digit, and the suite stays within its time budget."""
    from pipeline.report import stats

    monkeypatch.setattr(stats, "REPS", 200)
