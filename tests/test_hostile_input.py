"""Hostile and broken input: one identifier rule for every id that becomes a path part (a hostile episode id fails
its episode, escaped, and nothing outside the workspace is renamed or deleted), and every broken episode fails
alone, with its reason and its file."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from abc_core.episode import IdentifierError, check_id
from abc_core.formats import synthetic
from abc_core.workspace import Workspace
from catalog import Catalog


@pytest.mark.parametrize("value", ["0042", "bottles-bottles1-seed00000", "3f2a9c1e-77aa-4f0b-9d2e-1c2b3a4d5e6f",
                                   "dagger-r1-1a2b3c4d", "run_7.b", "A" * 128])
def test_ids_within_the_rule(value):
    assert check_id("episode id", value) == value


@pytest.mark.parametrize("value", ["", ".", "..", "../x", "a/b", "a\\b", ".hidden", "-rf", "_x", "a b", "a\nb",
                                   "x\x1b[31m", "a\x00b", "é", "A" * 129, 42, None])
def test_ids_outside_the_rule_are_refused_and_shown_escaped(value):
    with pytest.raises(IdentifierError) as refused:
        check_id("dataset", value)
    message = str(refused.value)
    assert message.startswith(f"dataset {ascii(value)}: expected a letter or digit")
    assert message.isascii() and "\n" not in message and "\x1b" not in message


def test_workspace_paths_stay_inside_the_workspace(tmp_path):
    ws = Workspace(tmp_path / "home")
    assert ws.episode_cache("d", "train", "0001") == ws.cache_dir / "d" / "train" / "episode_0001"
    for call in (lambda: ws.episode_cache("d", "train", "x/../../../../../victim"),
                 lambda: ws.dataset_cache(".."), lambda: ws.run_dir("../../etc"),
                 lambda: ws.episode_cache("d", "../..", "0001")):
        with pytest.raises(IdentifierError):
            call()
    with pytest.raises(ValueError, match="outside the workspace"):
        ws.inside(ws.cache_dir / ".." / ".." / "elsewhere")
    linked = tmp_path / "big-disk"
    linked.mkdir()
    (tmp_path / "home").mkdir()
    ws.cache_dir.symlink_to(linked)  # a cache folder linked to another disk is still the workspace's
    assert ws.inside(ws.dataset_cache("d")) == ws.cache_dir / "d"


@pytest.mark.usefixtures("prefect_harness")
def test_an_episode_id_that_walks_out_of_the_workspace_fails_and_touches_nothing_outside(workspace, tmp_path):
    from flows.prepare_data import prepare_data

    folders = synthetic.write_dataset(tmp_path / "raw", episodes=2, seconds=1.0, size=(64, 48), seed=3)
    victim = workspace.root.parent / "victim"  # where five ".." lead from a cache episode folder
    victim.mkdir()
    (victim / "keep.txt").write_text("mine")
    hostile = "x/" + "../" * 5 + victim.name
    meta = json.loads((folders[1] / "episode.json").read_text())
    good_id = json.loads((folders[0] / "episode.json").read_text())["episode_id"]
    (folders[1] / "episode.json").write_text(json.dumps({**meta, "episode_id": hostile}))

    prepare_data([str(tmp_path / "raw")], "recorder", "raw", val_fraction=0.0)
    assert [p.name for p in victim.iterdir()] == ["keep.txt"] and (victim / "keep.txt").read_text() == "mine"
    rows = {r["status"]: r for r in Catalog(workspace.catalog_path).episodes("raw")}
    assert set(rows) == {"indexed", "failed"} and rows["indexed"]["episode_id"] == good_id
    failed = rows["failed"]
    assert failed["failed_stage"] == "ingest" and ascii(hostile) in failed["error"]
    assert "expected a letter or digit" in failed["error"] and str(folders[1]) in failed["error"]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.usefixtures("prefect_harness")
def test_episodes_linked_from_outside_the_source_root_are_read_where_they_are_and_never_written(workspace, tmp_path):
    """The decision: a symbolic link under a source root is followed, as the user laid it out (a dataset put
    together from several disks; the Hugging Face cache, whose snapshot files all link to its blob store), and
    the catalog records where the data really is. Nothing is ever written, moved or deleted through a link: the
    folders outside are byte for byte as they were, after a run and a rerun."""
    from abc_mcap_builder import McapEpisode, write_episode
    from lerobot_builder import write_lerobot_v3
    from test_lerobot import make_episodes

    from flows.prepare_data import prepare_data

    outside, roots = tmp_path / "elsewhere", {f: tmp_path / f for f in ("recorder", "abc-mcap", "lerobot")}
    real = synthetic.write_dataset(outside / "rec", episodes=1, seconds=1.0, size=(64, 48), seed=4)[0]
    roots["recorder"].mkdir()
    (roots["recorder"] / real.name).symlink_to(real, target_is_directory=True)
    mcap = write_episode(outside / "mcap", McapEpisode(episode_id="linked-0001")).parent
    (roots["abc-mcap"] / mcap.parent.name).mkdir(parents=True)
    (roots["abc-mcap"] / mcap.parent.name / mcap.name).symlink_to(mcap, target_is_directory=True)
    write_lerobot_v3(roots["lerobot"], make_episodes())
    blobs = outside / "blobs"
    blobs.mkdir()
    for video in roots["lerobot"].glob("videos/**/*.mp4"):  # the hub cache's layout: every file a link to a blob
        blob = blobs / f"{len(list(blobs.iterdir()))}.mp4"
        video.rename(blob)
        video.symlink_to(blob)
    before = _snapshot(outside)

    for _ in range(2):  # a run, then a rerun
        for fmt, root in roots.items():
            prepare_data([str(root)], fmt, fmt, val_fraction=0.0)
    assert _snapshot(outside) == before and not any(p.name.startswith(".tmp") for p in outside.rglob("*"))
    catalog = Catalog(workspace.catalog_path)
    rows = {fmt: catalog.episodes(fmt) for fmt in roots}
    assert all(r["status"] == "indexed" for rs in rows.values() for r in rs) and all(rows.values())
    assert [r["source_uri"] for r in rows["recorder"]] == [real.resolve().as_uri()]
    assert [r["source_uri"] for r in rows["abc-mcap"]] == [(mcap / "episode.mcap").resolve().as_uri()]
    assert len(rows["lerobot"]) == len(make_episodes())


@pytest.mark.usefixtures("prefect_harness")
def test_each_broken_episode_json_fails_its_own_episode_with_the_reason_and_the_rest_go_on(workspace, tmp_path):
    from flows.prepare_data import prepare_data

    folders = synthetic.write_dataset(tmp_path / "raw", episodes=6, seconds=1.0, size=(64, 48), seed=4)
    (folders[5] / "top.mp4").rename(tmp_path / "elsewhere.mp4")  # a camera file named by a path out of its folder
    ids = [json.loads((f / "episode.json").read_text())["episode_id"] for f in folders]

    def edit(folder, change):
        meta = json.loads((folder / "episode.json").read_text())
        change(meta)
        (folder / "episode.json").write_text(json.dumps(meta))

    edit(folders[1], lambda m: m.pop("task"))
    edit(folders[2], lambda m: m.update(collected_at="yesterday"))
    edit(folders[3], lambda m: m.update(subtasks=[{"start_step": "x", "end_step": 5, "label": "grasp"}]))
    outside = tmp_path / "elsewhere.mp4"
    edit(folders[5], lambda m: m.update(cameras={**{r: f"{r}.mp4" for r in ("left", "right")}, "top": str(outside)}))
    camera = next(folders[4].glob("*.mp4"))
    camera.write_bytes(b"not an mp4 at all")

    prepare_data([str(tmp_path / "raw")], "recorder", "raw", val_fraction=0.0)
    rows = {r["episode_id"]: r for r in Catalog(workspace.catalog_path).episodes("raw")}
    assert rows[ids[0]]["status"] == "indexed"
    reasons = {i: rows[i]["error"] for i in ids[1:]}
    assert all(rows[i]["status"] == "failed" and rows[i]["failed_stage"] == "ingest" for i in ids[1:])
    assert "no 'task'" in reasons[ids[1]] and "yesterday" in reasons[ids[2]] and "'x'" in reasons[ids[3]]
    assert all(f"episode_{i}" in reasons[i] and str(folders[k + 1]) in reasons[i] for k, i in enumerate(ids[1:]))
    assert "cannot decode a camera video" in reasons[ids[4]] and camera.name in reasons[ids[4]]
    assert ascii(str(tmp_path / "elsewhere.mp4")) in reasons[ids[5]] and "expected a file name" in reasons[ids[5]]


@pytest.mark.usefixtures("prefect_harness")
def test_prepare_data_exit_codes_say_whether_everything_some_or_nothing_was_done(workspace, tmp_path):
    from typer.testing import CliRunner

    from abc_cli.main import app
    from abc_cli.output import EXIT_NOTHING_DONE, EXIT_SOME_FAILED

    runner = CliRunner()
    folders = synthetic.write_dataset(tmp_path / "raw", episodes=2, seconds=1.0, size=(64, 48), seed=5)
    args = ["prepare-data", str(tmp_path / "raw"), "--format", "recorder", "--dataset", "raw"]
    assert runner.invoke(app, args).exit_code == 0
    meta = json.loads((folders[1] / "episode.json").read_text())
    (folders[1] / "episode.json").write_text(json.dumps({**meta, "episode_id": "../x"}))
    some = runner.invoke(app, [*args[:-1], "raw2"])
    assert some.exit_code == EXIT_SOME_FAILED and "failed episodes: 1" in some.output, some.output
    for folder in folders:  # now every episode of a third dataset is broken
        (folder / "episode.json").write_text("{not json")
    nothing = runner.invoke(app, [*args[:-1], "raw3"])
    assert nothing.exit_code == EXIT_NOTHING_DONE and "raw3: no usable episode (2 failed" in nothing.output


@pytest.mark.usefixtures("prefect_harness")
def test_each_stage_command_exits_by_what_it_could_do(workspace, tmp_path):
    """ingest, reencode and index exit 0 (all done), 3 (some of their episodes failed) or 4 (none came through, or
    none to take), and a stage that did nothing leaves its flow run failed."""
    from typer.testing import CliRunner

    from abc_cli.main import app
    from abc_cli.output import EXIT_NOTHING_DONE, EXIT_SOME_FAILED
    from flows.index import index
    from flows.outcome import NothingDone

    runner = CliRunner()
    (tmp_path / "empty").mkdir()
    empty = runner.invoke(app, ["ingest", str(tmp_path / "empty"), "--format", "recorder", "--dataset", "e"])
    assert empty.exit_code == EXIT_NOTHING_DONE and "no recorder episodes found" in empty.output, empty.output
    (tmp_path / "not-lerobot" / "data").mkdir(parents=True)
    refused = runner.invoke(app, ["ingest", str(tmp_path / "not-lerobot"), "--format", "lerobot", "--dataset", "l"])
    assert refused.exit_code == 2 and "missing meta/info.json" in refused.output
    assert Catalog(workspace.catalog_path).datasets() == []  # nothing recorded for either
    folders = synthetic.write_dataset(tmp_path / "raw", episodes=3, seconds=1.0, size=(64, 48), seed=6)
    (folders[0] / "episode.json").write_text("{not json")
    ingest = runner.invoke(app, ["ingest", str(tmp_path / "raw"), "--format", "recorder", "--dataset", "raw"])
    assert ingest.exit_code == EXIT_SOME_FAILED and "failed episodes: 1" in ingest.output, ingest.output
    again = runner.invoke(app, ["ingest", str(tmp_path / "raw"), "--format", "recorder", "--dataset", "raw"])
    assert again.exit_code == EXIT_SOME_FAILED  # the broken one is tried again (and fails again); two are kept
    (folders[1] / "top.mp4").write_bytes(b"")  # a camera file emptied after ingest
    reencode = runner.invoke(app, ["reencode", "--dataset", "raw"])
    assert reencode.exit_code == EXIT_SOME_FAILED and "failed episodes: 1" in reencode.output, reencode.output
    encoded = [r for r in Catalog(workspace.catalog_path).episodes("raw") if r["status"] == "encoded"]
    assert len(encoded) == 1
    bin_file = Path(encoded[0]["cache_uri"]) / "states_actions.bin"
    bin_file.write_bytes(bin_file.read_bytes()[:100])  # the only encoded episode's cache, cut short
    nothing = runner.invoke(app, ["index", "--dataset", "raw"])
    assert nothing.exit_code == EXIT_NOTHING_DONE and "all 1 episodes failed to index" in nothing.output
    with pytest.raises(NothingDone, match="failed to index"):  # the flow itself fails (its rerun retries it)
        index("raw")


def test_stale_temporaries_are_removed_and_young_ones_kept(tmp_path):
    import os

    from abc_core.workspace import STALE_AFTER_S, remove_stale_temps

    split = tmp_path / "cache" / "d" / "train"
    (split / "episode_0001").mkdir(parents=True)
    stale = [split / ".tmp-episode_0002-1a2b3c4d", split / ".old-episode_0001-5e6f7a8b"]
    for folder in stale:
        folder.mkdir()
        (folder / "part.mp4").write_bytes(b"half an episode")
    young = split / ".tmp-episode_0003-9c0d1e2f"  # another run's write, still going
    young.mkdir()
    an_hour_ago = os.path.getmtime(young) - STALE_AFTER_S - 1
    for path in (*stale, split / "episode_0001"):
        os.utime(path, (an_hour_ago, an_hour_ago))
    assert sorted(remove_stale_temps([split, tmp_path / "nowhere"])) == sorted(stale)
    assert sorted(p.name for p in split.iterdir()) == [young.name, "episode_0001"]


@pytest.mark.usefixtures("prefect_harness")
def test_reencode_clears_what_a_killed_run_left_in_the_cache(workspace, tmp_path):
    import os

    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "raw", episodes=1, seconds=1.0, size=(64, 48), seed=6)
    left = workspace.dataset_cache("raw") / "train" / ".tmp-episode_0000-deadbeef"
    left.mkdir(parents=True)
    os.utime(left, (0, 0))
    prepare_data([str(tmp_path / "raw")], "recorder", "raw", val_fraction=0.0)
    assert not left.exists()


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True  # exited, not yet reaped by its (dead) parent's reaper
        except OSError:
            return True
        time.sleep(0.2)
    return False


def _ends(process: subprocess.Popen, within: float, log: Path) -> None:
    """The process exits within `within` seconds; else its threads' stacks (faulthandler, on SIGABRT) and the end
    of its log are the failure's message."""
    try:
        process.wait(timeout=within)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)
        time.sleep(3)
        os.killpg(process.pid, signal.SIGKILL)
        pytest.fail(f"still running {within} s on: {log.read_text(errors='replace')[-6000:]}")


