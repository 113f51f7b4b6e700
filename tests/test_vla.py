"""ABC-VLA: vla-tiny (transformers' Gemma 3 classes, random weights) with each connector, the k flow draws on one
VLM pass, FAST tokens, a local Hugging Face folder, and `abc train --model vla` through sim-eval, a finetune, a
DAgger round and serving."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from abc_cli.main import app
from abc_core.models.fast import FastTokenizer
from abc_core.models.policy import build_policy, preset
from abc_core.models.vla import VLMWeightsError, read_vlm_config, save_vlm_folder

PROMPTS = ["put the bottle in the rack", "lift"]


def batch(b: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    actions = torch.randn(b, 30, 14, generator=g).cumsum(1) * 0.1  # smooth, as actions are
    return {"images": torch.randint(0, 255, (b, 3, 3, 64, 64), dtype=torch.uint8, generator=g),
            "state": torch.randn(b, 14, generator=g), "actions": actions,
            "action_is_pad": torch.zeros(b, 30, dtype=torch.bool), "prompt": PROMPTS[:b],
            "operator_id": ["op-0", "op-1"][:b], "subtask": ["", ""][:b]}


def smooth_chunks(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.1, (n, 30, 14)), axis=1)


def vla(connector: str, **overrides):
    """A vla-tiny policy whose head's zero-initialised (AdaLN-zero) layers are perturbed, so that its output, and
    the gradient, depend on the conditioning from the start."""
    torch.manual_seed(0)
    policy = build_policy(preset("vla-tiny", conditioning=connector, **overrides))
    with torch.no_grad():
        for param in policy.head.parameters():
            param.add_(torch.randn_like(param) * 0.05)
    if connector == "xattn-fast":
        policy.fast = FastTokenizer.train(smooth_chunks(300), vocab_size=policy.config.vla.fast_vocab)
    return policy


@pytest.mark.parametrize("connector", ["adaln", "xattn", "xattn-fast"])
def test_each_connector_trains_the_vlm_and_samples_with_the_prefix_pinned(connector):
    policy = vla(connector).train()
    loss = policy.loss(batch())
    loss.backward()
    grads = {name: p.grad for name, p in policy.named_parameters()}
    decoder = [g for n, g in grads.items() if n.startswith("vlm.language_model.") and g is not None]
    siglip = [g for n, g in grads.items() if n.startswith("vlm.vision_tower.") and g is not None]
    assert decoder and siglip and all(torch.isfinite(g).all() for g in decoder)  # finetuned, not frozen
    assert any(g.abs().sum() > 0 for g in siglip) and any(g.abs().sum() > 0 for g in decoder)
    head = [g for n, g in grads.items() if n.startswith("head.action_out")]
    assert all(g is not None and g.abs().sum() > 0 for g in head)

    policy.eval()
    obs = batch(seed=1)
    with torch.no_grad():
        cond = policy.encode(obs["images"], obs["state"], obs["prompt"])
    prefix = torch.randn(2, 5, 14)
    chunk = policy.sample(cond, prefix, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, 30, 14) and torch.isfinite(chunk).all()
    assert torch.equal(chunk[:, :5], prefix)
    assert not torch.allclose(chunk[0], chunk[1])  # each sample conditioned on its own observation


def test_xattn_fast_insulates_the_vlm_from_the_head_and_trains_it_on_fast_tokens():
    policy = vla("xattn-fast").train()
    b = batch()
    cond, fast = policy.condition_batch(b, PROMPTS, policy.draw(2))
    assert fast is not None and fast > 0  # next-token cross-entropy of the chunk's FAST tokens
    flow_only = policy.velocity(torch.randn(2, 30, 14), torch.rand(2, 30), cond).square().mean()
    flow_only.backward()
    assert all(p.grad is None for n, p in policy.named_parameters() if n.startswith("vlm."))  # detached
    assert policy.memory.weight.grad is not None
    policy.zero_grad()
    fast.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in policy.named_parameters()
               if n.startswith("vlm.language_model."))
    policy.eval()
    generated = policy.generate_fast(b["images"][:1], b["state"][:1], PROMPTS[:1], max_tokens=4)
    assert len(generated) == 1 and len(generated[0]) <= 4
    with pytest.raises(ValueError, match="needs a FAST tokenizer"):
        policy.fast = None
        policy.train().loss(b)


@pytest.mark.parametrize("connector", ["adaln", "xattn"])
def test_k_draws_share_one_vlm_pass_and_the_loss_averages_over_them(connector):
    policy = vla(connector, flow_draws=4).train()
    calls = []
    policy.vlm.language_model.register_forward_hook(lambda m, args, kwargs, out: calls.append(
        kwargs["inputs_embeds"].shape[0]), with_kwargs=True)
    b = batch()
    draws = policy.draw(2, torch.Generator().manual_seed(3))
    loss = policy.loss(b, draws)
    assert calls == [2]  # one VLM pass over the 2 samples, not 2 × 4
    per_draw = []
    for j in range(4):
        one = replace(draws, **{f: getattr(draws, f)[:, j:j + 1] for f in ("noise", "t", "prefix_len", "jitter")})
        per_draw.append(policy.loss(b, one))
    assert torch.allclose(loss, torch.stack(per_draw).mean(), atol=1e-5)
    assert len(calls) == 5


def test_a_sample_is_encoded_alike_whatever_it_is_batched_with():
    policy = vla("xattn").eval()
    b = batch()
    with torch.no_grad():
        alone = policy.encode(b["images"][1:], b["state"][1:], ["lift"])
        padded = policy.encode(b["images"], b["state"], PROMPTS)  # "lift" padded to the longer prompt
    real = padded.memory[1][padded.memory_mask[1]]
    assert real.shape == alone.memory[0].shape
    assert torch.allclose(real, alone.memory[0], atol=1e-4)


def test_fast_tokens_round_trip_within_the_rounding_and_compress():
    train, held_out = smooth_chunks(400), smooth_chunks(20, seed=1)
    tokenizer = FastTokenizer.train(train, vocab_size=512, scale=10.0)
    assert tokenizer.vocab_size <= 512
    q01, q99 = np.percentile(train.reshape(-1, 14), [1, 99], axis=0)  # FAST's rescaling: these go to −1 and 1
    assert np.allclose(tokenizer.center, (q01 + q99) / 2) and np.allclose(tokenizer.half_range, (q99 - q01) / 2)
    tokens = tokenizer.encode(held_out)
    assert all(sum(len(tokenizer.bpe.id_to_token(t)) for t in row) == 30 * 14 for row in tokens)  # none dropped
    decoded = tokenizer.decode(tokens)
    # each coefficient is off by at most 0.5 / scale (rescaled units); the orthonormal DCT keeps that per
    # dimension's chunk
    error = np.sqrt(((decoded - held_out) ** 2).sum(axis=1))  # (N, A)
    assert (error <= 0.5 / 10.0 * np.sqrt(30) * tokenizer.half_range + 1e-9).all()
    rms = np.sqrt(np.mean(((decoded - held_out) / tokenizer.half_range) ** 2))
    assert rms < 1.2 / (10.0 * np.sqrt(12))  # uniform rounding's
    assert np.mean([len(t) for t in tokens]) < 30 * 14 / 2  # BPE merges the sparse high frequencies
    coefficients = tokenizer.coefficients(held_out)
    assert coefficients[:, 14:].std() < coefficients[:, :14].std()  # energy in the low frequencies, read first
    far = tokenizer.decode(tokenizer.encode(held_out * 100))  # far beyond the alphabet: clipped, not dropped
    assert far.shape == held_out.shape and np.isfinite(far).all()


def test_fast_tokenizer_file_round_trip_and_bad_files(tmp_path):
    tokenizer = FastTokenizer.train(smooth_chunks(100), vocab_size=400)
    again = FastTokenizer.load(tokenizer.save(tmp_path / "fast.json"))
    chunks = smooth_chunks(5, seed=2)
    assert again.encode(chunks) == tokenizer.encode(chunks)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="bad.json: not a FAST tokenizer"):
        FastTokenizer.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match=r"expected chunks of shape \(N, 30, 14\)"):
        tokenizer.encode(np.zeros((1, 10, 14)))
    with pytest.raises(ValueError, match="vocab_size 4 leaves no room"):
        FastTokenizer.train(smooth_chunks(100), vocab_size=4)
    narrow = FastTokenizer.train(smooth_chunks(100), vocab_size=64)  # the alphabet narrowed to half of it
    assert narrow.high - narrow.low + 1 == 32 and narrow.decode(narrow.encode(chunks)).shape == chunks.shape


def test_a_local_vlm_folder_round_trips(tmp_path):
    policy = vla("adaln").eval()
    folder = save_vlm_folder(policy, tmp_path / "gemma")
    assert {"config.json", "model.safetensors", "tokenizer.json"} <= {p.name for p in folder.iterdir()}
    loaded = build_policy(preset("vla-tiny", vlm_weights=str(folder))).eval()
    assert loaded.config.vla.tokenizer == "folder" and loaded.config.vla.vlm_weights == str(folder)
    mine, theirs = policy.vlm.state_dict(), loaded.vlm.state_dict()
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert loaded.prompt_ids(PROMPTS) == policy.prompt_ids(PROMPTS)  # the folder's tokenizer
    loaded.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith("vlm.")}, strict=False)
    b = batch()
    with torch.no_grad():
        a, c = policy.encode(b["images"], b["state"], PROMPTS), loaded.encode(b["images"], b["state"], PROMPTS)
    assert torch.allclose(a.vector, c.vector, atol=1e-5)


def test_a_folder_missing_a_file_or_of_another_architecture_is_refused(tmp_path):
    folder = save_vlm_folder(vla("adaln"), tmp_path / "gemma")
    (folder / "tokenizer.json").rename(tmp_path / "tokenizer.json")
    with pytest.raises(VLMWeightsError, match="gemma: not a complete VLM folder: missing tokenizer.json"):
        read_vlm_config(folder)
    (tmp_path / "tokenizer.json").rename(folder / "tokenizer.json")
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**config, "model_type": "llama",
                                                    "architectures": ["LlamaForCausalLM"]}))
    with pytest.raises(VLMWeightsError, match="model_type 'llama' \\(LlamaForCausalLM\\); ABC-VLA expects a Gemma 3"):
        preset("vla-tiny", vlm_weights=str(folder))
    with pytest.raises(VLMWeightsError, match="no such VLM folder"):
        preset("vla-tiny", vlm_weights=str(tmp_path / "nowhere"))
    result = CliRunner().invoke(app, ["train", "--model", "vla", "--vlm-weights", str(folder)])
    assert result.exit_code != 0 and "model_type 'llama'" in result.output


def test_the_paper_shape_on_the_meta_device():
    from abc_core.models.policy import VLA_PRESETS
    from abc_core.models.vla import VLA_SHAPES, parameter_split

    assert set(VLA_SHAPES) == set(VLA_PRESETS)

    with torch.device("meta"):
        split = parameter_split(build_policy(preset("vla-4b")))
    assert 3.9e9 < split["backbone"] < 4.4e9  # Gemma 3 4B: SigLIP-so400m and the 2560-wide decoder
    assert 40e6 < split["head"] < 50e6  # the DiT head (8 × 512, 8 heads) with the adaln connector
    assert preset("vla-4b").flow_draws == 8 and preset("vla-4b").vla.image_size == 224
    with pytest.raises(ValueError, match="40 px images make 5 × 5 SigLIP patches"):
        preset("vla-tiny", vla={"image_size": 40})


@pytest.mark.usefixtures("prefect_harness")
def test_abc_train_model_vla_then_sim_eval_finetune_dagger_and_serving(workspace, tmp_path):
    from abc_core.formats import synthetic
    from abc_core.robot.policy_server import ServedPolicy
    from abc_core.train.checkpoint import load_checkpoint
    from catalog import Catalog
    from flows.dagger_round import dagger_round
    from flows.finetune import finetune
    from flows.prepare_data import prepare_data
    from flows.sim_eval import sim_eval

    synthetic.write_dataset(tmp_path / "demo", episodes=2, seconds=1.0, size=(64, 48))
    prepare_data([str(tmp_path / "demo")], "recorder", "demo", val_fraction=0.5, image_size=64)
    result = CliRunner().invoke(app, ["train", "--model", "vla", "--connector", "xattn-fast", "--steps", "2",
                                      "--batch-size", "2", "--warmup-steps", "1", "--eval-every", "2",
                                      "--checkpoint-every", "2", "--val-batches", "1", "--run-name", "vla-run"])
    assert result.exit_code == 0, result.output
    catalog = Catalog(workspace.catalog_path)
    row = catalog.checkpoint("vla-run/step_0000002")
    assert (row["family"], row["preset"], row["conditioning"]) == ("vla", "vla-tiny", "xattn-fast")
    checkpoint = load_checkpoint(row["path"])
    assert checkpoint.policy.fast is not None  # the FAST tokenizer trained on the run's chunks came along
    assert json.loads(catalog.run("vla-run")["config"])["train"]["grad_clip_value"] == 100.0  # ABC-VLA's recipe

    out = sim_eval(["vla-run/step_0000002"], ["bottles:bottles=1"], trials=1, videos=0, max_seconds=0.5, workers=1)
    assert out["trials_run"] == 1
    assert catalog.rows("SELECT count(*) AS n FROM trials WHERE checkpoint_id = 'vla-run/step_0000002'")[0]["n"] == 1

    tiny = {"steps": 1, "batch_size": 2, "warmup_steps": 1}
    tuned = finetune("vla-run/step_0000002", datasets=["demo"], train=tiny)
    child = catalog.checkpoint(tuned["last"])
    assert (child["family"], child["parent"]) == ("vla", "vla-run/step_0000002")
    assert load_checkpoint(child["path"]).policy.fast.encode(np.zeros((1, 30, 14))) == checkpoint.policy.fast.encode(
        np.zeros((1, 30, 14)))  # the parent's FAST tokenizer, not a new one
    round_ = dagger_round(tuned["last"], episodes=1, train=tiny, eval_trials=1, eval_seconds=1.0, stall_s=1.0,
                          image_size=64)
    assert catalog.checkpoint(round_["new_checkpoint"])["family"] == "vla"

    served = ServedPolicy(row["path"], prompt="put the bottle in the rack")
    assert served.metadata()["policy"] == "abc-vla" and served.metadata()["image_size"] == 64
    images = {role: np.zeros((48, 64, 3), np.uint8) for role in ("top", "left", "right")}
    answer = served.infer({"images": images, "state": np.zeros(14, np.float32)})
    assert answer["actions"].shape == (30, 14) and np.isfinite(answer["actions"]).all()


def test_an_images_tokens_see_each_other_and_the_sequence_is_causal_otherwise():
    policy = vla("xattn").eval()
    b = batch(1)
    other_corner, other_camera = b["images"].clone(), b["images"].clone()
    other_corner[0, 0, :, 48:, 48:] = 255 - other_corner[0, 0, :, 48:, 48:]  # camera 0's last patches
    other_camera[0, 1] = 255 - other_camera[0, 1]  # all of camera 1
    with torch.no_grad():
        states = [policy.context(images, b["state"], ["lift"])[0][0] for images in (b["images"], other_corner,
                                                                                     other_camera)]
    per_image = 16
    assert not torch.allclose(states[0][0], states[1][0])  # camera 0's first token sees its last ones
    assert torch.allclose(states[0][:per_image], states[2][:per_image], atol=1e-6)  # but not camera 1, after it
    assert not torch.allclose(states[0][-1], states[2][-1])  # <action_start> sees every camera


def test_a_folder_at_another_image_size_is_resized_to_the_presets(tmp_path):
    torch.manual_seed(0)
    wide = build_policy(preset("vla-tiny", vla={"image_size": 96}))
    folder = save_vlm_folder(wide, tmp_path / "gemma-96")
    loaded = build_policy(preset("vla-tiny", vlm_weights=str(folder))).eval()  # the preset's 64 px
    embeddings = loaded.vlm.vision_tower.embeddings
    assert embeddings.position_embedding.weight.shape[0] == (64 // 8) ** 2  # from 12 × 12 positions to 8 × 8
    corner = wide.vlm.vision_tower.embeddings.position_embedding.weight.view(12, 12, -1)[0, 0]
    assert torch.allclose(embeddings.position_embedding.weight.view(8, 8, -1)[0, 0], corner, atol=0.5)
    assert wide.vlm.config.vision_config.image_size == 96 and loaded.vlm.config.vision_config.image_size == 64
    assert torch.equal(loaded.vlm.vision_tower.embeddings.patch_embedding.weight,
                       wide.vlm.vision_tower.embeddings.patch_embedding.weight)
    b = batch(1)
    with torch.no_grad():
        states, mask, _ = loaded.context(b["images"], b["state"], ["lift"])
    assert states.shape[1] == 3 * 16 + 1 + 5 + 1 and torch.isfinite(states).all()  # still 16 tokens per image
