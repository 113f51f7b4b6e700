"""The training loop on real cache episodes: checkpoints in the catalog, offline metrics, exact resume after a
SIGKILL, DDP through torchrun with gloo, finetuning lineage."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from scipy.spatial.transform import Rotation

from abc_core.data.dataset import EpisodeRef
from abc_core.data.norm import compute_norm_stats
from abc_core.eval.sim import checkpoint_policy
from abc_core.formats import recorder, synthetic
from abc_core.formats.source import source_uri
from abc_core.models.dit import HeadConfig
from abc_core.models.policy import PolicyConfig
from abc_core.models.vit import ViTConfig
from abc_core.train import TrainConfig, TrainJob, load_checkpoint, train
from abc_core.video.cache import CacheEpisode, write_episode
from catalog import Catalog

MICRO = PolicyConfig(vision=ViTConfig(image_size=32, patch=16, width=32, depth=1, heads=2), head=HeadConfig(32, 1, 2),
                     text_dim=32, max_prefix=3)


def make_cache(root, environment: bool = False, poses: bool = False):
    """Three synthetic episodes re-encoded into training-cache episodes under `root`, and their norm stats; with
    `environment`, each records a 3-wide environment state; with `poses`, a simulator's 7-wide one (an object's
    position and unit quaternion)."""
    folders = synthetic.write_dataset(root / "raw", episodes=3, seconds=1.2, size=(64, 48), seed=4)
    refs = []
    for i, folder in enumerate(folders):
        episode = recorder.read(source_uri(folder))
        if environment or poses:
            state = episode.states[:, :3] + i
            if poses:
                state = np.concatenate([state, Rotation.from_rotvec(episode.states[:, 3:6]).as_quat(
                    scalar_first=True)], 1)
            episode = replace(episode, environment_state=state)
        dest = write_episode(episode, root / "cache" / "train" / f"episode_{episode.episode_id}", image_size=32)
        refs.append(EpisodeRef(str(dest), "synth" if i < 2 else "other", episode.episode_id, episode.num_steps,
                               episode.prompt, episode.operator_id, tuple((s.start_step, s.end_step, s.label)
                                                                           for s in episode.subtasks)))
    norm = compute_norm_stats(CacheEpisode(r.cache_uri).states_actions() for r in refs)
    path = root / "norm_stats.json"
    path.write_text(json.dumps(norm.to_json()))
    return refs, path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("train-data"))


def job(tmp_path, cache, name="run", **train):
    refs, norm = cache
    config = TrainConfig(**{"steps": 6, "batch_size": 4, "lr": 1e-4, "warmup_steps": 2, "schedule": "constant",
                            "freeze_text": False, "eval_every": 3, "checkpoint_every": 3, "keep_best": 1,
                            "val_batches": 1, "log_every": 1, "augment": True, **train})
    return TrainJob(run_id=name, run_dir=str(tmp_path / name), policy=MICRO, train=config, train_episodes=refs,
                    val_episodes=refs[2:], norm_stats=str(norm))


def recorded(tmp_path):
    """The catalog a test's runs record into."""
    return Catalog(tmp_path / "catalog.duckdb")


def weights(run_dir, step, name="model.safetensors"):
    return load_file(str(run_dir / "checkpoints" / f"step_{step:07d}" / name))


