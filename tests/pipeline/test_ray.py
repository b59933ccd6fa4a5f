"""The Ray backend on a real local Ray (2 CPUs): the local backend's numbers bit for bit, and resume.

Marker ``ray``: excluded from ``make test``; ``make test-ray`` installs the extra and runs these.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.records import Store
from pipeline.stages import evaluate, experiment

pytestmark = pytest.mark.ray

TINY = dict(env_id="highway-fast-v0", methods=["baseline", "il"], seeds=[0, 1], timesteps=256, curve_every=128,
            curve_episodes=2, eval_episodes=4, jobs=2)
REPO = Path(__file__).resolve().parents[2]
# what differs between any two runs, whatever the backend: wall-clock times, and the SB3 zip's bytes
# (it holds the time it was saved; its weights are the same, which the eval run id hashes)
NOT_COMPARED = {"finished_at", "created_at", "train_seconds", "model_sha256"}


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray with 2 CPUs, shared by the module; the in-process stages join it, subprocesses by address."""
    import ray

    ctx = ray.init(address="local", num_cpus=2)
    yield ctx.address_info["address"]
    ray.shutdown()


def rows(home: Path, table: str, order: str) -> list[dict]:
    with Store(home / "labels.duckdb", read_only=True) as store:
        names, got = store.query(f"select * from {table} order by {order}")
    return [{k: v for k, v in zip(names, r) if k not in NOT_COMPARED} for r in got]


def test_ray_gives_the_local_numbers_bit_for_bit(ray_cluster, tiny_home, tmp_path):
    homes = {}
    for backend in ("local", "ray"):
        home = homes[backend] = tmp_path / backend
        shutil.copytree(tiny_home, home)
        said = []
        result = experiment.run(experiment.ExperimentConfig(home=str(home), backend=backend, **TINY), log=said.append)
        assert (result["ran"], result["trained"]) == (4, 4), said
        assert sum("recorded" in m for m in said) == 4
        assert any("as Ray tasks (the connected Ray, 2 CPUs)" in m for m in said) == (backend == "ray"), said
    for table, order in (("experiment_cells", "cell"), ("learning_curves", "cell, timesteps"),
                         ("evaluations", "run_id, policy, episode")):
        local, ray = rows(homes["local"], table, order), rows(homes["ray"], table, order)
        assert local and local == ray, table  # floats compared exactly
    # the Ray tasks ran in scratch homes; their models, cards and logs came back to the driver's
    for name in ("baseline-s0", "il-s1"):
        cards = [json.loads((h / "models" / "exp" / "main" / f"{name}.json").read_text()) for h in homes.values()]
        assert cards[0]["weights_sha256"] == cards[1]["weights_sha256"]
        assert (homes["ray"] / "logs" / "exp" / "main" / name / "progress.csv").exists()
    again = experiment.run(experiment.ExperimentConfig(home=str(homes["ray"]), backend="ray", **TINY),
                           log=lambda m: None)
    assert (again["ran"], again["skipped"]) == (0, 4)
    # llmppo evaluate's policies as Ray tasks too: the model goes to the task as bytes
    tables = [evaluate.run(evaluate.EvaluateConfig(home=str(homes[b]), env_id="highway-fast-v0", episodes=3,
                                                   policies=["exp/main/il-s0", "ref:random"]),
                           jobs=2, backend=b, log=lambda m: None)["table"] for b in ("local", "ray")]
    assert tables[0] == tables[1]
    assert rows(homes["local"], "evaluations", "run_id, policy, episode") == rows(
        homes["ray"], "evaluations", "run_id, policy, episode")


def test_a_killed_ray_driver_resumes_only_the_rest(ray_cluster, labelled_copy):
    """SIGKILL the driver (joined to the cluster by --ray-address) after its first recorded cell, then resume."""
    home = labelled_copy
    cmd = [sys.executable, "-m", "pipeline.cli", "experiment", "--home", str(home), "-m", "baseline,il",
           "--seeds", "0,1", "--timesteps", "256", "--curve-every", "128", "--curve-episodes", "2",
           "--eval-episodes", "4", "--env", "highway-fast-v0", "--backend", "ray", "--ray-address", ray_cluster]
    env = dict(os.environ, MPLCONFIGDIR=str(home / "mpl"))
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True, cwd=REPO)
    deadline, said = time.time() + 240, []
    for line in proc.stderr:
        said.append(line)
        if "recorded" in line or time.time() > deadline:
            break
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert any("ray: dashboard at http" in line for line in said), said
    done_before = dict(_cells(home))
    assert 1 <= len(done_before) < 4
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    assert again.returncode == 0, again.stderr
    assert f"{len(done_before)} finished, {4 - len(done_before)} to run" in again.stderr
    assert again.stderr.count(" recorded (") == 4 - len(done_before)
    done_after = dict(_cells(home))
    assert len(done_after) == 4 and all(done_after[c] == sha for c, sha in done_before.items())


def _cells(home: Path) -> list[tuple]:
    with Store(home / "labels.duckdb", read_only=True) as store:
        return store.query("select cell, model_sha256 from experiment_cells")[1]


def test_a_failing_task_raises_its_own_error(ray_cluster):
    """A task's BadInput reaches the driver as that BadInput (exit 2, one line), not Ray's wrapper."""
    from pipeline.infra.backends import open_backend
    from pipeline.infra.common import BadInput, check_positive

    with open_backend("ray", 2) as backend:
        results = backend.map_unordered(check_positive, [("jobs", 1), ("jobs", 0)])
        with pytest.raises(BadInput, match=r"^jobs must be a positive integer, got 0$"):
            list(results)
