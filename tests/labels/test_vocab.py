"""labels/vocab.py: one place for the actions and the seed ranges, and every stage reads it."""

import dataclasses

import pytest

from labels import vocab


def test_overlapping_ranges_are_refused(monkeypatch):
    monkeypatch.setattr(vocab, "SEED_RANGES", (vocab.EVALUATION, dataclasses.replace(vocab.CURVE, base=15_000)))
    with pytest.raises(AssertionError, match="overlap"):
        vocab._check_disjoint()


def test_a_seed_outside_its_range_is_an_error():
    assert vocab.EVALUATION.seed(0) == 10_000 and vocab.EVALUATION.seeds(2) == [10_000, 10_001]
    with pytest.raises(ValueError, match="outside"):
        vocab.ROLLOUT.seed(vocab.ROLLOUT.size)


def test_the_stored_rows_carry_the_seeds_of_their_range(labelled_copy):
    """The defect this prevents: curve seeds equal to the rollout's (each module had its own base). The
    rows each stage stores say which seeds ran; the curve's are checked in tests/trainer/test_learning_curve.py."""
    import pyarrow.parquet as pq

    from pipeline.records import Store
    from pipeline.stages import evaluate

    home = labelled_copy
    rollout = pq.read_table(sorted((home / "trajectories").glob("run=*"))[0]).to_pydict()
    assert set(zip(rollout["episode"], rollout["seed"])) == {(e, vocab.ROLLOUT.base + e) for e in set(rollout["episode"])}
    for seed_range, base in (("evaluation", vocab.EVALUATION.base), ("validation", vocab.VALIDATION.base)):
        result = evaluate.run(evaluate.EvaluateConfig(home=str(home), env_id="highway-fast-v0", episodes=2,
                                                      policies=["ref:always-slower"], seed_range=seed_range),
                              log=lambda m: None)
        with Store(home / "labels.duckdb", read_only=True) as store:
            rows = store.query(f"SELECT episode, seed FROM evaluations WHERE run_id = "
                               f"'{result['run_ids']['ref:always-slower']}' ORDER BY episode")[1]
        assert rows == [(0, base), (1, base + 1)]
    used = {s for s in rollout["seed"]} | {vocab.EVALUATION.base, vocab.VALIDATION.base, vocab.CURVE.base}
    assert len(used) == len(set(rollout["seed"])) + 3  # no stage's seed is another's


def test_action_vocabulary_is_shared():
    from labels.caption import scene as captioner
    from labels.teachers import prompts

    assert captioner.ACTION_NAMES is vocab.ACTION_NAMES and prompts.ACTION_NAMES is vocab.ACTION_NAMES
    # one sentence per action, all distinct: PRLL's similarity and the prompts tell actions apart by them
    assert len(set(vocab.ACTION_SENTENCES)) == len(vocab.ACTION_SENTENCES) == vocab.N_ACTIONS
