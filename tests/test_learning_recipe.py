"""What the training recipe does on a CPU: each rank takes its share of the free cores, a vision encoder from random
weights learns at the full LR, a CPU with AMX runs a ResNet's convolutions in bf16, augmentation changes from
epoch to epoch, a dimension that never moves cannot blow up normalization, and a chunk ends with its window."""

import json
import os
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_train import MICRO, cache, job  # noqa: F401 - cache is a fixture

from abc_core import cores, layout
from abc_core.data.augment import AugmentConfig
from abc_core.data.dataset import ChunkDataset, DataConfig
from abc_core.data.norm import STD_FLOOR, NormStats, Stats
from abc_core.models.policy import build_policy
from abc_core.models.resnet import ResNetConfig
from abc_core.train import TrainConfig, train
from abc_core.train.loop import augmentation, param_groups, training_threads
from tasks.fanout import _run

CORES = len(os.sched_getaffinity(0))


class ThreadWatch:
    """A RunRecorder that notes the torch threads in force whenever the run reports its metrics."""

    def __init__(self):
        self.threads: set[int] = set()
        self.config: dict = {}

    def record_run(self, run_id, kind, config, run_dir, parent, selection):
        self.config = config

    def record_metrics(self, run_id, step, metrics):
        self.threads.add(torch.get_num_threads())

    def record_checkpoint(self, *args):
        pass

    def prune_checkpoint(self, checkpoint_id):
        pass

    def finish_run(self, run_id):
        pass


def test_a_rank_trains_with_its_share_of_the_cores_and_gives_the_threads_back(tmp_path, cache, monkeypatch):  # noqa: F811
    monkeypatch.setattr(cores, "busy_cores", lambda: 0.0)  # an idle machine
    assert training_threads(TrainConfig()) == CORES
    assert training_threads(TrainConfig(loader_workers=1)) == max(1, CORES - 1)
    assert training_threads(TrainConfig(threads=3)) == 3
    monkeypatch.setenv("LOCAL_WORLD_SIZE", str(2 * CORES))  # more ranks here than cores: one thread each
    assert training_threads(TrainConfig()) == 1
    monkeypatch.delenv("LOCAL_WORLD_SIZE")

    torch.set_num_threads(CORES + 3)
    watch = ThreadWatch()
    summary = train(job(tmp_path, cache, "threads", steps=2, threads=1), progress=False, recorder=watch)
    assert watch.threads == {1} and summary["applied"]["threads"] == 1
    assert watch.config["applied"]["threads"] == 1  # recorded with the run
    assert torch.get_num_threads() == CORES + 3  # the process has its own setting back


@pytest.mark.skipif(CORES < 2, reason="one core: nothing to share")
def test_beside_busy_processes_a_training_and_a_sim_worker_take_only_the_free_cores():
    """Every core but one kept busy by other processes: a training and a sim worker (sim-eval's, DAgger's
    rollouts') get one thread each, not all the cores: one such worker given both cores here finished a rollout
    every 145 s, two one-thread workers beside the same job one every 8 s."""
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(CORES - 1)]
    try:
        time.sleep(0.5)
        assert cores.busy_cores() > CORES - 1.5
        assert cores.free_cores() == 1
        assert training_threads(TrainConfig()) == 1
        assert [threads for _, threads in _run(torch.get_num_threads, [()], workers=1, processes=True)] == [1]
    finally:
        for p in busy:
            p.kill()
            p.wait()


def test_the_vision_lr_scale_follows_where_the_encoder_starts():
    policy = build_policy(MICRO)

    def vision_lr(config):
        return next(g["lr"] for g in param_groups(policy, config) if g["name"] == "vision")

    assert vision_lr(TrainConfig(lr=1e-3)) == 1e-3 * 0.3  # random weights, the tiny recipe's vision stage
    policy.config = replace(policy.config, preset="S")
    assert vision_lr(TrainConfig(lr=1e-3)) == 1e-3  # random weights at the paper's sizes: everything to learn
    policy.config = replace(policy.config, vision_weights="dinov3.safetensors")
    assert vision_lr(TrainConfig(lr=1e-3)) == 1e-3 * 0.1  # pretrained: ABC's 0.1
    assert vision_lr(TrainConfig(lr=1e-3, vision_lr_scale=0.5)) == 1e-3 * 0.5  # as set


