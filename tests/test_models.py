"""ABC-DiT: preset sizes against the paper's, pretrained-weight layouts, RoPE, the ResNet backbone, cached prompt
embeddings, flow matching with RTC."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from abc_core.models.dit import HeadConfig
from abc_core.models.policy import (
    CONDITIONINGS,
    ABCPolicy,
    PolicyConfig,
    compose_prompt,
    count_parameters,
    head_parameters,
    preset,
)
from abc_core.models.resnet import ResNet, ResNetConfig, SpatialSoftmax
from abc_core.models.text import ClipTokenizer, byte_characters, load_clip_text
from abc_core.models.vit import CLIP_MEAN, CLIP_STD, VIT_PRESETS, Rope2D, ViT, ViTConfig
from abc_core.models.weights import WeightsError, load_vision

PAPER_HEADS = {"S": 153e6, "B": 290e6, "L": 746e6, "xL": 1.93e9}


@pytest.mark.parametrize("name", list(PAPER_HEADS))
def test_presets_match_the_papers_sizes(name):
    with torch.device("meta"):
        policy = ABCPolicy(preset(name, vision=VIT_PRESETS["dinov3-B"]))
    assert abs(head_parameters(policy) / PAPER_HEADS[name] - 1) < 0.05
    assert abs(count_parameters(policy.vision) / 85.7e6 - 1) < 0.01  # DINOv3 ViT-B/16, as the FLOPs table says


def test_a_preset_takes_fields_of_its_backbone_as_a_dict_and_keeps_its_own_for_none():
    config = preset("tiny", vision={"mean": (0.5, 0.5, 0.5)}, conditioning="xattn")
    assert config.vision == replace(preset("tiny").vision, mean=(0.5, 0.5, 0.5)) and config.conditioning == "xattn"
    assert preset("tiny", conditioning=None).conditioning == "estimate"  # a CLI option or flow argument left unset
    assert preset("S", conditioning=None).conditioning == "xattn"


def small_vit(**kw) -> ViT:
    torch.manual_seed(0)
    config = ViTConfig(image_size=32, patch=8, width=128, depth=2, heads=2, **kw)
    vit = ViT(config).eval()
    with torch.no_grad():  # random, non-trivial values everywhere (LayerScale and norms too)
        for p in vit.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return vit


def dinov3_official(vit: ViT) -> dict:
    state = {k: v.clone() for k, v in vit.state_dict().items()}
    state["rope_embed.periods"] = state.pop("rope.periods")
    state["mask_token"] = torch.zeros(1, vit.width)
    for n in range(vit.config.depth):
        mask = torch.ones(3 * vit.width)
        mask[vit.width: 2 * vit.width] = 0
        state[f"blocks.{n}.attn.qkv.bias_mask"] = mask
        state[f"blocks.{n}.attn.qkv.bias"][vit.width: 2 * vit.width] = 7.0  # masked out: must not matter
    return state


def test_dinov3_checkpoints_load_in_the_official_and_the_hugging_face_layouts(tmp_path):
    vit = small_vit(registers=4, layerscale=1e-5, eps=1e-5, position="rope")
    with torch.no_grad():  # DINOv3 has no key bias (its checkpoint masks it out)
        for block in vit.blocks:
            block.attn.qkv.bias[vit.width: 2 * vit.width] = 0
    images = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        want_cls, want_patches = vit(images)
    official = dinov3_official(vit)
    torch.save({"model": official}, tmp_path / "dinov3.pth")
    loaded = load_vision(tmp_path / "dinov3.pth", image_size=32).eval()
    assert (loaded.config.registers, loaded.config.position, loaded.config.depth) == (4, "rope", 2)
    with torch.no_grad():
        cls, patches = loaded(images)
    assert torch.allclose(cls, want_cls, atol=1e-5) and torch.allclose(patches, want_patches, atol=1e-5)

    hf, w = {}, vit.width
    s = vit.state_dict()
    hf.update({"embeddings.cls_token": s["cls_token"], "embeddings.register_tokens": s["storage_tokens"],
               "embeddings.mask_token": torch.zeros(1, 1, w), "embeddings.patch_embeddings.weight":
               s["patch_embed.proj.weight"], "embeddings.patch_embeddings.bias": s["patch_embed.proj.bias"],
               "norm.weight": s["norm.weight"], "norm.bias": s["norm.bias"]})
    for n in range(2):
        b, a = f"blocks.{n}.", f"layer.{n}."
        q, k, v = s[b + "attn.qkv.weight"].chunk(3)
        qb, _, vb = s[b + "attn.qkv.bias"].chunk(3)
        hf.update({a + "attention.q_proj.weight": q, a + "attention.k_proj.weight": k,
                   a + "attention.v_proj.weight": v, a + "attention.q_proj.bias": qb, a + "attention.v_proj.bias": vb,
                   a + "attention.o_proj.weight": s[b + "attn.proj.weight"],
                   a + "attention.o_proj.bias": s[b + "attn.proj.bias"],
                   a + "layer_scale1.lambda1": s[b + "ls1.gamma"], a + "layer_scale2.lambda1": s[b + "ls2.gamma"]})
        for theirs, mine in (("mlp.up_proj", "mlp.fc1"), ("mlp.down_proj", "mlp.fc2"), ("norm1", "norm1"),
                             ("norm2", "norm2")):
            hf[a + theirs + ".weight"], hf[a + theirs + ".bias"] = s[b + mine + ".weight"], s[b + mine + ".bias"]
    save_file({k: v.contiguous() for k, v in hf.items()}, str(tmp_path / "hf.safetensors"))
    with torch.no_grad():
        cls, _ = load_vision(tmp_path / "hf.safetensors", image_size=32).eval()(images)
    assert torch.allclose(cls, want_cls, atol=1e-5)


def clip_vision_hf(vit: ViT) -> dict:
    s, w = vit.state_dict(), vit.width
    out = {"vision_model.embeddings.class_embedding": s["cls_token"].view(w),
           "vision_model.embeddings.patch_embedding.weight": s["patch_embed.proj.weight"],
           "vision_model.embeddings.position_embedding.weight": s["pos_embed"][0],
           "vision_model.pre_layrnorm.weight": s["pre_norm.weight"],
           "vision_model.pre_layrnorm.bias": s["pre_norm.bias"],
           "vision_model.post_layernorm.weight": s["norm.weight"], "vision_model.post_layernorm.bias": s["norm.bias"],
           "visual_projection.weight": torch.zeros(16, w), "logit_scale": torch.tensor(2.0)}
    for n in range(vit.config.depth):
        b, a = f"blocks.{n}.", f"vision_model.encoder.layers.{n}."
        for part in ("weight", "bias"):
            for name, chunk in zip("qkv", s[b + f"attn.qkv.{part}"].chunk(3), strict=True):
                out[a + f"self_attn.{name}_proj.{part}"] = chunk
            for theirs, mine in (("self_attn.out_proj", "attn.proj"), ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2"),
                                 ("layer_norm1", "norm1"), ("layer_norm2", "norm2")):
                out[a + f"{theirs}.{part}"] = s[b + f"{mine}.{part}"]
    return out


def test_clip_vision_weights_load_from_the_hugging_face_layout(tmp_path):
    vit = small_vit(eps=1e-5, pre_norm=True, activation="quick_gelu", patch_bias=False, mean=CLIP_MEAN, std=CLIP_STD)
    images = torch.rand(2, 3, 32, 32)
    with torch.no_grad():
        want, _ = vit(images)
    save_file({k: v.contiguous() for k, v in clip_vision_hf(vit).items()}, str(tmp_path / "clip.safetensors"))
    loaded = load_vision(tmp_path / "clip.safetensors").eval()
    assert loaded.config.image_size == 32 and loaded.config.activation == "quick_gelu"  # read from the tensors
    with torch.no_grad():
        got, _ = loaded(images)
    assert torch.allclose(got, want, atol=1e-5)
    save_file({"something.else": torch.zeros(3)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(WeightsError, match="other.safetensors|unrecognised"):
        load_vision(tmp_path / "other.safetensors")


def test_rope_scores_depend_on_relative_position_only():
    rope = Rope2D(head_dim=16, base=100.0, prefix=0)
    sin, cos = rope.angles(4, 4)
    torch.manual_seed(1)
    q, k = torch.randn(16), torch.randn(16)

    def score(i, j):  # patch i's query against patch j's key
        qs, ks = q.expand(16, 16).clone(), k.expand(16, 16).clone()
        return (rope.rotate(qs, sin, cos)[i] @ rope.rotate(ks, sin, cos)[j]).item()

    assert score(0, 5) == pytest.approx(score(5, 10), abs=1e-4)  # the same (1 row, 1 column) step
    assert score(0, 5) != pytest.approx(score(0, 6), abs=1e-3)
    assert torch.allclose(rope.rotate(q.expand(16, 16), sin, cos).norm(dim=-1), q.norm().expand(16))


def tiny_clip_folder(tmp_path, width=64):
    chars = list(byte_characters().values())
    vocab = chars + [c + "</w>" for c in chars]
    merges = [("t", "h"), ("th", "e</w>"), ("c", "a"), ("ca", "t</w>")]
    vocab += ["".join(m) for m in merges] + ["<|startoftext|>", "<|endoftext|>"]
    (tmp_path / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(vocab)}))
    (tmp_path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    torch.manual_seed(0)
    n, s = len(vocab), {}
    s["text_model.embeddings.token_embedding.weight"] = torch.randn(n, width) * 0.1
    s["text_model.embeddings.position_embedding.weight"] = torch.randn(77, width) * 0.1
    for part, shape in (("weight", (width, width)), ("bias", (width,))):
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            s[f"text_model.encoder.layers.0.self_attn.{proj}.{part}"] = torch.randn(shape) * 0.1
    s["text_model.encoder.layers.0.mlp.fc1.weight"] = torch.randn(4 * width, width) * 0.1
    s["text_model.encoder.layers.0.mlp.fc1.bias"] = torch.zeros(4 * width)
    s["text_model.encoder.layers.0.mlp.fc2.weight"] = torch.randn(width, 4 * width) * 0.1
    s["text_model.encoder.layers.0.mlp.fc2.bias"] = torch.zeros(width)
    for norm in ("encoder.layers.0.layer_norm1", "encoder.layers.0.layer_norm2", "final_layer_norm"):
        s[f"text_model.{norm}.weight"], s[f"text_model.{norm}.bias"] = torch.ones(width), torch.zeros(width)
    s["text_projection.weight"] = torch.randn(32, width) * 0.1
    save_file(s, str(tmp_path / "model.safetensors"))
    return vocab


def test_clip_bpe_and_text_encoder_from_a_local_folder(tmp_path):
    vocab = tiny_clip_folder(tmp_path)
    ids = {t: i for i, t in enumerate(vocab)}
    tok = ClipTokenizer.from_folder(tmp_path)
    assert tok.encode("The  CAT!") == [ids["the</w>"], ids["cat</w>"], ids["!</w>"]]
    assert tok.encode("tea") == [ids["t"], ids["e"], ids["a</w>"]]  # no merge applies
    text = load_clip_text(tmp_path)
    a, b = text(["the cat", "the cat and more words"]), text(["the cat"])
    assert a.shape == (2, 32) and torch.allclose(a[0], b[0], atol=1e-6)  # causal: padding never leaks back
    assert not torch.allclose(a[0], a[1])


def test_conditioning_dropout_rates_and_prompts(monkeypatch):
    policy = micro_policy()
    draws = policy.draw(20_000, torch.Generator().manual_seed(0))
    assert abs(draws.operator.float().mean() - 0.2) < 0.01 and abs(draws.subtask.float().mean() - 0.2) < 0.01
    assert abs(draws.drop_proprio.float().mean() - 0.1) < 0.01
    assert compose_prompt("fold", "op-1", "grasp") == "fold; operator: op-1; subtask: grasp"
    seen = []
    original = policy.encode
    monkeypatch.setattr(policy, "encode",
                        lambda i, s, prompts, *rest: seen.extend(prompts) or original(i, s, prompts, *rest))
    data = batch(b=64)
    data["subtask"] = ["grasp"] * 32 + [""] * 32  # the second half is not annotated
    policy.loss(data, policy.draw(64, torch.Generator().manual_seed(1)))
    assert any("subtask: grasp" in p for p in seen[:32]) and not any("subtask" in p for p in seen[32:])
    assert any("operator: op" in p for p in seen) and any(p == "task" for p in seen)


def micro_policy(**kw) -> ABCPolicy:
    torch.manual_seed(0)
    config = PolicyConfig(vision=ViTConfig(image_size=32, patch=16, width=32, depth=1, heads=2),
                          head=HeadConfig(64, 2, 4), text_dim=32, chunk=8, max_prefix=3, **kw)
    return ABCPolicy(config)


def batch(b=4, chunk=8):
    g = torch.Generator().manual_seed(3)
    return {"images": torch.randint(0, 255, (b, 3, 3, 32, 32), dtype=torch.uint8, generator=g),
            "state": torch.randn(b, 14, generator=g), "actions": torch.randn(b, chunk, 14, generator=g),
            "action_is_pad": torch.zeros(b, chunk, dtype=torch.bool), "prompt": ["task"] * b,
            "operator_id": ["op"] * b, "subtask": [""] * b}


def test_rtc_prefix_tokens_get_time_zero_and_clean_actions(monkeypatch):
    policy = micro_policy()
    seen = {}
    original = policy.velocity

    def spy(x_t, t, cond):
        seen["x_t"], seen["t"] = x_t.detach(), t.detach()
        return original(x_t, t, cond)

    monkeypatch.setattr(policy, "velocity", spy)
    data = batch(b=64)
    policy.loss(data, policy.draw(64, torch.Generator().manual_seed(0)))
    t, x_t, a = seen["t"], seen["x_t"], data["actions"]
    prefix = (t == 0).sum(1)
    assert set(prefix.tolist()) == {0, 1, 2, 3}  # d drawn from 0..max_prefix
    for i, d in enumerate(prefix.tolist()):
        assert (t[i, d:] == t[i, d]).all() and t[i, d] > 0  # one flow time for the postfix
        assert (x_t[i, :d] - a[i, :d]).abs().max() < 0.3 if d else True  # clean plus 0.05 noise


def test_time_convention_is_one_for_noise():
    policy = micro_policy()
    actions = torch.randn(3, 8, 14)
    draws = policy.draw(3, torch.Generator().manual_seed(0))
    draws.prefix_len.zero_()
    draws.t.fill_(1.0)
    x_t, t_tok, target, _ = policy.flow_inputs(actions, draws)
    noise = draws.noise[:, 0]  # one draw per sample
    assert torch.equal(x_t, noise) and torch.equal(target, noise - actions) and (t_tok == 1).all()
    draws.t.fill_(0.0)
    assert torch.equal(policy.flow_inputs(actions, draws)[0], actions)


def test_the_loss_ignores_prefix_targets(monkeypatch):
    policy = micro_policy()
    data = batch(b=16)
    draws = policy.draw(16, torch.Generator().manual_seed(2))
    draws.prefix_len.fill_(3)
    base = policy.loss(data, draws).item()
    original = policy.flow_inputs

    def shifted(region: str):
        def inputs(actions, d):
            x_t, t_tok, target, in_prefix = original(actions, d)
            where = in_prefix if region == "prefix" else ~in_prefix
            return x_t, t_tok, torch.where(where[..., None], target + 100.0, target), in_prefix
        return inputs

    monkeypatch.setattr(policy, "flow_inputs", shifted("prefix"))
    assert policy.loss(data, draws).item() == pytest.approx(base, rel=1e-6)
    monkeypatch.setattr(policy, "flow_inputs", shifted("postfix"))
    assert policy.loss(data, draws).item() > base + 100


@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_k_flow_draws_share_one_encoding_and_average_their_losses(monkeypatch, conditioning):
    """k draws per sample: the encoder runs once per observation, and the loss is the mean of the k losses each
    draw would give alone (the same draws, with the same weights, in a one-draw policy)."""
    torch.manual_seed(0)
    reads_estimate = {"environment_input": True, "aux_state_weight": 1.0, "environment_dim": 3}
    policy = micro_policy(flow_draws=4, conditioning=conditioning,
                          **(reads_estimate if conditioning == "estimate" else {}))
    data = batch(b=6)
    draws = policy.draw(6, torch.Generator().manual_seed(5))
    assert draws.noise.shape == (6, 4, 8, 14) and draws.t.shape == (6, 4) and draws.operator.shape == (6,)
    encoded = []
    original = policy.vision.forward
    monkeypatch.setattr(policy.vision, "forward", lambda x: encoded.append(len(x)) or original(x))
    loss = policy.loss(data, draws)
    assert encoded == [6 * 3]  # one pass over each sample's three cameras, not one per draw
    single = replace(policy.config, flow_draws=1)
    policy.config = single
    alone = [policy.loss(data, replace(draws, **{f: getattr(draws, f)[:, j: j + 1] for f in (
        "noise", "t", "prefix_len", "jitter")})) for j in range(4)]
    assert loss.item() == pytest.approx(torch.stack(alone).mean().item(), rel=1e-5)
    with pytest.raises(ValueError, match="flow_draws"):
        replace(single, flow_draws=0)


def test_flow_matching_learns_a_chunk_and_the_sampler_pins_the_prefix():
    policy = micro_policy(conditioning="adaln", p_drop_proprio=0.0)
    data = batch()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)

    def action_error():
        with torch.no_grad():
            cond = policy.encode(data["images"], data["state"], data["prompt"])
            return (policy.sample(cond, generator=torch.Generator().manual_seed(1)) - data["actions"]).norm(
                dim=-1).mean().item()

    before = action_error()
    for _ in range(200):
        loss = policy.loss(data, policy.draw(4, g))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = action_error()
    assert after < 0.35 * before, (before, after)  # 10 Euler steps from noise land near the true chunks
    with torch.no_grad():
        cond = policy.encode(data["images"], data["state"], data["prompt"])
        prefix = torch.randn(4, 3, 14)
        assert torch.equal(policy.sample(cond, prefix)[:, :3], prefix)


def test_config_round_trips_through_json():
    config = replace(preset("tiny"), conditioning="adaln")
    assert PolicyConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="conditioning"):
        PolicyConfig(conditioning="film")


def test_config_of_a_resnet_policy_round_trips_and_refuses_vit_weights():
    config = preset("tiny", backbone="resnet")
    assert config.vision.kind == "resnet"
    assert PolicyConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="ViT backbone"):
        replace(config, vision_weights="dinov3.pth")
    with pytest.raises(ValueError, match="backbone 'cnn'"):
        preset("tiny", backbone="cnn")
    with pytest.raises(ValueError, match="summary 'keypoints' with readout 'attention'"):
        ResNetConfig(readout="attention", summary="keypoints")


def test_spatial_softmax_finds_where_a_feature_is():
    readout = SpatialSoftmax(channels=2, keypoints=1, width=8)
    with torch.no_grad():
        readout.score.weight.zero_()
        readout.score.bias.zero_()
        readout.score.weight[0, 0] = 50.0  # keypoint 0 scores channel 0
    where = {}
    readout.proj.register_forward_hook(lambda m, args, out: where.update(xy=args[0][0, 0, :2]))
    features = torch.zeros(1, 2, 5, 9)
    features[0, 0, 1, 6] = 1.0  # row 1 of 5, column 6 of 9
    readout(features)
    assert torch.allclose(where["xy"], torch.tensor([6 / 8 * 2 - 1, 1 / 4 * 2 - 1]), atol=1e-3)  # (x, y) in [-1, 1]


def test_the_keypoint_summary_says_where_each_keypoint_is():
    """Two keypoints that swap places: the tokens' mean cannot tell the two images apart, the keypoint summary
    can."""
    net = ResNet(ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=2, width=16, summary="keypoints"))
    left_right = torch.tensor([[[-0.5, 0.0], [0.5, 0.0]]])

    def summaries() -> list[torch.Tensor]:  # keypoint 0 left and 1 right, then swapped; same features at both
        out = []
        for where in (left_right, left_right.flip(1)):
            net.readout.forward = lambda features, where=where: (
                net.readout.proj(torch.cat([where, torch.ones(1, 2, 16)], -1)), where)
            with torch.no_grad():
                out.append(net(torch.rand(1, 3, 32, 32))[0])
        return out

    assert not torch.allclose(*summaries(), atol=1e-3)
    net.config = replace(net.config, summary="mean")
    assert torch.allclose(*summaries(), atol=1e-5)


def bar(degrees: float, side: int = 33, length: float = 12.0) -> torch.Tensor:
    """(1, 1, side, side) features: a 3-cell-wide bar through the map's centre, `degrees` from the x axis (anticlockwise
    with rows counted upwards)."""
    ys, xs = torch.meshgrid(torch.arange(side) - side // 2, torch.arange(side) - side // 2, indexing="ij")
    t = np.radians(degrees)
    along, across = xs * np.cos(t) - ys * np.sin(t), xs * np.sin(t) + ys * np.cos(t)
    return ((along.abs() <= length / 2) & (across.abs() <= 1)).float()[None, None]


def test_the_moments_summary_says_which_way_an_elongated_feature_lies():
    """Bars through the same centre at four angles: the keypoint's mean position is the same for all of them, its
    attention's spread gives each one's axis as (cos 2ψ, sin 2ψ) (rows run down the image, so ψ turns clockwise)."""
    readout = SpatialSoftmax(channels=1, keypoints=1, width=8, moments=True)
    with torch.no_grad():
        readout.score.weight.fill_(30.0)
        readout.score.bias.zero_()
    for degrees in (0, 30, 90, 135):
        _, where = readout(bar(degrees))
        x, y, cos2, sin2, log_spread = where[0, 0].tolist()
        assert abs(x) < 1e-3 and abs(y) < 1e-3
        assert math.hypot(cos2, sin2) > 0.8  # elongated: the bar is four times longer than wide
        turned = np.degrees(0.5 * math.atan2(sin2, cos2))
        assert abs((turned + degrees + 90) % 180 - 90) < 3, (degrees, turned)
    _, dot = readout(bar(0, length=2))  # 3 × 3 cells
    assert math.hypot(*dot[0, 0, 2:4].tolist()) < 0.05  # a round blob has no axis
    net = ResNet(ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=3, width=16, summary="moments"))
    assert net.summary_width == 15 and net(torch.rand(2, 3, 32, 32))[0].shape == (2, 15)


def bright_squares(b: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(b, 3 cameras, 3, 32, 32) uint8 images of one bright 4×4 square each, and the squares' (x, y) scaled to
    about [-1.6, 1.6]."""
    xy = torch.randint(2, 28, (b, 2), generator=g)
    images = torch.zeros(b, 3, 3, 32, 32, dtype=torch.uint8)
    for i, (x, y) in enumerate(xy.tolist()):
        images[i, :, :, y - 2: y + 2, x - 2: x + 2] = 255
    return images, (xy.float() - 15) / 8


