"""Dataset editing: drop/restore, trims as windows, relabels, reassignments, split and merge, each logged, each
bad input refused before anything changes; what a run selected stays reproducible after edits."""

import json
from datetime import datetime

import numpy as np
import pytest
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.data.idle import active_window
from catalog import Catalog, ReadOnlyViolation
from catalog.db import EpisodeRow
from catalog.editing import EditError, kept_windows, parse_ranges

runner = CliRunner()
SUBTASKS = [(0, 100, "reach"), (100, 300, "grasp")]


@pytest.fixture
def cat(tmp_path, monkeypatch):
    monkeypatch.setenv("ABC_USER", "curator")
    c = Catalog(tmp_path / "catalog.duckdb")
    for dataset in ("a", "b"):
        c.ensure_dataset(dataset, "recorder", f"file:///{dataset}")
    for i in range(4):
        dataset = "a" if i < 3 else "b"
        c.record_ingested(EpisodeRow(dataset, f"e{i}", "pick", f"op-{i % 2}", "pick it", datetime(2026, 1, 1), 10.0,
                                     300, f"file:///{dataset}/e{i}", "recorder", SUBTASKS))
        c.record_encoded(dataset, f"e{i}", f"/cache/{dataset}/e{i}", 1000, "train")
        c.record_indexed(dataset, [f"e{i}"])
    return c


def usable(c):
    return c.rows("SELECT dataset, episode_id, duration_s, kept_steps FROM usable_episodes ORDER BY ALL")


def log(c):
    return [(r["kind"], r["applied_by"]) for r in c.rows("SELECT kind, applied_by FROM edits ORDER BY edit_id")]


def test_drop_and_restore_by_sql_and_by_name(cat):
    keys = cat.episode_keys("operator_id = 'op-1'")
    assert keys == [("a", "e1"), ("b", "e3")]
    assert cat.drop_episodes(keys, "camera froze", "operator_id = 'op-1'") == 2
    assert [r["episode_id"] for r in usable(cat)] == ["e0", "e2"]
    assert [r["episode_id"] for r in cat.select_episodes()] == ["e0", "e2"]
    assert cat.rows("SELECT drop_reason FROM episodes WHERE dropped") == [{"drop_reason": "camera froze"}] * 2
    assert cat.restore_episodes(cat.episode_keys(episodes=["b/e3"]), "b/e3") == 1
    assert [r["episode_id"] for r in usable(cat)] == ["e0", "e2", "e3"]
    assert log(cat) == [("drop", "curator"), ("restore", "curator")]


def test_bad_choices_are_refused_before_anything_changes(cat):
    with pytest.raises(EditError, match="no episode a/e9, c/e0 in the catalog"):
        cat.episode_keys(episodes=["a/e0", "a/e9", "c/e0"])
    with pytest.raises(EditError, match="expected DATASET/EPISODE_ID"):
        cat.episode_keys(episodes=["e0"])
    with pytest.raises(EditError, match="no episode matches \"operator_id = 'op-7'\""):
        cat.episode_keys("operator_id = 'op-7'")
    with pytest.raises(EditError, match="--where SQL or --episode"):
        cat.episode_keys()
    with pytest.raises(ReadOnlyViolation):  # the predicate goes through the read-only door
        cat.episode_keys("true; DELETE FROM episodes")
    with pytest.raises(ReadOnlyViolation, match="without file or network access"):
        cat.episode_keys("EXISTS (SELECT * FROM read_text('/etc/hostname'))")
    with pytest.raises(EditError, match="needs a reason"):
        cat.drop_episodes([("a", "e0")], "", "a/e0")
    assert log(cat) == [] and len(usable(cat)) == 4