def test_auto_precision_on_an_amx_cpu_runs_a_resnets_convolutions_alone_in_bf16(tmp_path, cache, monkeypatch):  # noqa: F811
    from abc_core.train import loop

    resnet = replace(MICRO, vision=ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=4, width=32))
    cpu = torch.device("cpu")
    for amx, expected in ((True, "bf16 convolutions"), (False, "fp32")):
        monkeypatch.setattr(loop, "cpu_has_amx_bf16", lambda amx=amx: amx)
        assert loop.precision_applied(TrainConfig(), cpu, build_policy(resnet)) == expected
    assert loop.precision_applied(TrainConfig(precision="fp32"), cpu, build_policy(resnet)) == "fp32"
    assert loop.precision_applied(TrainConfig(), cpu, build_policy(MICRO)) == "fp32"  # a ViT: as it was

    monkeypatch.setattr(loop, "cpu_has_amx_bf16", lambda: True)
    dtypes = set()
    original = loop.build_policy

    def watched(config):
        policy = original(config)
        policy.vision.stem.register_forward_hook(lambda m, i, out: dtypes.add(out.dtype))
        policy.vision.readout.register_forward_hook(lambda m, i, out: dtypes.add(out[1].dtype))
        return policy

    monkeypatch.setattr(loop, "build_policy", watched)
    summary = train(replace(job(tmp_path, cache, "amx", steps=2), policy=resnet), progress=False)
    assert summary["applied"]["precision"] == "bf16 convolutions"
    assert dtypes == {torch.bfloat16, torch.float32}  # the stem in bf16, the keypoints in fp32
    assert np.isfinite(summary["metrics"]["train_loss"])

    encoder = build_policy(resnet).vision.eval()
    images = torch.rand(2, 3, 32, 32)
    summary32, _ = encoder(images)
    encoder.trunk_dtype = torch.bfloat16
    summary16, tokens16 = encoder(images)
    assert summary16.dtype == tokens16.dtype == torch.float32
    assert torch.allclose(summary16, summary32, atol=0.05)  # the keypoints barely move


def test_augmentation_changes_from_epoch_to_epoch_and_repeats_within_one(cache):  # noqa: F811
    refs, norm = cache
    data = ChunkDataset(refs, NormStats.load(norm), DataConfig(image_size=32, augment=AugmentConfig(), seed=5))
    first, again, later = data.sample(7, 0), data.sample(7, 0), data.sample(7, 1)
    assert torch.equal(first["images"], again["images"])
    assert not torch.equal(first["images"], later["images"])
    assert torch.equal(first["actions"], later["actions"])  # only the images are augmented


def test_the_top_views_rotation_and_crop_are_an_option(cache):  # noqa: F811
    """augment_geometry off: the views keep their geometry (only colour is jittered); on: the top view moves."""
    refs, norm = cache
    colourless = {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0}
    plain = ChunkDataset(refs, NormStats.load(norm), DataConfig(image_size=32))[7]["images"]
    for geometry in (False, True):
        aug = replace(augmentation(TrainConfig(augment_geometry=geometry)), **colourless)
        images = ChunkDataset(refs, NormStats.load(norm), DataConfig(image_size=32, augment=aug, seed=5))[7]["images"]
        assert torch.equal(images[1:], plain[1:])  # the wrist views are never moved
        assert torch.equal(images[0], plain[0]) != geometry
    assert augmentation(TrainConfig(augment=False)) is None
    assert TrainConfig().for_preset("xL").augment_geometry  # ABC's recipe keeps them
    assert not TrainConfig().for_preset("tiny").augment_geometry  # the fixed sim camera's recipe (README: learning)


def test_a_dimension_that_never_moves_is_normalized_at_the_floor_and_flagged():
    std = np.full(layout.DIM, 0.5)
    std[7:] = 5e-8  # the right arm idle throughout, as in one-bottle data
    stats = Stats(np.zeros(layout.DIM), std, np.zeros(layout.DIM), np.zeros(layout.DIM))
    drift = np.full(layout.DIM, 1e-4)
    z = stats.normalize(drift)
    assert np.allclose(z[7:], 1e-4 / STD_FLOOR, rtol=1e-3) and np.allclose(z[:7], 2e-4)  # z = 0.1, not 2000
    assert np.allclose(stats.unnormalize(z), drift)
    assert stats.near_constant.tolist() == [False] * 7 + [True] * 7