def fit(policy: ABCPolicy, batches, g: torch.Generator, steps: int) -> None:
    """`steps` AdamW steps (LR 1e-3) on `batches(16)`, with flow draws from `g`."""
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for _ in range(steps):
        loss = policy.loss(batches(16), policy.draw(16, g))
        opt.zero_grad()
        loss.backward()
        opt.step()


def mean_spread(x: torch.Tensor) -> float:
    """The mean error of predicting the batch mean: what a model that ignores its input scores."""
    return (x - x.mean(0)).norm(dim=-1).mean().item()


@pytest.mark.parametrize(("conditioning", "summary"), [("xattn", "mean"), ("adaln", "keypoints")])
def test_a_resnet_policy_learns_actions_that_depend_on_where_an_object_is(conditioning, summary):
    """The action is the position of a bright square: only a backbone that locates it can fit the chunks, through
    the pooled tokens (xattn) or the keypoint summary alone (adaln). (Flow times drawn towards noise, as the tiny
    recipe does: with uniform times this takes several times the steps.)"""
    torch.manual_seed(0)
    vision = ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=8, width=32, summary=summary)
    policy = ABCPolicy(PolicyConfig(conditioning=conditioning, vision=vision, head=HeadConfig(64, 2, 4), text_dim=32,
                                    chunk=8, max_prefix=3, p_drop_proprio=0.0, time_alpha=3.0))
    g = torch.Generator().manual_seed(3)

    def squares(b):
        images, xy = bright_squares(b, g)
        actions = xy[:, None, :].repeat(1, 8, 7)  # (b, chunk, 14)
        return {**batch(b), "images": images, "state": torch.zeros(b, 14), "actions": actions}

    test = squares(32)

    def action_error():
        with torch.no_grad():
            cond = policy.encode(test["images"], test["state"], test["prompt"])
            return (policy.sample(cond, generator=torch.Generator().manual_seed(1)) - test["actions"]).norm(
                dim=-1).mean().item()

    spread = mean_spread(test["actions"])
    fit(policy, squares, g, steps=600)
    assert action_error() < 0.4 * spread, (action_error(), spread)


