"""The benchmark scripts of ``make bench`` at tiny budgets (``--smoke``), in-process: they run and
print their ratio lines, so a change elsewhere cannot break them unnoticed.

Their numbers mean nothing at these budgets and no time is asserted; sim_speed's exit code still
says whether the fast core gave stock highway-env's trajectories and weights.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import random
import re
from pathlib import Path

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
RATIO = r"\d+\.\d+"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _global_state_kept():
    """The scripts set the global RNGs SB3 draws from and torch's threads: put them back for the next test."""
    import torch

    saved = torch.get_rng_state(), np.random.get_state(), random.getstate(), torch.get_num_threads()
    yield
    torch.set_rng_state(saved[0])
    np.random.set_state(saved[1])
    random.setstate(saved[2])
    torch.set_num_threads(saved[3])


def _fake_encode(self, texts):
    """Unit vectors from a hash of each text: the label stage's similarity path without loading MiniLM (~12 s)."""
    rows = [np.random.default_rng(int.from_bytes(hashlib.blake2b(t.encode(), digest_size=8).digest(), "little"))
            .normal(size=384) for t in texts]
    vecs = np.asarray(rows, dtype=np.float32).reshape(len(texts), 384)
    return vecs / np.linalg.norm(vecs, axis=1, keepdims=True).clip(1e-12)


def test_sim_speed_smoke(capsys):
    assert _script("sim_speed").main(["--smoke"]) == 0  # trajectories and weights identical
    out = capsys.readouterr().out
    assert re.search(rf"^PPO training, highway-fast-v0: .* {RATIO}x .*weights identical", out, re.M)
    assert re.search(rf"^highway-fast-v0: simulator fast / stock {RATIO}x over 1 episodes of a PPO policy .*"
                     "trajectories identical", out, re.M)
    assert "profile of 1 fast highway-fast-v0 episodes" in out and "ncalls" in out
    assert re.search(rf"^highway-fast-v0: simulator fast / stock {RATIO}x over 1 fixed-action episodes .*"
                     "trajectories identical", out, re.M)


def test_bench_smoke(capsys, monkeypatch):
    from labels.similarity import SentenceEncoder

    monkeypatch.setattr(SentenceEncoder, "encode", _fake_encode)
    _script("bench").main(["--smoke"])
    out = capsys.readouterr().out
    assert "policy observation scene" in out  # the stages' default: the policies predict on what they trained on
    for line in (rf"\(a\) rollout stage / bare env\+predict loop, steps/s:  {RATIO}  \(median of 1 rounds",
                 rf"\(b\) retrain with il\+rs guidance / plain SB3 PPO, steps/s:  {RATIO}  \(median of 1 rounds",
                 rf"    accounting: guidance code \d+ us per step, env step {RATIO} ms; implied ratio {RATIO}",
                 rf"\(d\) retrain prll-pr / plain SB3 PPO, steps/s:  {RATIO}  \(median of 1 rounds",
                 rf"\(c\) label hit rate during an il retrain:  {RATIO}%  over \d+ distinct keys seen, \d+ keys labelled"):
        assert re.search("^" + line, out, re.M), line


def test_label_throughput_smoke(capsys):
    _script("label_throughput").main(["--smoke"])
    out = capsys.readouterr().out
    assert re.search(rf"^label throughput: .* achieved / ideal = {RATIO} .*; 0 failed, 32 of 32 stored$", out, re.M)
    assert re.search(rf"^joint mode for 4 states: \d+ calls instead of \d+ \({RATIO}x\), \d+ prompt tokens instead of "
                     rf"\d+ \({RATIO}x\)$", out, re.M)


@pytest.mark.slow  # ~45 s: nine tiny trainings and a labelled home (make test-slow; CI runs it)
def test_envpool_speed_smoke(capsys, tmp_path):
    from labels.vocab import PPO
    from pipeline import defaults

    out_file = tmp_path / "speed.json"
    assert _script("envpool_speed").main(["--smoke", "--n-envs-grid", "1,4", "--out", str(out_file)]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"^PPO training, highway-v0, 256 steps each, n_envs \d+ on EnvPool: ours on EnvPool / plain SB3 "
                     rf"on EnvPool {RATIO}x; ours on EnvPool / ours on the fast core \(n_envs \d+\) {RATIO}x$", out, re.M)
    spread = rf"median of 1 rounds, range {RATIO}-{RATIO}"
    for line in (rf"ours il on EnvPool / plain SB3 on EnvPool {RATIO}x \(target >= 0.9: (not )?met; {spread}\)",
                 rf"ours il on EnvPool / ours on the fast core \(n_envs \d+\) {RATIO}x \(target >= 4.0: (not )?met; {spread}\)",
                 rf"plain SB3 on EnvPool / plain SB3 on stock highway-v0 {RATIO}x \(16 steps on stock; "
                 rf"target >= 100.0: (not )?met; {spread}\)",
                 rf"ours on EnvPool, n_envs 1 / n_envs \d+ {RATIO}x \({spread}\)",
                 rf"ours on EnvPool, n_envs 4 / n_envs \d+ {RATIO}x \({spread}\)",
                 r"il: \d+ rules expert labels from .*, label hit rate \d+\.\d% \(median\)"):
        assert re.search(f"^{line}$", out, re.M), line
    result = json.loads(out_file.read_text())
    assert result["config"]["smoke"] and result["config"]["rounds"] == 1 and result["config"]["cpu_count"] >= 1
    assert {"envpool", "stable-baselines3", "torch"} <= set(result["config"]["versions"])
    assert set(result["targets"]) == {"ours-il-envpool/sb3-envpool", "ours-il-envpool/ours-fast", "sb3-envpool/sb3-stock"}
    assert all(set(t) == {"floor", "median", "met"} for t in result["targets"].values())
    (only,) = result["rounds"]
    grid = {1, 4, defaults.N_ENVS[PPO]}  # the default n_envs is always measured: the grid's reference
    assert set(only["steps_per_s"]) == set(only["order"]) == {"sb3-envpool", "ours-il-envpool", "ours-fast", "sb3-stock",
                                                              *(f"ours-envpool-n{n}" for n in grid)}
    assert set(only["ratios"]) == set(result["medians"]["ratios"]) >= set(result["targets"])
    assert set(result["medians"]["n_envs_vs_default"]) == {str(n) for n in grid}
    assert only["n_envs_vs_default"][str(defaults.N_ENVS[PPO])] == 1.0
    assert result["labels"]["expert_labels"] > 0 and only["il_label_hit_rate"] > 0  # il looked real labels up


def test_envpool_fidelity_smoke(capsys, tmp_path):
    out_file = tmp_path / "fidelity.json"
    assert _script("envpool_fidelity").main(["--smoke", "--home", str(tmp_path / "home"), "--out", str(out_file)]) == 0
    out = capsys.readouterr().out
    for driver in ("rules", "rules-via-labels", "always-slower", "always-idle", "baseline-ppo"):
        for sim in ("fast", "envpool"):
            assert re.search(rf"^{driver} +{sim} +return {RATIO} \[", out, re.M), (driver, sim)
    assert re.search(r"^rules-via-labels +fast .*miss \d+\.\d%", out, re.M)
    result = json.loads(out_file.read_text())
    assert result["margin"] and result["decision"]["default_training_sim"] == "fast"  # no training check: no change
    assert result["incomplete"] and result["fidelity"]["drivers"]["always-idle"]["envpool"]["episodes"] == 2