def test_cuts_are_windows_of_the_untouched_cache(cat):
    assert parse_ranges("0:45, 250:") == [(0, 45), (250, None)]
    with pytest.raises(EditError, match="expected START:END"):
        parse_ranges("12")
    assert kept_windows(300, [(250, 300), (0, 45)]) == [(45, 250)]
    assert kept_windows(300, [(100, 120)]) == [(0, 100), (120, 300)]
    assert cat.cut_steps({("a", "e0"): [(0, 45), (250, None)], ("a", "e1"): [(100, 130)]}, "trim") == 45 + 50 + 30
    logged = json.loads(cat.rows("SELECT details FROM edits WHERE kind = 'cut'")[0]["details"])
    assert logged["cuts"] == {"a/e0": [[0, 45], [250, 300]], "a/e1": [[100, 130]]}
    windows = [(r["episode_id"], r.get("start", 0), r.get("stop")) for r in cat.select_episodes(datasets=["a"])]
    assert windows == [("e0", 45, 250), ("e1", 0, 100), ("e1", 130, 300), ("e2", 0, None)]
    e0 = usable(cat)[0]
    assert (e0["kept_steps"], e0["duration_s"]) == (205, pytest.approx(205 / 30))
    assert cat.rows("SELECT hours FROM hours_by_task")[0]["hours"] == pytest.approx((4 * 300 - 125) / 30 / 3600)
    assert cat.rows("SELECT num_steps FROM episodes WHERE episode_id = 'e0'") == [{"num_steps": 300}]
    # subtask time counts only what the cuts leave: e1's grasp (100:300) lost 30 steps
    assert cat.rows("SELECT label, steps FROM label_maps WHERE dataset = 'a' AND kind = 'subtask' ORDER BY label") == [
        {"label": "grasp", "steps": 3 * 200 - 50 - 30}, {"label": "reach", "steps": 3 * 100 - 45}]
    annotated = cat.rows("SELECT hours, subtask_hours FROM annotated_hours")[0]
    assert annotated["subtask_hours"] == pytest.approx(annotated["hours"])  # the subtasks cover every kept step


@pytest.mark.parametrize("cuts, message", [
    ({("a", "e0"): [(10, 50), (40, 60)]}, "a/e0: steps 40:60 overlap the cut 10:50"),
    ({("a", "e0"): [(240, 260)]}, "a/e0: steps 240:260 overlap the cut 200:300"),
    ({("a", "e1"): [(0, 400)]}, "a/e1: steps 0:400 are not inside its 300 steps"),
    ({("a", "e1"): [(0, 150), (150, None)]}, "a/e1: the cuts would leave none of its 300 steps"),
    ({("a", "e1"): [(0, 10)], ("z", "e9"): [(0, 10)]}, "z/e9: not in the catalog"),
])
def test_bad_trims_cut_nothing(cat, cuts, message):
    cat.cut_steps({("a", "e0"): [(200, None)]}, "tail")
    with pytest.raises(EditError, match=f"nothing cut; .*{message}"):
        cat.cut_steps(cuts, "bad")
    assert cat.rows("SELECT episode_id, start_step, end_step FROM episode_cuts") == [
        {"episode_id": "e0", "start_step": 200, "end_step": 300}]
    assert cat.uncut([("a", "e0")], "a/e0") == 1 and cat.rows("SELECT * FROM episode_cuts") == []


def test_relabel_and_reassign_keep_what_they_replaced(cat):
    keys = cat.episode_keys(episodes=["a/e0", "a/e1"])
    assert cat.relabel_prompts(keys, "pick up the red cube", "a/e0 a/e1") == 2
    assert cat.relabel_subtasks(keys, "grasp", "grasp cube", "a/e0 a/e1") == 2
    assert cat.reassign_operator(keys, "op-9", "a/e0 a/e1") == 2
    rows = {r["episode_id"]: r for r in cat.select_episodes(datasets=["a"])}
    assert rows["e0"]["prompt"] == "pick up the red cube" and rows["e2"]["prompt"] == "pick it"
    assert rows["e1"]["subtasks"] == ((0, 100, "reach"), (100, 300, "grasp cube"))
    assert rows["e1"]["operator_id"] == "op-9"
    assert rows["e2"]["subtasks"][1][2] == "grasp"
    before = cat.rows("SELECT details FROM edits WHERE kind = 'reassign-operator'")[0]["details"]
    assert '"before": {"a/e0": "op-0", "a/e1": "op-1"}' in before
    with pytest.raises(EditError, match="no subtask labelled 'lift' in the 2 episodes"):
        cat.relabel_subtasks(keys, "lift", "raise", "x")
    assert {"operator_id": "op-9"} in cat.rows("SELECT operator_id FROM operators")