def test_a_frozen_prompt_encoder_runs_once_per_prompt_and_its_projection_still_learns(monkeypatch):
    policy = micro_policy()
    calls = []
    original = policy.text.forward
    monkeypatch.setattr(policy.text, "forward", lambda texts: calls.append(list(texts)) or original(texts))
    data = batch(b=8)
    data["prompt"] = ["pick", "place"] * 4
    policy.text.requires_grad_(False)
    for seed in range(3):
        policy.loss(data, policy.draw(8, torch.Generator().manual_seed(seed))).backward()
    distinct = {p for texts in calls for p in texts}
    assert sum(map(len, calls)) == len(distinct) <= 6  # every prompt variant once, however many steps
    assert policy.text_proj.weight.grad is not None
    assert all(p.grad is None for p in policy.text.parameters())
    cached = policy.prompt_embeddings(["pick"])
    with torch.no_grad():
        original(["pick"])  # same weights: the cache holds what the encoder computes
        for p in policy.text.parameters():
            p.add_(1.0)
    policy.load_state_dict(policy.state_dict())  # new weights clear the cache
    assert not torch.allclose(policy.prompt_embeddings(["pick"]), cached)
    policy.text.requires_grad_(True)  # a trained encoder runs at every step
    calls.clear()
    policy.loss(data, policy.draw(8, torch.Generator().manual_seed(0)))
    policy.loss(data, policy.draw(8, torch.Generator().manual_seed(0)))
    assert len(calls) == 2