def test_a_run_records_checkpoints_metrics_and_curves(tmp_path, cache):
    summary = train(job(tmp_path, cache), progress=False, recorder=recorded(tmp_path))
    run_dir = tmp_path / "run"
    assert summary["step"] == 6 and summary["last"] == "run/step_0000006"
    catalog = Catalog(tmp_path / "catalog.duckdb")
    rows = catalog.rows("SELECT step, preset, conditioning, path, metrics FROM checkpoints ORDER BY step")
    assert [r["step"] for r in rows] == [3, 6]
    kept = [r for r in rows if r["path"]]
    assert 1 <= len(kept) <= 2 and any(r["step"] == 6 for r in kept)  # best 1 by val action error + the newest
    assert {"train_loss", "val_loss", "val_action_error"} <= json.loads(rows[1]["metrics"]).keys()
    names = {r["name"] for r in catalog.rows("SELECT DISTINCT name FROM train_metrics")}
    assert {"train_loss", "val_loss", "val_action_error", "lr", "grad_norm"} <= names
    lrs = [r["value"] for r in catalog.rows("SELECT value FROM train_metrics WHERE name = 'lr' ORDER BY step")]
    assert lrs[0] == pytest.approx(1e-4) and lrs[-1] == pytest.approx(1e-4)  # warmup of 2 steps, then constant
    assert catalog.rows("SELECT status FROM runs")[0]["status"] == "finished"
    assert (run_dir / "loss_curves.png").stat().st_size > 5000
    assert any((run_dir / "tensorboard").iterdir())
    ckpt = load_checkpoint(run_dir / "checkpoints" / "step_0000006")
    assert ckpt.policy.config == MICRO and ckpt.meta["step"] == 6
    refs, _ = cache  # the vocabularies it was conditioned on, frozen with it
    assert ckpt.meta["labels"]["operators"] == {op: sum(r.num_steps for r in refs if r.operator_id == op)
                                                 for op in sorted({r.operator_id for r in refs})}
    assert set(ckpt.meta["labels"]["subtasks"]) == {s[2] for r in refs for s in r.subtasks}
    with pytest.raises(ValueError, match="operator 'op-7' is not one checkpoint .* was trained with; it knows 'op-0'"):
        checkpoint_policy(run_dir / "checkpoints" / "step_0000006", operator="op-7")
    checkpoint_policy(run_dir / "checkpoints" / "step_0000006", operator="op-0", subtask="grasp")
    assert not (run_dir / "checkpoints" / "step_0000003" / "trainer.pt").exists()  # only the newest resumes