def test_split_and_merge_datasets(cat):
    cat.cut_steps({("a", "e0"): [(0, 10)]}, "a/e0")
    cat.record_quality("a", "e0", {"frozen_steps": 0, "frozen_camera": None, "out_of_range": 0, "max_joint_speed": 1.0,
                                   "speed_spikes": 0, "gripper_min": 0.0, "gripper_max": 1.0, "idle_fraction": 0.0,
                                   "flags": []})
    assert cat.move_episodes(cat.episode_keys("dataset = 'a' AND operator_id = 'op-0'"), "a-op0", "split") == 2
    assert cat.rows("SELECT dataset FROM episode_cuts") == cat.rows("SELECT dataset FROM episode_quality") == [
        {"dataset": "a-op0"}]  # its cuts and checks went with it
    with pytest.raises(EditError, match="in 'a-op0' already"):
        cat.move_episodes([("a-op0", "e0")], "a-op0", "again")
    assert cat.rows("SELECT dataset, count(*) AS n FROM episodes GROUP BY ALL ORDER BY ALL") == [
        {"dataset": "a", "n": 1}, {"dataset": "a-op0", "n": 2}, {"dataset": "b", "n": 1}]
    assert cat.rows("SELECT count(*) AS n FROM subtasks WHERE dataset = 'a-op0'") == [{"n": 4}]
    assert cat.dataset("a-op0")["format"] == "recorder"
    assert cat.merge_datasets(["a", "b"], "ab") == 2
    assert [r["dataset"] for r in cat.select_episodes()] == ["a-op0", "a-op0", "ab", "ab"]
    assert [k for k, _ in log(cat)] == ["cut", "split", "merge"]


def test_merges_that_would_mix_rates_or_repeat_ids_are_refused(cat):
    cat.ensure_dataset("c", "recorder", "file:///c")
    cat.record_ingested(EpisodeRow("c", "e0", "pick", "op-0", "p", None, 1.0, 30, "file:///c/e0", "recorder"))
    with pytest.raises(EditError, match="episode ids would repeat in 'ac': e0"):
        cat.merge_datasets(["a", "c"], "ac")
    with cat.writer() as con:
        con.execute("UPDATE datasets SET fps = 50 WHERE name = 'b'")
    with pytest.raises(EditError, match="frame rates or format options .* cannot share 'ab' .*b: recorder at 50 fps"):
        cat.merge_datasets(["a", "b"], "ab")
    with pytest.raises(EditError, match="no dataset 'zz'"):
        cat.merge_datasets(["a", "zz"], "az")
    assert log(cat) == [] and {r["dataset"] for r in cat.episodes()} == {"a", "b", "c"}


def test_a_runs_selection_survives_later_edits(cat):
    cat.cut_steps({("a", "e1"): [(100, 130)]}, "a/e1")
    data = {"train": cat.select_episodes(split="train")[::-1], "val": []}  # in the order the run listed them
    cat.record_run_episodes("run-1", data)
    cat.drop_episodes([("a", "e0")], "bad", "a/e0")
    cat.relabel_prompts([("a", "e1")], "other", "a/e1")
    cat.uncut([("a", "e1")], "a/e1")
    cat.cut_steps({("a", "e2"): [(0, 10)]}, "a/e2")
    cat.record_run_episodes("run-1", {"train": cat.select_episodes(split="train")})  # a resume keeps the first
    fields = ("episode_id", "prompt", "subtasks", "start", "stop")
    kept = cat.run_episodes("run-1")
    assert [{k: r[k] for k in fields} for r in kept["train"]] == [
        {k: r.get(k, {"start": 0}.get(k)) for k in fields} for r in data["train"]]
    assert [(r["episode_id"], r["start"], r["stop"]) for r in kept["train"] if r["episode_id"] == "e1"] == [
        ("e1", 130, 300), ("e1", 0, 100)]
    with pytest.raises(EditError, match="no recorded selection of run 'run-2'"):
        cat.run_episodes("run-2")