@pytest.mark.parametrize("conditioning, vector_sees_images, memory", [
    ("xattn", False, True), ("adaln", True, False), ("both", True, True)])
def test_where_the_images_reach_the_head(conditioning, vector_sees_images, memory):
    """The AdaLN conditioning vector depends on the images with adaln and both; the cross-attention memory exists
    with xattn and both."""
    policy = micro_policy(conditioning=conditioning).eval()
    one, other = batch(b=2), batch(b=2)
    other["images"] = 255 - one["images"]
    with torch.no_grad():
        a = policy.encode(one["images"], one["state"], one["prompt"])
        b = policy.encode(other["images"], one["state"], one["prompt"])
    assert (not torch.allclose(a.vector, b.vector)) == vector_sees_images
    assert (a.memory is not None) == memory
    assert policy.head.blocks[0].cross == memory


def test_the_auxiliary_action_loss_reaches_the_vision_encoder_from_the_first_step():
    """Through the head, the images reach the loss only once its zero-initialised AdaLN gates have grown; the
    auxiliary regression from the camera summaries gives the encoder a gradient at once. Training only: the
    val loss stays the flow loss."""
    data, draws = batch(), micro_policy().draw(4, torch.Generator().manual_seed(0))
    grads = {}
    for weight in (0.0, 1.0):
        policy = micro_policy(aux_action_weight=weight).train()
        policy.loss(data, draws).backward()
        grads[weight] = policy.vision.patch_embed.proj.weight.grad.abs().sum().item()
    assert grads[0.0] == 0.0 < grads[1.0]
    with torch.no_grad():
        assert policy.eval().loss(data, draws) == micro_policy().eval().loss(data, draws)
    with pytest.raises(ValueError, match="aux_action_weight"):
        PolicyConfig(aux_action_weight=-1.0)