def test_a_run_flags_idle_dimensions_and_leaves_them_out_of_val_action_error(tmp_path, cache):  # noqa: F811
    refs, norm_path = cache
    stats = json.loads(norm_path.read_text())
    stats["norm_stats"]["actions"]["std"][7:] = [0.0] * 7  # as if the right arm never moved
    idle = tmp_path / "norm_stats.json"
    idle.write_text(json.dumps(stats))
    summary = train(replace(job(tmp_path, (refs, idle), "idle", steps=2, eval_every=2), norm_stats=str(idle)),
                    progress=False)
    assert summary["applied"]["near_constant_actions"] == list(layout.JOINT_NAMES[7:])
    assert np.isfinite(summary["metrics"]["val_action_error"]) and np.isfinite(summary["metrics"]["train_loss"])


def test_a_chunk_ends_with_its_window(cache):  # noqa: F811
    refs, norm = cache
    window = replace(refs[0], start=4, stop=10)  # e.g. an intervention segment
    data = ChunkDataset([window], NormStats.load(norm), DataConfig(image_size=32))
    assert len(data) == 6
    sample = data[1]  # step 5: 5 actions inside the window, the rest past its end
    pad = sample["action_is_pad"].numpy()
    assert sample["step"] == 5 and not pad[:5].any() and pad[5:].all()
    actions = sample["actions"].numpy()
    assert np.allclose(actions[5:], actions[4])  # the window's last action repeats, flagged as padding
    whole = ChunkDataset([refs[0]], NormStats.load(norm), DataConfig(image_size=32))[5]
    assert not whole["action_is_pad"][:10].any()  # the same step without a window runs on


def test_the_moving_average_follows_the_weights_and_is_what_a_checkpoint_loads(tmp_path, cache):  # noqa: F811
    from safetensors.torch import load_file

    from abc_core.train import load_checkpoint
    from abc_core.train.loop import Trainer

    trainer = Trainer(job(tmp_path, cache, "ema", steps=4, checkpoint_every=4, ema_decay=0.5), progress=False)
    trainer.run()
    folder = tmp_path / "ema" / "checkpoints" / "step_0000004"
    trained, averaged = load_file(str(folder / "model.safetensors")), load_file(str(folder / "ema.safetensors"))
    name = next(k for k in trained if k.startswith("head.") and trained[k].ndim == 2)
    assert not torch.equal(trained[name], averaged[name])  # the average lags the weights
    assert torch.equal(trainer.ema.module.state_dict()[name], averaged[name])
    ema_policy = load_checkpoint(folder).policy.state_dict()
    assert torch.equal(ema_policy[name], averaged[name])  # evaluation and serving load the average
    assert torch.equal(load_checkpoint(folder, weights="trained").policy.state_dict()[name], trained[name])
    # without EMA a checkpoint holds the trained weights only, and loads them
    train(job(tmp_path, cache, "plain", steps=2, ema_decay=None), progress=False)
    plain = tmp_path / "plain" / "checkpoints" / "step_0000002"
    assert not (plain / "ema.safetensors").exists()
    loaded = load_checkpoint(plain).policy.state_dict()[name]
    assert torch.equal(loaded, load_file(str(plain / "model.safetensors"))[name])


class Metrics(ThreadWatch):
    def __init__(self):
        super().__init__()
        self.lr: dict[int, float] = {}

    def record_metrics(self, run_id, step, metrics):
        if "lr" in metrics:
            self.lr[step] = metrics["lr"]


def test_the_lr_stays_constant_by_default_and_decays_to_zero_when_asked(tmp_path, cache):  # noqa: F811
    runs = {}
    for schedule in ("constant", "linear", "cosine"):
        watch = Metrics()
        train(job(tmp_path, cache, schedule, steps=8, lr=1e-3, warmup_steps=2, schedule=schedule, log_every=1),
              progress=False, recorder=watch)
        runs[schedule] = [watch.lr[s] for s in range(1, 9)]
    assert runs["constant"] == [1e-3] * 8  # warmed up after step 1 (factor (s + 1) / 2)
    assert runs["linear"] == pytest.approx([1e-3 * (1 - s / 8) for s in range(1, 9)])
    assert runs["cosine"] == pytest.approx([1e-3 * 0.5 * (1 + np.cos(np.pi * s / 8)) for s in range(1, 9)])
    assert runs["linear"][-1] == 0.0 and runs["cosine"][-1] == pytest.approx(0.0, abs=1e-12)


