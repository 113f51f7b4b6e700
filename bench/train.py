"""Training and inference benchmark: `python -m bench.train [--steps 30] [--no-compile]`.

Measured in one run and printed as tables, with the machine's load at start and end:
1. training samples/s of the `tiny` preset on real cache episodes (synthetic recordings re-encoded by the
   pipeline at 224 px, resized to the tiny ViT's 96 px by the dataset), batch 8, with 0 and 2 DataLoader
   workers, and the share of each step spent waiting for the batch; then with 1 and 2 torch threads, on an idle
   machine and beside a second busy process (torch matmuls on 2 threads, as a second training would run); then
   with 1 thread in fp32 and with the ResNet's convolutions in bf16 (what precision `auto` does on an AMX CPU);
2. inference ms per chunk (10 Euler steps, one observation): vision features computed once and reused by
   every step, against recomputing them at every step; eager against torch.compile of the action head;
3. ABC-VLA's vla-tiny (adaln connector) beside ABC-DiT tiny in the same run, 1 thread: training samples/s with
   k = 1 and k = 8 flow draws per sample, and inference ms per chunk with the VLM's features cached against
   recomputed at every Euler step;
4. per preset, parameter counts (backbone / head / total) and training FLOPs per sample (3 × the forward pass,
   counted by torch.utils.flop_counter on the meta device) beside the paper's xL figures
   (backbone 0.329 + head 0.349 = 0.678 TFLOPs), and ABC-VLA's vla-4b with k = 1 and k = 8.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

from abc_core.data.dataset import ChunkDataset, DataConfig, EpisodeRef, make_loader
from abc_core.data.norm import compute_norm_stats
from abc_core.formats import recorder, synthetic
from abc_core.formats.source import source_uri
from abc_core.models.policy import (
    HEAD_PRESETS,
    ABCPolicy,
    PolicyConfig,
    build_policy,
    count_parameters,
    preset,
    without_environment,
)
from abc_core.models.vit import VIT_PRESETS
from abc_core.models.vla import parameter_split
from abc_core.train.loop import cpu_has_amx_bf16
from abc_core.video.cache import CacheEpisode, write_episode
from bench.machine import machine_load

PAPER_XL = {"backbone": 0.329, "head": 0.349, "total": 0.678}
BUSY = "import torch\ntorch.set_num_threads(2)\na = torch.randn(512, 512)\nwhile True:\n    a = (a @ a).tanh()\n"


def tiny() -> PolicyConfig:
    """The tiny preset as it trains on this benchmark's synthetic episodes, which record no environment state (the
    training loop then drops the auxiliary state target, as here), in joint space like the other policies timed
    here on the same norm stats."""
    return without_environment(preset("tiny", action_space="joint"))


def sized(name: str) -> PolicyConfig:
    """A preset as the size tables count it: the paper's sizes with the DINOv3 ViT-B backbone."""
    return tiny() if name == "tiny" else preset(name, vision=VIT_PRESETS["dinov3-B"])


def cache_episodes(root: Path) -> tuple[list[EpisodeRef], object]:
    folders = synthetic.write_dataset(root / "raw", episodes=3, seconds=6.0, size=(320, 240), seed=7)
    refs = []
    for folder in folders:
        ep = recorder.read(source_uri(folder))
        dest = write_episode(ep, root / "cache" / f"episode_{ep.episode_id}")
        refs.append(EpisodeRef(str(dest), "bench", ep.episode_id, ep.num_steps, ep.prompt, ep.operator_id))
    return refs, compute_norm_stats(CacheEpisode(r.cache_uri).states_actions() for r in refs)


def training_rate(refs, norm, workers: int, steps: int, trunk_dtype: torch.dtype | None = None,
                  config: PolicyConfig | None = None) -> tuple[float, float]:
    """(samples/s, share of the time waiting for data) of `config` (default: the tiny preset) at batch 8."""
    torch.manual_seed(0)
    policy = build_policy(config or tiny())
    if trunk_dtype is not None:
        policy.vision.trunk_dtype = trunk_dtype
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01)
    data = ChunkDataset(refs, norm, DataConfig(image_size=policy.config.image_size))
    sampler = torch.utils.data.RandomSampler(data, replacement=True, num_samples=10**6,
                                             generator=torch.Generator().manual_seed(0))
    batches = iter(make_loader(data, batch_size=8, sampler=sampler, workers=workers))
    next(batches)  # workers started, decoders open
    generator = torch.Generator().manual_seed(1)
    waited = total = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        loss = policy.loss(batch, policy.draw(8, generator))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
        t2 = time.perf_counter()
        waited += t1 - t0
        total += t2 - t0
    return steps * 8 / total, waited / total