def test_the_environment_state_loss_teaches_the_encoder_where_an_object_is():
    """Regressing the recorded environment state (here the square's position) from the camera summaries: the
    encoder learns to find the square from that target alone (the actions are zeros and say nothing), and a
    sample without a recorded state adds nothing to the loss."""
    torch.manual_seed(0)
    vision = ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=8, width=32, summary="keypoints")
    policy = ABCPolicy(PolicyConfig(conditioning="adaln", vision=vision, head=HeadConfig(32, 1, 2), text_dim=32,
                                    chunk=8, max_prefix=3, aux_state_weight=1.0, environment_dim=2)).train()
    g = torch.Generator().manual_seed(3)

    def squares(b):
        images, xy = bright_squares(b, g)
        return {**batch(b), "images": images, "state": torch.zeros(b, 14), "actions": torch.zeros(b, 8, 14),
                "environment_state": xy, "has_environment_state": torch.ones(b, dtype=torch.bool)}

    test = squares(32)

    def state_error():
        with torch.no_grad():
            cond = policy.encode(test["images"], test["state"], test["prompt"])
            return (cond.environment - test["environment_state"]).norm(dim=-1).mean().item()

    spread = mean_spread(test["environment_state"])
    fit(policy, squares, g, steps=300)
    assert state_error() < 0.4 * spread, (state_error(), spread)

    data, draws = squares(4), policy.draw(4, torch.Generator().manual_seed(0))
    unknown = {**data, "environment_state": torch.randn(4, 2),
               "has_environment_state": torch.zeros(4, dtype=torch.bool)}
    without = {k: v for k, v in data.items() if k not in ("environment_state", "has_environment_state")}
    with torch.no_grad():
        assert policy.loss(unknown, draws) == policy.loss(without, draws) != policy.loss(data, draws)
        assert policy.eval().loss(data, draws) == policy.loss(without, draws)  # validation: the flow loss alone
    with pytest.raises(ValueError, match="environment_dim 0"):
        ABCPolicy(PolicyConfig(aux_state_weight=1.0))