def test_the_temporary_server_outlives_the_thread_that_started_it(tmp_path):
    """Prefect starts its temporary server from whichever thread first needs the API; a parent-death signal goes
    with the thread that forked the child. Started from a thread that then ends, the server is still up."""
    script = ("import threading, time, httpx, flows\n"
              "from prefect.server.api.server import SubprocessASGIServer\n"
              "server = SubprocessASGIServer()\n"
              "starter = threading.Thread(target=server.start)\n"
              "starter.start(); starter.join(); time.sleep(2)\n"
              "print('health', httpx.get(server.api_url + '/health').status_code, flush=True)\n")
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"} | {"PREFECT_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=240)
    assert "health 200" in out.stdout, out.stderr[-3000:]


@pytest.mark.usefixtures("prefect_harness")
def test_a_signal_ends_training_within_seconds_and_takes_the_temporary_server_with_it(workspace, tmp_path):
    """SIGTERM to `abc train`'s process group (what Ctrl-C, systemd or `kill -- -PGID` send): the run reports
    itself crashed to Prefect, the command exits within seconds and its temporary server is gone. SIGKILL to the
    command alone: its server goes with it, no orphan."""
    from flows.prepare_data import prepare_data

    synthetic.write_dataset(tmp_path / "raw", episodes=2, seconds=1.0, size=(64, 48), seed=8)
    prepare_data([str(tmp_path / "raw")], "recorder", "raw", val_fraction=0.0)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(ABC_HOME=str(workspace.root), PREFECT_HOME=str(tmp_path / "prefect"), PYTHONFAULTHANDLER="1")
    command = [str(Path(sys.executable).parent / "abc"), "train", "-d", "raw", "--steps", "100000", "--threads", "1",
               "--eval-every", "100000", "--checkpoint-every", "100000"]

    def start() -> tuple[subprocess.Popen, int]:
        log = tmp_path / "train.log"
        process = subprocess.Popen(command, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                                   start_new_session=True)
        deadline = time.monotonic() + 240
        while "train pretrain-" not in log.read_text(errors="replace"):  # training has started
            assert process.poll() is None and time.monotonic() < deadline, log.read_text(errors="replace")[-3000:]
            time.sleep(0.5)
        servers = [p for p in _children(process.pid) if b"uvicorn" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(servers) == 1
        return process, servers[0]

    process, server = start()
    sent = time.monotonic()
    os.killpg(process.pid, signal.SIGTERM)
    _ends(process, 120, tmp_path / "train.log")
    assert time.monotonic() - sent < 20 and _gone(server, 10)
    states = sqlite3.connect(tmp_path / "prefect" / "prefect.db").execute(
        "SELECT state_type FROM flow_run WHERE name IS NOT NULL").fetchall()
    assert ("CRASHED",) in states and ("RUNNING",) not in states

    process, server = start()
    process.kill()
    process.wait(timeout=30)
    assert _gone(server, 15)


@pytest.mark.parametrize("uuid", ["../../victim", "a\x00b", "а" + "bc",  # a Cyrillic 'а' that looks Latin
                                  "x" * 129, "\x1b[2Jwiped"])
def test_an_abc_mcap_session_uuid_outside_the_rule_fails_its_episode_escaped(tmp_path, uuid):
    from abc_mcap_builder import McapEpisode, write_episode

    from abc_core.episode import EpisodeError
    from abc_core.formats import abc_mcap
    from abc_core.formats.source import source_uri

    path = write_episode(tmp_path, McapEpisode(episode_id="fine-0001", metadata={"session-uuid": uuid}))
    with pytest.raises(EpisodeError) as failed:
        abc_mcap.read(source_uri(path))
    message = str(failed.value)
    assert ascii(uuid) in message and "expected a letter or digit" in message and str(path) in message
    assert message.isascii() and "\x00" not in message and "\x1b" not in message


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_lerobot_zero_length_video_and_a_huge_length_claim_fail_their_episodes(tmp_path, version):
    from lerobot_builder import write_lerobot_v3, write_lerobot_v21
    from test_lerobot import make_episodes

    from abc_core.episode import EpisodeError
    from abc_core.formats import lerobot
    from abc_core.formats.source import source_uri

    root = tmp_path / "lr"
    (write_lerobot_v3 if version == "v3.0" else write_lerobot_v21)(root, make_episodes())
    if version == "v2.1":  # episode 0 claims 10^12 frames
        lines = (root / "meta/episodes.jsonl").read_text().splitlines()
        lines[0] = json.dumps({**json.loads(lines[0]), "length": 10**12})
        (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
        with pytest.raises(EpisodeError, match="its metadata says length 1000000000000"):
            lerobot.read(source_uri(root, episode_index=0))
    video = sorted(root.glob("videos/**/*.mp4"))[-1]
    video.write_bytes(b"")
    failed = []
    for index in range(1 if version == "v2.1" else 0, 3):
        try:
            lerobot.read(source_uri(root, episode_index=index))
        except EpisodeError as e:
            failed.append((index, e))
    assert failed and all("cannot read video" in str(e) and str(video) in str(e) for _, e in failed)


def test_a_zero_length_recorder_camera_fails_its_episode(tmp_path):
    from abc_core.episode import EpisodeError
    from abc_core.formats import recorder
    from abc_core.formats.source import source_uri

    folder = synthetic.write_dataset(tmp_path / "raw", episodes=1, seconds=1.0, size=(64, 48), seed=1)[0]
    (folder / "top.mp4").write_bytes(b"")
    with pytest.raises(EpisodeError, match="cannot decode a camera video.*top.mp4"):
        recorder.read(source_uri(folder))


def test_a_recorder_file_that_is_a_fifo_fails_its_episode_instead_of_blocking(tmp_path):
    from abc_core.episode import EpisodeError
    from abc_core.formats import recorder
    from abc_core.formats.source import source_uri

    folder = synthetic.write_dataset(tmp_path / "raw", episodes=1, seconds=1.0, size=(64, 48), seed=1)[0]
    (folder / "states.npy").unlink()
    os.mkfifo(folder / "states.npy")  # opening it for reading would wait for a writer forever
    with pytest.raises(EpisodeError, match="states.npy is not a regular file"):
        recorder.read(source_uri(folder))


def test_mcap_and_lerobot_files_that_are_fifos_fail_their_episodes_instead_of_blocking(tmp_path):
    from abc_mcap_builder import McapEpisode, write_episode
    from lerobot_builder import write_lerobot_v3
    from test_lerobot import make_episodes

    from abc_core.episode import EpisodeError
    from abc_core.formats import abc_mcap, lerobot
    from abc_core.formats.source import source_uri

    def fifo(path: Path) -> Path:
        path.unlink()
        os.mkfifo(path)  # opening it for reading would wait for a writer forever
        return path

    mcap = fifo(write_episode(tmp_path / "mcap", McapEpisode(episode_id="fifo-0001")))
    with pytest.raises(EpisodeError, match="MCAP file is not a regular file") as failed:
        abc_mcap.read(source_uri(mcap))
    assert str(mcap) in str(failed.value)
    root = tmp_path / "lr"
    write_lerobot_v3(root, make_episodes())
    video = fifo(sorted(root.glob("videos/**/*.mp4"))[0])
    with pytest.raises(EpisodeError, match=r"video file videos/.* is not a regular file"):
        lerobot.read(source_uri(root, episode_index=0))
    data = fifo(sorted(root.glob("data/**/*.parquet"))[0])
    with pytest.raises(EpisodeError, match=r"data file data/.* is not a regular file") as failed:
        lerobot.read(source_uri(root, episode_index=0))
    assert str(data) in str(failed.value) and video.exists()
