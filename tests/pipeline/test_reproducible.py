"""Two fresh homes, the same seeds: the same run ids and the same rows (issue 12)."""

import pyarrow.parquet as pq

from pipeline.stages import rollout


def test_two_fresh_homes_give_identical_run_ids_and_rows(tmp_path):
    runs = []
    for name in ("a", "b"):
        cfg = rollout.RolloutConfig(home=str(tmp_path / name), env_id="highway-fast-v0", timesteps=128, episodes=2)
        runs.append(rollout.run(cfg, log=lambda m: None))
    # the run id hashes the weights, not the SB3 zip (which holds the wall-clock start time)
    assert runs[0]["run_id"] == runs[1]["run_id"]
    ta = pq.read_table(tmp_path / "a" / "trajectories")
    tb = pq.read_table(tmp_path / "b" / "trajectories")
    assert ta.num_rows > 0 and ta.equals(tb)