def test_a_frozen_prompt_encoder_keeps_its_weights_while_the_rest_trains(tmp_path, cache):  # noqa: F811
    from abc_core.train.loop import Trainer

    trainer = Trainer(job(tmp_path, cache, "frozen", steps=3, freeze_text=True, ema_decay=None), progress=False)
    torch.manual_seed(0)  # the run's seed: the weights it starts from
    start = {k: v.clone() for k, v in build_policy(MICRO).state_dict().items()}
    trainer.run()
    after = trainer.policy.state_dict()
    assert all(torch.equal(after[k], start[k]) for k in start if k.startswith("text."))
    assert not torch.equal(after["text_proj.weight"], start["text_proj.weight"])  # its projection learns
    assert trainer.policy._prompt_cache  # the embeddings were computed once and kept


def test_flow_times_favour_noise_when_asked():
    uniform = build_policy(MICRO).draw(50_000, torch.Generator().manual_seed(0)).t
    noisy = build_policy(replace(MICRO, time_alpha=3.0)).draw(50_000, torch.Generator().manual_seed(0)).t
    assert abs(uniform.mean() - 0.5) < 0.01 and abs(noisy.mean() - 0.75) < 0.01  # Beta(3, 1) has mean 3/4
    assert abs((noisy < 0.5).float().mean() - 0.5 ** 3) < 0.01  # its CDF is t³
    with pytest.raises(ValueError, match="time_alpha"):
        replace(MICRO, time_alpha=0.0)


def test_a_state_only_dataset_decodes_no_video(cache, monkeypatch):  # noqa: F811
    from abc_core.data import dataset

    refs, norm = cache
    with_images = ChunkDataset(refs, NormStats.load(norm), DataConfig(image_size=32))[5]
    monkeypatch.setattr(dataset.POOL, "get", lambda uri: pytest.fail(f"decoded {uri}"))
    state_only = ChunkDataset(refs, NormStats.load(norm), DataConfig(image_size=32, images=False))[5]
    assert "images" not in state_only
    assert all(torch.equal(state_only[k], with_images[k]) for k in ("state", "actions", "action_is_pad"))


def test_frames_kept_in_memory_are_the_frames_decoded_and_only_when_the_selection_fits(cache, monkeypatch):  # noqa: F811
    from abc_core.data import dataset

    refs, norm = cache
    config = DataConfig(image_size=32, augment=AugmentConfig(), seed=1)
    decoded = ChunkDataset(refs, NormStats.load(norm), config)
    kept = ChunkDataset(refs, NormStats.load(norm), replace(config, frame_memory_gb=1.0))
    assert not decoded.keeps_frames and kept.keeps_frames
    assert kept.frame_bytes == sum(r.num_steps for r in refs) * 3 * 32 * 32 * 3
    for i in (0, 7, 7, len(kept) - 1):
        assert torch.equal(kept.sample(i, 2)["images"], decoded.sample(i, 2)["images"])
    monkeypatch.setattr(dataset.POOL, "get", lambda uri: pytest.fail(f"decoded {uri} again"))
    for i in range(len(kept)):  # every episode was decoded once; nothing is decoded again
        if kept.locate(i)[0].cache_uri in kept._frames:
            kept.sample(i, 3)
    too_small = replace(config, frame_memory_gb=kept.frame_bytes / 2 ** 30 / 2)
    assert not ChunkDataset(refs, NormStats.load(norm), too_small).keeps_frames  # half of it: decode per sample


def test_a_policy_with_a_shorter_chunk_trains_on_chunks_of_its_length(tmp_path, cache):  # noqa: F811
    spec = job(tmp_path, cache, "short", steps=2, eval_every=2)
    summary = train(replace(spec, policy=replace(MICRO, chunk=8)), progress=False)
    assert np.isfinite(summary["metrics"]["val_action_error"]) and np.isfinite(summary["metrics"]["train_loss"])