def test_resume_after_a_kill_is_exact(tmp_path, cache):
    recipe = {"checkpoint_every": 2, "keep_best": 3, "schedule": "cosine", "freeze_text": True}  # tiny's
    straight = job(tmp_path, cache, "straight", **recipe)
    train(straight, progress=False, recorder=recorded(tmp_path))

    killed = job(tmp_path, cache, "killed", **recipe)
    spec = killed.save(tmp_path / "killed.json")
    proc = subprocess.Popen([sys.executable, "-m", "abc_core.train", str(spec), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = tmp_path / "killed" / "checkpoints" / "step_0000002" / "config.json"
    deadline = time.monotonic() + 300
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # no chance to clean up
    proc.wait()
    assert first.exists(), proc.stderr.read().decode()[-2000:]
    assert not (tmp_path / "killed" / "summary.json").exists()  # killed mid-run, not after it finished
    train(TrainJob.load(spec), progress=False)  # the rerun resumes from the newest checkpoint it finds

    for name in ("model.safetensors", "ema.safetensors"):  # the trained weights and their moving average
        a, b = weights(tmp_path / "straight", 6, name), weights(tmp_path / "killed", 6, name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    history = json.loads((tmp_path / "killed" / "summary.json").read_text())["metrics"]
    assert history["step"] == 6


def test_a_cpu_budget_stops_the_run_and_counts_across_resumes(tmp_path, cache):
    catalog = Catalog(tmp_path / "catalog.duckdb")

    def cpu_at_end(summary):
        return catalog.rows("SELECT value FROM train_metrics WHERE run_id = 'budget' AND name = 'cpu_s' AND "
                            "step = ?", [summary["step"]])[0]["value"]

    first = train(job(tmp_path, cache, "budget", steps=10**6, cpu_budget_s=2.0, checkpoint_every=10**6,
                      eval_every=10**6), progress=False, recorder=catalog)
    assert 1 <= first["step"] < 10**6 and first["last"] == f"budget/step_{first['step']:07d}"
    assert 2.0 <= cpu_at_end(first) < 2.0 + 30  # stopped at the first step past the budget
    # a larger budget resumes from the last checkpoint and counts the CPU time already spent
    second = train(job(tmp_path, cache, "budget", steps=10**6, cpu_budget_s=4.0, checkpoint_every=10**6,
                       eval_every=10**6), progress=False, recorder=catalog)
    assert second["step"] > first["step"] and 4.0 <= cpu_at_end(second)
    assert second["step"] - first["step"] < 1.5 * first["step"] + 3  # about 2 s more, not 4 s more


def test_a_ddp_step_on_two_gloo_ranks_equals_one_process_on_the_same_batch(tmp_path, cache):
    kw = {"steps": 1, "eval_every": 1, "checkpoint_every": 1}
    train(job(tmp_path, cache, "single", **kw), progress=False, recorder=recorded(tmp_path))
    spec = job(tmp_path, cache, "ddp", **kw).save(tmp_path / "ddp.json")
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                          "29517", "-m", "abc_core.train", str(spec), "--no-progress"], capture_output=True, text=True,
                         timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.strip().splitlines()[-1])["step"] == 1
    start = initial_weights()
    single, ddp = weights(tmp_path / "single", 1), weights(tmp_path / "ddp", 1)
    assert any(not torch.allclose(single[k], start[k]) for k in single)  # the step changed the weights
    assert all(torch.allclose(single[k], ddp[k], atol=1e-6) for k in single)
    state = torch.load(tmp_path / "ddp" / "checkpoints" / "step_0000001" / "trainer.pt", weights_only=False)
    assert len(state["rng"]) == 2  # both ranks' RNG states


def initial_weights():
    """The policy's initial weights (seeded), as a run of zero steps would start."""
    from abc_core.models.policy import build_policy

    torch.manual_seed(0)
    return build_policy(MICRO).state_dict()


def test_train_loss_falls_on_pipeline_data_and_a_checkpoint_samples_like_the_live_policy(tmp_path, cache):
    from abc_core.train.loop import Trainer

    trainer = Trainer(job(tmp_path, cache, "learn", steps=150, batch_size=8, lr=1e-3, warmup_steps=10,
                          eval_every=150, checkpoint_every=150, log_every=10), progress=False,
                      recorder=recorded(tmp_path))
    trainer.run()
    catalog = Catalog(tmp_path / "catalog.duckdb")
    losses = [r["value"] for r in catalog.rows(
        "SELECT value FROM train_metrics WHERE run_id = 'learn' AND name = 'train_loss' ORDER BY step")]
    assert np.mean(losses[-3:]) < 0.6 * losses[0], losses
    loaded = load_checkpoint(tmp_path / "learn" / "checkpoints" / "step_0000150").policy.eval()
    live = trainer.evaluated.eval()  # the moving average, which evaluation and serving use
    images = torch.randint(0, 255, (2, 3, 3, 32, 32), dtype=torch.uint8)
    state = torch.randn(2, 14)
    with torch.no_grad():
        a = live.sample(live.encode(images, state, ["x", "y"]), generator=torch.Generator().manual_seed(5))
        b = loaded.sample(loaded.encode(images, state, ["x", "y"]), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def test_finetune_starts_from_the_parent_and_records_lineage(tmp_path, cache):
    train(job(tmp_path, cache, "base", steps=3), progress=False, recorder=recorded(tmp_path))
    parent_dir = tmp_path / "base" / "checkpoints" / "step_0000003"
    child = replace(job(tmp_path, cache, "child", steps=3, lr=1e-5), kind="finetune", parent="base/step_0000003",
                    init_from=str(parent_dir), mixture={"synth": 1.0})
    train(child, progress=False, recorder=recorded(tmp_path))
    catalog = Catalog(tmp_path / "catalog.duckdb")
    lineage = catalog.rows("SELECT ancestor FROM checkpoint_lineage WHERE checkpoint_id = 'child/step_0000003'")
    assert [r["ancestor"] for r in lineage] == ["base/step_0000003"]
    parent_labels = load_checkpoint(parent_dir).meta["labels"]
    child_labels = load_checkpoint(tmp_path / "child" / "checkpoints" / "step_0000003").meta["labels"]
    assert child_labels["operators"] == {op: 2 * n for op, n in parent_labels["operators"].items()}  # it knows both
    before, after = weights(tmp_path / "base", 3), weights(tmp_path / "child", 3)
    moved = max((after[k] - before[k]).abs().max().item() for k in before)
    assert 0 < moved < 1e-3  # it started from the parent's weights and moved a little at lr 1e-5


def test_mixture_weights_decide_what_is_trained_on(cache):
    from abc_core.data.dataset import DataConfig
    from abc_core.data.norm import NormStats
    from abc_core.train.loop import BatchStream, datasets

    refs, norm = cache
    data, sizes, w = datasets(refs, NormStats.load(norm), DataConfig(image_size=32), {"synth": 0.8, "other": 0.2})
    stream = iter(BatchStream(sizes, w, 100, 0, seed=0, rank=0, world=1))
    picks = np.array([index for _ in range(100) for _, index in next(stream)])  # (epoch, index) pairs
    other_start = sizes[0]  # datasets are sorted by name: "other" first
    share_other = np.mean(picks < other_start)
    assert abs(share_other - 0.2) < 0.02


def test_keyframe_weight_draws_the_steps_where_the_motion_changes_more_often(cache):
    from abc_core.data.dataset import DataConfig
    from abc_core.data.norm import NormStats
    from abc_core.train.loop import BatchStream, datasets, sample_weights

    refs, norm = cache
    data, sizes, w = datasets(refs, NormStats.load(norm), DataConfig(image_size=32), None)
    assert sample_weights(data.datasets, TrainConfig()) is None
    scores = np.concatenate([p.keyframe_scores() for p in data.datasets])
    top = scores > np.quantile(scores, 0.8)
    for weight in (0.0, 10.0):
        weights = sample_weights(data.datasets, TrainConfig(keyframe_weight=weight))
        stream = iter(BatchStream(sizes, w, 100, 0, seed=0, rank=0, world=1, sample_weights=weights))
        picks = np.array([index for _ in range(100) for _, index in next(stream)])
        # each part is as likely as before; within it, a step as likely as its weight says
        per_step = np.concatenate([wp * (1 + weight * p / p.mean()) / (1 + weight * p / p.mean()).sum()
                                   for wp, p in zip(w, (q.keyframe_scores() for q in data.datasets), strict=True)])
        expected = per_step[top].sum()
        assert abs(top[picks].mean() - expected) < 0.03
        assert expected == pytest.approx(top.mean()) if weight == 0 else expected > 1.2 * top.mean()


def test_start_weight_draws_the_first_steps_of_each_episode_as_often_as_all_the_rest(cache):
    from abc_core.data.dataset import DataConfig
    from abc_core.data.norm import NormStats
    from abc_core.train.loop import BatchStream, datasets, sample_weights

    refs, norm = cache
    data, sizes, w = datasets(refs, NormStats.load(norm), DataConfig(image_size=32), None)
    first = np.concatenate([p.start_scores(5) for p in data.datasets]) > 0
    assert first.sum() == 5 * len(refs) and first.mean() < 0.5
    weights = sample_weights(data.datasets, TrainConfig(start_weight=1.0, start_steps=5))
    stream = iter(BatchStream(sizes, w, 100, 0, seed=0, rank=0, world=1, sample_weights=weights))
    picks = np.array([index for _ in range(100) for _, index in next(stream)])
    # weight 1 + 1/f on a share f of the steps: (1 + f) / 2 of the draws, about half when f is small
    assert abs(first[picks].mean() - (1 + first.mean()) / 2) < 0.03


def test_aux_state_weight_trains_on_the_environment_state_the_data_recorded(tmp_path, cache):
    with_state = make_cache(tmp_path / "data", environment=True)
    policy = replace(MICRO, aux_state_weight=1.0)
    train(replace(job(tmp_path, with_state, steps=2, checkpoint_every=1, keep_best=2), policy=policy), progress=False)
    trained = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_0000002", weights="trained")
    assert trained.policy.config.environment_dim == 3
    head = [weights(tmp_path / "run", step)["aux_state.2.weight"] for step in (1, 2)]
    assert head[0].shape == (3, 32) and not torch.equal(*head)  # the auxiliary head learns
    # data without one (a real robot's): the run goes without the target, and its config says so
    train(replace(job(tmp_path, cache, name="other", steps=2), policy=policy), progress=False)
    without = load_checkpoint(tmp_path / "other" / "checkpoints" / "step_0000002", weights="trained")
    assert without.policy.config.aux_state_weight == 0 and not hasattr(without.policy, "aux_state")
    # the tiny recipe's head, which reads the images only through that estimate, reads their summaries instead
    recipe = replace(policy, conditioning="estimate", environment_input=True, p_true_environment=1.0,
                     environment_at="start")
    train(replace(job(tmp_path, cache, name="blind", steps=2), policy=recipe), progress=False)
    config = load_checkpoint(tmp_path / "blind" / "checkpoints" / "step_0000002").policy.config
    assert (config.conditioning, config.environment_input, config.aux_state_weight) == ("adaln", False, 0)


def test_the_environment_target_decides_what_the_readout_regresses(tmp_path):
    """On a simulator's poses (position and quaternion), the position_axis target is position and z zᵀ: the
    readout regresses 9 numbers, and the saved run says which target it was."""
    with_poses = make_cache(tmp_path / "data", poses=True)
    for target, width in (("pose", 7), ("position", 3), ("position_axis", 9)):
        policy = replace(MICRO, aux_state_weight=1.0, environment_target=target)
        train(replace(job(tmp_path, with_poses, name=target, steps=1), policy=policy), progress=False)
        trained = load_checkpoint(tmp_path / target / "checkpoints" / "step_0000001", weights="trained")
        assert trained.policy.config.environment_target == target
        assert trained.policy.config.environment_dim == width
        assert weights(tmp_path / target, 1)["aux_state.2.weight"].shape == (width, 32)
    with pytest.raises(ValueError, match="environment_target 'quaternion'"):
        replace(MICRO, environment_target="quaternion")


def changed_from(a: dict, b: dict, prefix: str) -> bool:
    return any(not torch.equal(a[k], b[k]) for k in a if k.startswith(prefix))


def test_a_vision_stage_trains_the_encoder_alone_then_the_policy_on_its_frozen_features(tmp_path):
    with_state = make_cache(tmp_path / "data", environment=True)
    policy = replace(MICRO, aux_state_weight=1.0, conditioning="adaln")
    staged = replace(job(tmp_path, with_state, steps=4, vision_steps=2, checkpoint_every=1, keep_best=10),
                     policy=policy)
    train(staged, progress=False, recorder=recorded(tmp_path))
    w = {step: weights(tmp_path / "run", step) for step in (1, 2, 3, 4)}

    def changed(a, b, prefix):
        return changed_from(w[a], w[b], prefix)

    # the vision stage: the encoder and its state readout learn, the policy's head waits
    assert changed(1, 2, "vision.") and changed(1, 2, "aux_state.") and not changed(1, 2, "head.")
    # then the encoder is frozen and the head learns
    assert not changed(2, 4, "vision.") and not changed(2, 4, "aux_state.") and changed(2, 3, "head.")
    ema = weights(tmp_path / "run", 4, "ema.safetensors")
    assert all(torch.equal(ema[k], w[2][k]) for k in w[2] if k.startswith("vision."))  # the encoder that ran
    run = recorded(tmp_path).rows("SELECT config FROM runs WHERE run_id = 'run'")[0]
    assert json.loads(run["config"])["applied"]["vision_steps"] == 2

    # what the head trained on is what the saved policy computes from the frames when it runs
    from abc_core.data.dataset import ChunkDataset, DataConfig
    from abc_core.train.loop import vision_features

    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_0000004")
    trained, norm = saved.policy, saved.norm
    images = ChunkDataset(with_state[0][2:], norm, DataConfig(image_size=32))
    features = vision_features(trained, [images], torch.device("cpu"))
    cached = ChunkDataset(with_state[0][2:], norm, DataConfig(image_size=32, images=False), features=features)
    with torch.no_grad():
        live = trained.summaries(images[5]["images"][None])[0][0]
    assert "images" not in cached[5] and torch.allclose(cached[5]["vision_features"], live, atol=1e-5)

    # a resume after the stage computes the same features again and continues exactly
    train(replace(staged, run_id="short", run_dir=str(tmp_path / "short"), train=replace(staged.train, steps=3)),
          progress=False)
    train(replace(staged, run_id="short", run_dir=str(tmp_path / "short")), progress=False)
    resumed = weights(tmp_path / "short", 4)
    assert all(torch.equal(resumed[k], w[4][k]) for k in w[4])

    # a finetune (or DAgger round) of it keeps the encoder frozen, unless told to train it
    for name, freeze in (("kept", None), ("trained", False)):
        child = replace(staged, run_id=name, run_dir=str(tmp_path / name), init_from=str(saved.folder),
                        train=replace(staged.train, steps=2, vision_steps=0, freeze_vision=freeze))
        summary = train(child, progress=False)
        assert summary["applied"]["freeze_vision"] is (freeze is None)
        after = weights(tmp_path / name, 2)
        assert changed_from(ema, after, "head.")
        assert changed_from(ema, after, "vision.") is (freeze is False)

    # and it keeps the parent's environment-state normalization, which the parent's readout estimates in, though
    # its own episodes' states would give other stats
    from abc_core.data.dataset import environment_stats

    subset = with_state[0][:2]
    own = environment_stats(subset, policy.environment_target, policy.environment_at)
    parent_stats = saved.meta["environment_stats"]
    assert not np.allclose(own.mean, parent_stats["mean"])
    train(replace(staged, run_id="round", run_dir=str(tmp_path / "round"), init_from=str(saved.folder),
                  train_episodes=subset, train=replace(staged.train, steps=1, vision_steps=0)), progress=False)
    kept = load_checkpoint(tmp_path / "round" / "checkpoints" / "step_0000001").meta["environment_stats"]
    assert kept == parent_stats


def test_placement_renders_join_the_vision_stage_with_their_poses_as_targets(tmp_path):
    """First frames of the sim task at placements no demonstration or trial uses, their bottles' positions the
    targets, normalized like the data's; a vision stage trains on them beside the data."""
    from abc_core.data.dataset import environment_stats
    from abc_core.sim import PLACEMENT_SEED
    from abc_core.sim.env import make_env
    from abc_core.train.placements import PlacementRenders

    with_poses = make_cache(tmp_path / "data", poses=True)
    stats = environment_stats(with_poses[0], "position")
    renders = PlacementRenders.render("bottles:bottles=1", 3, 32, "position", stats)
    env = make_env("bottles", render=False, bottles=1)
    truth = np.stack([env.reset(PLACEMENT_SEED + i)["environment_state"][:3] for i in range(3)])
    assert np.allclose(stats.unnormalize(renders.targets.astype(np.float64)), truth, atol=1e-5)
    assert renders.views["top"].shape == (3, 32, 32, 3) and renders.views["top"].std() > 5
    data = {"images": torch.zeros(2, 3, 3, 32, 32, dtype=torch.uint8), "environment_state": torch.zeros(2, 3),
            "has_environment_state": torch.tensor([True, False])}
    batch = renders.vision_batch(data, 4, np.random.default_rng(0), None)
    assert batch["images"].shape == (6, 3, 3, 32, 32) and batch["has_environment_state"].tolist() == [True, False,
                                                                                                    *[True] * 4]
    assert all(any(torch.equal(batch["environment_state"][k], torch.from_numpy(t)) for t in renders.targets)
               for k in range(2, 6))
    with pytest.raises(ValueError, match="placement renders of bottles:bottles=1: environment state 9 wide"):
        PlacementRenders.render("bottles:bottles=1", 1, 32, "position_axis", stats)

    policy = replace(MICRO, aux_state_weight=1.0, conditioning="adaln", environment_target="position")
    plain = replace(job(tmp_path, with_poses, steps=2, vision_steps=2, checkpoint_every=2), policy=policy)
    rendered = replace(plain, run_id="renders", run_dir=str(tmp_path / "renders"), train=replace(
        plain.train, placement_renders=3, placement_task="bottles:bottles=1", placement_batch=2))
    assert train(rendered, progress=False)["applied"]["placement_renders"] == 3
    assert train(plain, progress=False)["applied"]["placement_renders"] == 0
    assert changed_from(weights(tmp_path / "run", 2), weights(tmp_path / "renders", 2), "vision.")
    with pytest.raises(ValueError, match="vision_steps"):
        TrainConfig(placement_renders=3, placement_task="bottles")


def test_a_vision_stage_needs_adaln_and_goes_without_where_the_data_has_no_environment_state(tmp_path, cache):
    with_state = make_cache(tmp_path / "data", environment=True)
    xattn = replace(job(tmp_path, with_state, vision_steps=2), policy=replace(MICRO, aux_state_weight=1.0))
    with pytest.raises(ValueError, match="adaln"):
        train(xattn, progress=False)
    policy = replace(MICRO, aux_state_weight=1.0, conditioning="adaln")
    summary = train(replace(job(tmp_path, cache, name="robot", steps=2, vision_steps=1), policy=policy),
                    progress=False)
    assert summary["applied"]["vision_steps"] == 0


def test_a_start_holding_policy_learns_to_see_from_renders_and_to_act_from_the_recorded_start(tmp_path, monkeypatch):
    """environment_at start with estimate conditioning: the vision stage trains the encoder on placement renders
    alone, the head then trains on each episode's recorded start (plus noise) and never reads a demonstration's
    frame; run, the policy reads where the objects start from the episode's first observation and holds it."""
    from abc_core import layout
    from abc_core.data.dataset import ChunkDataset, DataConfig, environment_stats
    from abc_core.data.norm import NormStats
    from abc_core.eval.runner import ChunkingPolicy, estimate_environment, sample_chunk
    from abc_core.robot.policy_server import BadRequest, ServedPolicy

    with_poses = make_cache(tmp_path / "data", poses=True)
    refs, norm_path = with_poses
    norm = NormStats.load(norm_path)
    stats = environment_stats(refs, "position", "start")  # over each episode's first step only
    starts = np.stack([CacheEpisode(r.cache_uri).environment_state()[0, :3] for r in refs])
    assert np.allclose(stats.mean, starts.mean(0))
    data = ChunkDataset(refs, norm, DataConfig(image_size=32, images=False, environment_target="position",
                                               environment_at="start"), stats)
    assert torch.allclose(data[10]["environment_state"].double(), torch.from_numpy(stats.normalize(starts[0])))
    assert not np.allclose(CacheEpisode(refs[0].cache_uri).environment_state()[10, :3], starts[0])

    policy = replace(MICRO, aux_state_weight=1.0, conditioning="estimate", environment_input=True,
                     p_true_environment=1.0, environment_at="start", environment_target="position",
                     environment_noise=0.1)
    run = replace(job(tmp_path, with_poses, steps=4, vision_steps=2, checkpoint_every=1, keep_best=10,
                      placement_renders=3, placement_task="bottles:bottles=1", placement_batch=2), policy=policy)

    def no_frames(*args):
        raise AssertionError("a demonstration's frame was decoded")

    monkeypatch.setattr(ChunkDataset, "_decoded", no_frames)
    summary = train(run, progress=False)
    assert summary["applied"]["placement_renders"] == 3 and summary["applied"]["frames_in_memory_gb"] == 0
    w = {s: weights(tmp_path / "run", s) for s in range(1, 5)}
    assert changed_from(w[1], w[2], "vision.") and not changed_from(w[1], w[2], "head.")
    assert changed_from(w[3], w[4], "head.") and not changed_from(w[3], w[4], "vision.")
    assert not any(k.startswith(("summary.", "pool.")) for k in w[4])  # the head reads no camera summary

    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "step_0000004")
    model = saved.policy.eval()
    draws = model.draw(64, torch.Generator().manual_seed(0))
    assert 0.07 < draws.environment_jitter.std() < 0.13 and draws.true_environment.all()
    rng = np.random.default_rng(0)
    first, later = ({"images": {r: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for r in layout.CAMERA_ROLES},
                     "state": np.zeros(layout.DIM)} for _ in range(2))
    runner = ChunkingPolicy(model, saved.norm, "prompt", horizon=1)
    runner.act(first)
    held = estimate_environment(model, first)
    assert np.array_equal(runner.environment, held) and not np.allclose(estimate_environment(model, later), held)
    runner.act(later)
    runner.act(later)
    assert np.array_equal(runner.environment, held) and runner.chunks == 3
    chunks = [sample_chunk(model, saved.norm, o, "prompt", generator=torch.Generator().manual_seed(1),
                           environment=held) for o in (first, later)]
    assert np.array_equal(*chunks)  # given the held start, the images are not read
    runner.reset()
    assert runner.environment is None

    served = ServedPolicy(tmp_path / "run" / "checkpoints" / "step_0000004", prompt="prompt")
    assert served.metadata()["environment_at"] == "start"
    reply = served.infer(first)
    assert np.allclose(reply["environment"], held, atol=1e-6)
    assert np.allclose(served.infer({**later, "environment": reply["environment"]})["environment"], held, atol=1e-6)
    with pytest.raises(BadRequest, match="'environment': expected the 3 finite numbers"):
        served.infer({**later, "environment": [0.0]})

    with pytest.raises(ValueError, match="needs environment_input"):
        replace(MICRO, aux_state_weight=1.0, conditioning="estimate")
    with pytest.raises(ValueError, match="p_true_environment 0.5, expected 1"):
        replace(policy, p_true_environment=0.5)