def test_active_window_finds_idle_heads_and_tails():
    actions = np.zeros((100, 14))
    actions[30:80, 2] = np.linspace(0, 0.5, 50)
    actions[80:, 2] = 0.5
    assert active_window(actions, 0.01, margin=0) == (31, 79)  # step 79 is already at the final 0.5
    assert active_window(actions, 0.01, margin=5) == (26, 84)
    assert active_window(np.zeros((50, 14))) == (0, 0)
    moves_back = np.zeros((10, 14))  # away from the start once, and every step still near the end
    moves_back[3, 0], moves_back[-1, 0] = 0.017, 0.008
    assert active_window(moves_back, 0.01, margin=0) == (3, 4)


def test_reingest_keeps_curation_and_a_moved_source_stays_moved(cat):
    cat.drop_episodes([("a", "e0")], "bad", "a/e0")
    cat.relabel_prompts([("a", "e0")], "other", "a/e0")
    cat.relabel_subtasks([("a", "e0")], "grasp", "grip", "a/e0")
    cat.cut_steps({("a", "e0"): [(0, 10), (290, None)]}, "a/e0")
    cat.record_failed("a", "e0", "file:///a/e0", "recorder", "quality", "e0: the cache went bad")
    cat.record_ingested(EpisodeRow("a", "e0", "pick", "op-0", "pick it", None, 9.5, 295, "file:///a/e0", "recorder",
                                   SUBTASKS))  # read again, now 295 steps long
    row = cat.rows("SELECT status, prompt, dropped, drop_reason FROM episodes WHERE episode_id = 'e0'")[0]
    assert row == {"status": "ingested", "prompt": "other", "dropped": True, "drop_reason": "bad"}
    assert cat.rows("SELECT label FROM subtasks WHERE episode_id = 'e0' ORDER BY start_step") == [
        {"label": "reach"}, {"label": "grip"}]
    assert cat.rows("SELECT start_step, end_step FROM episode_cuts") == [{"start_step": 0, "end_step": 10}]
    cat.move_episodes([("a", "e1")], "z", "a/e1")
    assert cat.ingested_sources("a", ["file:///a/e1", "file:///a/e2", "file:///nowhere"]) == {
        "file:///a/e1": ("z", "indexed"), "file:///a/e2": ("a", "indexed")}
    assert cat.ingested_sources("z", ["file:///a/e1"]) == {}  # the same source may go into another dataset


def test_flags_list_episodes_without_a_task(cat):
    cat.record_ingested(EpisodeRow("a", "e9", None, None, None, None, 1.0, 30, "file:///a/e9", "recorder"))
    cat.record_encoded("a", "e9", "/cache/a/e9", 10, "train")
    cat.record_indexed("a", ["e9"])
    cat.record_quality("a", "e9", {"frozen_steps": 9, "frozen_camera": "top", "out_of_range": 0, "max_joint_speed": 1.0,
                                   "speed_spikes": 0, "gripper_min": 0.0, "gripper_max": 1.0, "idle_fraction": 0.0,
                                   "flags": ["frozen camera"]})
    assert cat.rows("SELECT flags FROM episode_flags WHERE episode_id = 'e9'") == [{"flags": ["frozen camera"]}]


