"""One caption per observation: the rollout writes the caption and features beside the key, and the
label stage reads them instead of captioning again."""

from __future__ import annotations

import json
import shutil

import pyarrow.parquet as pq
import pytest

from labels.caption.scene import Captioner, SceneFeatures, caption, coarse_slots, parse_caption, state_key
from pipeline import trajectories
from pipeline.records import Store
from pipeline.stages import label


def _rows(home):
    return [row for path in sorted(home.glob("trajectories/run=*/part-*.parquet"))
            for row in pq.read_table(path).to_pylist()]


def _version(home) -> str:
    path = sorted(home.glob("trajectories/run=*/part-*.parquet"))[0]
    return json.loads(pq.read_schema(path).metadata[b"captioner_version"])


def test_every_stored_row_has_a_caption_its_features_and_its_key_agree_on(tiny_home):
    version, granularity = _version(tiny_home), _version(tiny_home).split("-")[1]
    rows = _rows(tiny_home)
    assert rows and set(trajectories.SCHEMA.names) <= set(rows[0])
    for row in rows:
        features = SceneFeatures.from_dict(json.loads(row["features"]))
        assert caption(features, granularity) == row["caption"]  # the text is the features'
        assert state_key(version, row["caption"]) == row["state_key"]  # the key is the text's
        assert coarse_slots(features) == parse_caption(row["caption"])  # what gates and the rules read
        assert features.lane == row["lane"]
    with Store(tiny_home / "labels.duckdb", read_only=True) as store:
        states = store.con.execute("SELECT state_key, caption, features FROM states").fetchall()
    by_key = {}  # a key's states row is its first step's (the text is the key's; features hold more detail)
    for r in sorted(rows, key=lambda r: (r["run_id"], r["episode"], r["step"])):
        by_key.setdefault(r["state_key"], r)
    assert {k for k, _, _ in states} == set(by_key)
    for key, text, features in states:
        assert text == by_key[key]["caption"] and json.loads(features) == json.loads(by_key[key]["features"])


def test_the_label_stage_captions_nothing_the_rollout_wrote(labelled_copy, monkeypatch):
    home = labelled_copy
    (home / "labels.duckdb").unlink()

    def no_caption(self, obs):
        raise AssertionError("the label stage captioned an observation the rollout had described")

    monkeypatch.setattr(Captioner, "describe", no_caption)
    out = label.run(label.LabelConfig(home=str(home), tasks=["expert", "critic", "suggest", "prefer"]), log=lambda m: None)
    assert out["calls"] > 0


def test_parts_written_before_the_columns_are_captioned_and_labelled_alike(tiny_home, tmp_path):
    home = tmp_path / "home"
    shutil.copytree(tiny_home, home)
    with Store(home / "labels.duckdb", read_only=True) as store:
        want = sorted(store.con.execute("SELECT state_key, action FROM expert_actions").fetchall())
    (home / "labels.duckdb").unlink()
    parts = sorted(home.glob("trajectories/run=*/part-*.parquet"))
    old = pq.read_table(parts[0])
    pq.write_table(old.drop_columns(["caption", "features"]).replace_schema_metadata(old.schema.metadata), parts[0])
    label.run(label.LabelConfig(home=str(home)), log=lambda m: None)
    with Store(home / "labels.duckdb", read_only=True) as store:
        got = sorted(store.con.execute("SELECT state_key, action FROM expert_actions").fetchall())
    assert got == want


def test_a_caption_of_another_captioner_is_refused(labelled_copy):
    home = labelled_copy
    (home / "labels.duckdb").unlink()
    parts = sorted(home.glob("trajectories/run=*/part-*.parquet"))
    table = pq.read_table(parts[0])
    captions = table.column("caption").to_pylist()
    captions[0] = captions[0] + " (edited)"
    index = table.schema.get_field_index("caption")
    pq.write_table(table.set_column(index, "caption", [captions]).replace_schema_metadata(table.schema.metadata),
                   parts[0])
    with pytest.raises(label.StoreError, match="is not its caption's"):
        label.run(label.LabelConfig(home=str(home)), log=lambda m: None)


def test_trajectories_of_an_unknown_env_are_refused_in_one_line(tiny_home):
    from pipeline.infra.common import Artifacts

    runs = label.read_trajectory_metadata(Artifacts(str(tiny_home)))
    with pytest.raises(label.BadInput, match="trajectories of env 'racetrack-v0'"):
        label.captioner_for(Artifacts(str(tiny_home)), [{**runs[0], "env_id": "racetrack-v0"}])


def test_parts_whose_integer_widths_differ_read_as_one_view(tiny_home, tmp_path):
    home = tmp_path / "home"
    shutil.copytree(tiny_home, home)
    parts = sorted(home.glob("trajectories/run=*/part-*.parquet"))
    table = pq.read_table(parts[-1])
    index = table.schema.get_field_index("episode")
    wider = table.set_column(index, "episode", table.column("episode").cast("int64"))
    pq.write_table(wider.replace_schema_metadata(table.schema.metadata), parts[-1])
    with Store(home / "labels.duckdb", read_only=True) as store:
        assert store.attach_trajectories(home / "trajectories")
        assert store.query("SELECT count(*) FROM trajectories")[1][0][0] == len(_rows(tiny_home))
