"""labels/vocab.py: one place for the actions and the seed ranges, and every stage reads it."""

import dataclasses

import pytest

from labels import vocab


def test_seed_ranges_are_disjoint_and_named():
    spans = sorted((r.base, r.base + r.size) for r in vocab.SEED_RANGES)
    assert all(a_end <= b_start for (_, a_end), (b_start, _) in zip(spans, spans[1:]))
    assert {r.name for r in vocab.SEED_RANGES} == {"evaluation", "rollout", "validation", "curve"}


def test_overlapping_ranges_are_refused(monkeypatch):
    monkeypatch.setattr(vocab, "SEED_RANGES", (vocab.EVALUATION, dataclasses.replace(vocab.CURVE, base=15_000)))
    with pytest.raises(AssertionError, match="overlap"):
        vocab._check_disjoint()


def test_a_seed_outside_its_range_is_an_error():
    assert vocab.EVALUATION.seed(0) == 10_000 and vocab.EVALUATION.seeds(2) == [10_000, 10_001]
    with pytest.raises(ValueError, match="outside"):
        vocab.ROLLOUT.seed(vocab.ROLLOUT.size)


def test_stages_read_the_ranges():
    """The defect this prevents: curve seeds equal to the rollout's (each module had its own base)."""
    import inspect

    from pipeline import evaluate, rollout
    from trainer.callbacks import LearningCurve

    assert inspect.signature(LearningCurve).parameters["seed_base"].default == vocab.CURVE.base
    assert "ROLLOUT.seed(" in inspect.getsource(rollout.roll_out_part)
    assert "cfg.seeds.seed(" in inspect.getsource(evaluate.evaluate_policy)
    assert evaluate.EvaluateConfig().seeds is vocab.EVALUATION
    assert evaluate.EvaluateConfig(seed_range="validation").seeds is vocab.VALIDATION


def test_action_vocabulary_is_shared():
    from labels import captioner, prompts, store

    assert captioner.ACTION_NAMES is vocab.ACTION_NAMES and prompts.ACTION_NAMES is vocab.ACTION_NAMES
    assert store.ACTION_COUNT_COLUMNS == tuple(f"n_{a.lower()}" for a in vocab.ACTION_NAMES)
    assert vocab.N_ACTIONS == len(vocab.ACTION_SENTENCES) == 5