def test_the_head_is_conditioned_on_the_estimated_environment_state_or_in_training_on_the_recorded_one():
    """With environment_input the conditioning takes the state estimated from the images; in training, a draw
    with true_environment gives it the recorded state instead (teacher forcing), row by row."""
    torch.manual_seed(0)
    vision = ResNetConfig(image_size=32, widths=(8, 16), blocks=(1, 1), keypoints=8, width=32, summary="keypoints")
    policy = ABCPolicy(PolicyConfig(conditioning="adaln", vision=vision, head=HeadConfig(32, 1, 2), text_dim=32,
                                    chunk=8, max_prefix=3, aux_state_weight=1.0, environment_dim=2,
                                    environment_input=True)).eval()
    images, xy = bright_squares(3, torch.Generator().manual_seed(1))
    state, prompts = torch.zeros(3, 14), ["p"] * 3
    with torch.no_grad():
        deployed = policy.encode(images, state, prompts)
        recorded = xy.clone()
        recorded[1] = float("nan")  # row 1 keeps its estimate
        taught = policy.encode(images, state, prompts, true_environment=recorded)
        same = policy.encode(images, state, prompts, true_environment=deployed.environment)
    assert torch.allclose(same.vector, deployed.vector)
    assert torch.allclose(taught.vector[1], deployed.vector[1])
    assert not torch.allclose(taught.vector[[0, 2]], deployed.vector[[0, 2]])
    assert torch.equal(taught.environment, deployed.environment)  # the estimate itself is what the aux loss trains
    assert deployed.images.shape == (3, 3 * policy.vision.summary_width)  # the raw summaries the aux heads read

    draws = policy.draw(3, torch.Generator().manual_seed(0))
    draws.true_environment[:] = torch.tensor([True, False, True])
    data = {**batch(3), "images": images, "environment_state": xy,
            "has_environment_state": torch.tensor([True, True, False])}
    assert torch.equal(policy.teacher_environment(data, draws).isnan().any(-1), torch.tensor([False, True, True]))
    with pytest.raises(ValueError, match="environment_input needs aux_state_weight"):
        PolicyConfig(environment_input=True)