def threaded_rate(refs, norm, threads: int, busy: bool, steps: int, trunk_dtype: torch.dtype | None = None,
                  config: PolicyConfig | None = None) -> float:
    """Training samples/s with `threads` torch threads, alone or beside a busy process."""
    other = subprocess.Popen([sys.executable, "-c", BUSY]) if busy else None
    before = torch.get_num_threads()
    try:
        if other:
            time.sleep(2)  # the other process is up and spinning
        torch.set_num_threads(threads)
        return training_rate(refs, norm, 0, steps, trunk_dtype, config)[0]
    finally:
        torch.set_num_threads(before)
        if other:
            other.kill()
            other.wait()


def inference_ms(policy, cached: bool, repeats: int = 5) -> float:
    return 1000 * float(np.median(chunk_seconds(policy, cached, repeats)))


def chunk_seconds(policy, cached: bool, repeats: int = 5, size: int = 96) -> list[float]:
    """Seconds per chunk (after one warm-up) from `size` px views, the vision features computed once or at every
    Euler step."""
    images = torch.randint(0, 255, (1, 3, 3, size, size), dtype=torch.uint8)
    state, prompt = torch.zeros(1, 14), ["throw the plastic bottles into the bin"]
    generator = torch.Generator().manual_seed(0)
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            if cached:
                policy.sample(policy.encode(images, state, prompt), generator=generator)
            else:  # what a runner without the cache does: the encoders run again at every Euler step
                x = torch.randn(1, policy.config.chunk, 14, generator=generator)
                for i in range(10):
                    cond = policy.encode(images, state, prompt)
                    x = x - 0.1 * policy.velocity(x, torch.full((1, policy.config.chunk), 1 - i / 10), cond)
            times.append(time.perf_counter() - t0)
    return times[1:]


def training_tflops(policy, backbone, prompt: str) -> dict[str, float]:
    """Training TFLOPs per sample (3 × forward) of a policy built on the meta device, for one observation of three
    views at its image size: `backbone(batch)` (what counts as the backbone) and the rest of the loss."""
    size, chunk = policy.config.image_size, policy.config.chunk
    batch = {"images": torch.zeros(1, 3, 3, size, size), "state": torch.zeros(1, 14),
             "actions": torch.zeros(1, chunk, 14), "action_is_pad": torch.zeros(1, chunk, dtype=torch.bool),
             "prompt": [prompt], "operator_id": [""], "subtask": [""]}
    with torch.device("cpu"):
        draws = policy.draw(1)
    with FlopCounterMode(display=False) as part:
        backbone(batch)
    with FlopCounterMode(display=False) as whole:
        policy.loss(batch, draws)
    first, total = 3 * part.get_total_flops() / 1e12, 3 * whole.get_total_flops() / 1e12
    return {"backbone": first, "head": total - first, "total": total}


def flops(name: str) -> dict[str, float]:
    """ABC-DiT: the vision backbone on three 224 px views, and the rest."""
    with torch.device("meta"):
        policy = ABCPolicy(sized(name))
        return training_tflops(policy, lambda b: policy.vision(b["images"].flatten(0, 1)), "a prompt")


def vla_flops(draws: int) -> dict[str, float]:
    """vla-4b with `draws` flow draws: the VLM's pass (three 224 px views, the proprio token, a prompt), and the
    rest (connector and head, k times)."""
    with torch.device("meta"):
        policy = build_policy(preset("vla-4b", flow_draws=draws))
        return training_tflops(policy, lambda b: policy.context(b["images"], b["state"], b["prompt"]),
                               "throw the plastic bottles into the bin")