@pytest.mark.usefixtures("prefect_harness")
def test_cli_edits_on_a_prepared_dataset(workspace, tmp_path, monkeypatch):
    from abc_core import layout
    from abc_core.formats import recorder, synthetic
    from abc_core.video.cache import CacheEpisode
    from flows.prepare_data import prepare_data

    monkeypatch.setenv("ABC_USER", "curator")
    synthetic.write_dataset(tmp_path / "raw", episodes=3, seconds=1.0, size=(64, 48))
    states, actions, subtasks = synthetic.trajectory(40, np.random.default_rng(5))
    actions[:12] = actions[12]  # an idle head and tail: the operator waits, moves, then stops
    actions[-9:] = actions[-10]
    recorder.write_episode(tmp_path / "raw", episode_id="idle01", task="pick_cube", prompt="pick", states=states,
                           actions=actions, frames=synthetic.draw(states, (64, 48), (200, 40, 40)),
                           operator_id="op-0", subtasks=subtasks)
    prepare_data([str(tmp_path / "raw")], "recorder", "demo", val_fraction=0.0, image_size=96)
    catalog = Catalog(workspace.catalog_path)
    trimmed = runner.invoke(app, ["data", "trim", "--idle", "--where", "dataset = 'demo'"])
    assert trimmed.exit_code == 0, trimmed.output
    cuts = catalog.rows("SELECT episode_id, start_step, end_step FROM episode_cuts ORDER BY ALL")
    for row in catalog.rows("SELECT episode_id, cache_uri, num_steps FROM episodes"):
        start, stop = active_window(CacheEpisode(row["cache_uri"]).states_actions()[:, layout.DIM:])
        assert kept_windows(row["num_steps"], [(c["start_step"], c["end_step"]) for c in cuts
                                               if c["episode_id"] == row["episode_id"]]) == [(start, stop)]
    idle = [(c["start_step"], c["end_step"]) for c in cuts if c["episode_id"] == "idle01"]
    assert idle == [(0, 8), (35, 40)]  # 13 idle steps and 10, less the 5-step margins
    again = runner.invoke(app, ["data", "trim", "--idle", "--where", "dataset = 'demo'"])
    assert again.exit_code == 0 and f"{len({c['episode_id'] for c in cuts})} episodes have cuts already" in again.output
    overlap = runner.invoke(app, ["data", "trim", "--episode", "demo/idle01", "--ranges", "0:3"])
    assert overlap.exit_code == 2 and "nothing cut" in overlap.output and "overlap the cut 0:" in overlap.output
    unknown = runner.invoke(app, ["data", "drop", "--episode", "demo/nope", "--reason", "x"])
    assert unknown.exit_code == 2 and "no episode demo/nope in the catalog" in unknown.output
    first = catalog.rows("SELECT min(episode_id) AS e FROM episodes")[0]["e"]
    dropped = runner.invoke(app, ["data", "drop", "--where", f"episode_id = '{first}'", "--reason", "dup"])
    assert dropped.exit_code == 0 and "dropped 1 episodes" in dropped.output
    relabel = runner.invoke(app, ["data", "relabel", "--where", "dataset = 'demo'", "--prompt", "pick the cube"])
    assert relabel.exit_code == 0 and "relabelled 4 episodes" in relabel.output
    split = runner.invoke(app, ["data", "split", "demo", "--where", "episode_id = 'idle01'", "--into", "idle"])
    assert split.exit_code == 0 and "moved 1 episodes to idle" in split.output
    bad_id = runner.invoke(app, ["data", "merge", "demo", "idle", "--into", "../x"])
    assert bad_id.exit_code == 2 and "dataset" in bad_id.output
    rows = catalog.select_episodes()
    assert {r["dataset"] for r in rows} == {"demo", "idle"} and {r["prompt"] for r in rows} == {"pick the cube"}
    assert first not in {r["episode_id"] for r in rows}
    assert [r["kind"] for r in catalog.rows("SELECT kind FROM edits ORDER BY edit_id")] == [
        "cut", "drop", "relabel-prompt", "split"]
    prepare_data([str(tmp_path / "raw")], "recorder", "demo", val_fraction=0.0, image_size=96)  # a rerun
    assert catalog.rows("SELECT dataset FROM episodes WHERE episode_id = 'idle01'") == [{"dataset": "idle"}]