def vla_table(refs, norm, steps: int) -> Table:
    """vla-tiny beside ABC-DiT tiny on one thread: training rate with k = 1 and 8, inference with and without
    the VLM's features cached."""
    table = Table(title="ABC-VLA vla-tiny (adaln) beside ABC-DiT tiny, 1 torch thread")
    for column in ("measure", "value"):
        table.add_column(column)
    for name, config in (("ABC-DiT tiny", tiny()), ("vla-tiny, k = 1", preset("vla-tiny", flow_draws=1)),
                         ("vla-tiny, k = 8", preset("vla-tiny", flow_draws=8))):
        rate = threaded_rate(refs, norm, 1, False, steps, config=config)
        table.add_row(f"training samples/s, {name} (batch 8)", f"{rate:.1f}")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name, config in (("ABC-DiT tiny", tiny()), ("vla-tiny", preset("vla-tiny"))):
            torch.manual_seed(0)
            policy = build_policy(config).eval()
            for cached in (True, False):
                how = "features cached" if cached else "recomputed every step"
                table.add_row(f"inference ms/chunk, {name}, {how}", f"{inference_ms(policy, cached):.1f}")
    finally:
        torch.set_num_threads(before)
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="training steps per measurement")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile measurement")
    args = parser.parse_args()
    console = Console()
    load_start = machine_load()

    speed = Table(title="tiny preset on this CPU")
    for column in ("measure", "value"):
        speed.add_column(column)
    with tempfile.TemporaryDirectory() as tmp:
        refs, norm = cache_episodes(Path(tmp))
        for workers in (0, 2):
            rate, wait = training_rate(refs, norm, workers, args.steps)
            speed.add_row(f"training samples/s, {workers} workers (batch 8)", f"{rate:.1f}")
            speed.add_row(f"share of step time waiting for data, {workers} workers", f"{wait:.0%}")
        for busy in (False, True):
            for threads in (1, 2):
                where = "beside a busy 2-thread process" if busy else "idle machine"
                rate = threaded_rate(refs, norm, threads, busy, args.steps)
                speed.add_row(f"training samples/s, {threads} torch thread{'s' * (threads > 1)}, {where}",
                              f"{rate:.1f}")
        for name, dtype in (("fp32", None), ("the ResNet's convolutions in bf16", torch.bfloat16)):
            rate = threaded_rate(refs, norm, 1, False, args.steps, dtype)
            speed.add_row(f"training samples/s, 1 thread, {name}", f"{rate:.1f}")
        speed.add_row("  (precision auto on this CPU)", "bf16 convolutions" if cpu_has_amx_bf16() else "fp32")
        vla = vla_table(refs, norm, args.steps)
    torch.manual_seed(0)
    policy = ABCPolicy(tiny()).eval()
    speed.add_row("inference ms/chunk, eager, vision features cached", f"{inference_ms(policy, True):.1f}")
    speed.add_row("inference ms/chunk, eager, recomputed every step", f"{inference_ms(policy, False):.1f}")
    if not args.no_compile:
        start = time.perf_counter()
        policy.head = torch.compile(policy.head)
        ms = inference_ms(policy, True)
        speed.add_row("inference ms/chunk, torch.compile(head), cached", f"{ms:.1f}")
        speed.add_row("  (torch.compile warm-up, s)", f"{time.perf_counter() - start:.0f}")
    console.print(speed)
    console.print(vla)

    sizes = Table(title="presets: parameters and training TFLOPs per sample (3 × forward)")
    for column in ("preset", "backbone M", "head M", "total M", "backbone TF", "head TF", "total TF"):
        sizes.add_column(column)
    for name in HEAD_PRESETS:
        with torch.device("meta"):
            p = ABCPolicy(sized(name))
        backbone, total = count_parameters(p.vision), count_parameters(p)
        text = count_parameters(p.text)
        f = flops(name)
        sizes.add_row(name, f"{backbone / 1e6:.1f}", f"{(total - backbone - text) / 1e6:.1f}", f"{total / 1e6:.1f}",
                      f"{f['backbone']:.3f}", f"{f['head']:.3f}", f"{f['total']:.3f}")
    sizes.add_row("paper xL", "85.7", "1930", "2016", *(f"{PAPER_XL[k]:.3f}" for k in ("backbone", "head", "total")))
    with torch.device("meta"):
        split = parameter_split(build_policy(preset("vla-4b")))
    for draws in (1, 8):
        f = vla_flops(draws)
        sizes.add_row(f"vla-4b, k = {draws}", f"{split['backbone'] / 1e6:.0f}", f"{split['head'] / 1e6:.1f}",
                      f"{split['total'] / 1e6:.0f}", f"{f['backbone']:.3f}", f"{f['head']:.3f}", f"{f['total']:.3f}")
    console.print(sizes)
    console.print(f"machine load (1/5/15 min) at start {load_start}, at end {machine_load()}; "
                  f"torch threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
