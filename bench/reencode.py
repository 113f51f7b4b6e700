"""Re-encode benchmark: `python -m bench.reencode [--seconds 60] [--quick]`.

It encodes one synthetic stacked episode (224×672 RGB, 30 fps, moving shapes plus mild noise, generated once
in memory) with our encoder (`abc_core.video.encode.encode_video`, PyAV + libx264) and with the `ffmpeg` command
line fed the same raw frames on stdin, both with the cache's x264 settings (crf 18, preset fast, GOP 30, no
B-frames, time base 1/15360, +faststart), at x264 threads=1 and threads=auto; each output is checked with
`verify_cache_video`. It also times the checker itself and the whole per-episode path `write_episode`
(letterbox three 640×480 cameras, stack, encode, verify, write metadata).

The catalog's query latency at ABC-130K's size is `bench.catalog`'s.

Everything is measured in the same run and printed as one table, with the machine's load at start and end.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import av
import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from abc_core import layout
from abc_core.episode import Episode, EpisodeError
from abc_core.video.cache import VIDEO, verify_cache_video, write_episode
from abc_core.video.encode import X264_PARAMS, EncoderSettings, encode_video
from bench.machine import machine_load

REPEATS = 3  # timed runs per encode measurement (median reported)
CAMERA_WIDTH, CAMERA_HEIGHT = 640, 480  # source cameras for the write_episode row
SOURCE_POOL = 90  # distinct source frames per camera, cycled (3 s; keeps 60 s of 3 cameras out of memory)
STACK_WIDTH, STACK_HEIGHT = layout.IMAGE_SIZE, layout.IMAGE_SIZE * len(layout.CAMERA_ROLES)

log = Console(stderr=True)


@dataclass
class Row:
    part: str
    what: str
    threads: str = ""
    median: str = ""
    unit: str = ""
    output: str = ""
    notes: str = ""


def threads_label(threads: int) -> str:
    return "auto" if threads == 0 else str(threads)


# -- part 1: re-encode ---------------------------------------------------------------------------------------------
def synthetic_frames(n: int, width: int, height: int, seed: int) -> np.ndarray:
    """(n, height, width, 3) uint8: a colour gradient with eight shapes moving on smooth paths, plus noise in
    0..7 per channel so that x264 has texture to code."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    background = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 96)], axis=-1).astype(np.uint8)
    shapes = [(rng.uniform(0, 2 * np.pi, 2), rng.uniform(0.3, 1.5, 2), tuple(int(c) for c in rng.integers(0, 256, 3)),
               int(rng.integers(10, width // 5))) for _ in range(8)]
    out = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        frame = background.copy()
        t = i / layout.FPS
        for k, (phase, speed, color, size) in enumerate(shapes):
            x = int((0.5 + 0.4 * np.sin(speed[0] * t + phase[0])) * width)
            y = int((0.5 + 0.4 * np.sin(speed[1] * t + phase[1])) * height)
            if k % 2:
                cv2.circle(frame, (x, y), size, color, -1)
            else:
                cv2.rectangle(frame, (x - size, y - size // 2), (x + size, y + size // 2), color, -1)
        out[i] = cv2.add(frame, rng.integers(0, 8, frame.shape, dtype=np.uint8))
    return out


def ensure_ffmpeg() -> str:
    """The installed ffmpeg's version line, installing Debian's package first if there is none."""
    if shutil.which("ffmpeg") is None:
        log.print("ffmpeg not found: installing Debian's ffmpeg (apt-get update && apt-get install ffmpeg)")
        subprocess.run("apt-get update -qq && apt-get install -y -qq ffmpeg", shell=True, check=True)
    version = subprocess.run(["ffmpeg", "-version"], capture_output=True, text=True, check=True).stdout
    return version.splitlines()[0]


def ffmpeg_command(dest: Path, threads: int, extra: tuple[str, ...] = ()) -> list[str]:
    """The ffmpeg CLI equivalent of `EncoderSettings(threads=threads)`, reading raw RGB frames on stdin."""
    s = EncoderSettings(threads=threads)
    return [
        "ffmpeg", "-hide_banner", "-loglevel", "error", "-y",
        "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{STACK_WIDTH}x{STACK_HEIGHT}", "-r", str(layout.FPS), "-i", "-",
        "-c:v", "libx264", "-preset", s.preset, "-crf", str(s.crf), "-pix_fmt", "yuv420p",
        *(["-threads", str(threads)] if threads else []),
        "-x264-params", X264_PARAMS, "-fps_mode", "cfr", *extra,
        "-video_track_timescale", str(layout.MP4_TIME_BASE), "-movflags", "+faststart", str(dest),
    ]


def encode_ffmpeg(frames: np.ndarray, dest: Path, threads: int, extra: tuple[str, ...] = ()) -> None:
    """Pipe `frames` one by one into the ffmpeg CLI and wait for the file."""
    with tempfile.TemporaryFile() as errors:
        proc = subprocess.Popen(ffmpeg_command(dest, threads, extra), stdin=subprocess.PIPE, stderr=errors)
        for frame in frames:
            proc.stdin.write(frame.data)
        proc.stdin.close()
        if proc.wait():
            errors.seek(0)
            raise RuntimeError(f"ffmpeg failed ({proc.returncode}): {errors.read().decode(errors='replace')}")


def x264_build(path: Path) -> str:
    """The libx264 build and threading that wrote `path`, from the options string x264 leaves in the stream."""
    head = path.read_bytes()[:256 * 1024]
    core = re.search(rb"x264 - core (\d+)( r\d+)?", head)
    threads = re.search(rb"threads=(\d+) lookahead_threads=\d+ sliced_threads=(\d)", head)
    build = f"x264 core {core.group(1).decode()}{(core.group(2) or b'').decode()}" if core else "x264 ?"
    if threads:
        build += f", {threads.group(1).decode()} {'sliced' if threads.group(2) == b'1' else 'frame'} threads"
    return build


def layout_check(path: Path, num_steps: int) -> str:
    try:
        verify_cache_video(path, num_steps, "bench")
    except EpisodeError as e:
        return f"layout FAIL: {e.reason}"
    return "layout ok"


def timed_alternating(runs: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Seconds per call of each function, the functions taking turns so that drift in load hits all alike."""
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, fn in runs.items():
            start = time.perf_counter()
            fn()
            seconds[name].append(time.perf_counter() - start)
    return seconds


def fps_cell(num_frames: int, seconds: list[float]) -> tuple[float, str]:
    rates = [num_frames / s for s in seconds]
    return statistics.median(rates), f"runs {', '.join(f'{r:.0f}' for r in rates)}"


def bench_encoders(frames: np.ndarray, workdir: Path) -> list[Row]:
    """Our encoder vs the ffmpeg CLI on the same frames, per thread setting, plus the layout checker itself."""
    n = len(frames)
    rows = []
    for threads in (1, 0):
        ours, theirs = workdir / f"ours-threads{threads}.mp4", workdir / f"ffmpeg-threads{threads}.mp4"
        log.log(f"encoding {n} frames, x264 threads={threads_label(threads)}: ours vs ffmpeg, {REPEATS} runs each")
        seconds = timed_alternating({
            "ours": partial(encode_video, frames, ours, EncoderSettings(threads=threads)),
            "ffmpeg": partial(encode_ffmpeg, frames, theirs, threads),
        }, REPEATS)
        ours_fps, ours_runs = fps_cell(n, seconds["ours"])
        ff_fps, ff_runs = fps_cell(n, seconds["ffmpeg"])
        label = threads_label(threads)
        rows += [
            Row("1 re-encode", f"ours: encode_video (PyAV {av.__version__})", label,
                f"{ours_fps:.0f}", "frames/s", f"{ours.stat().st_size / 1024:.0f} KB",
                f"{layout_check(ours, n)}; {x264_build(ours)}; {ours_runs}"),
            Row("1 re-encode", "ffmpeg CLI, raw RGB piped on stdin", label,
                f"{ff_fps:.0f}", "frames/s", f"{theirs.stat().st_size / 1024:.0f} KB",
                f"{layout_check(theirs, n)}; {x264_build(theirs)}; {ff_runs}"),
            Row("1 re-encode", "ratio ours / ffmpeg (frames/s)", label, f"{ours_fps / ff_fps:.2f}", "×",
                f"{ours.stat().st_size / theirs.stat().st_size:.2f}× size"),
        ]
    ours = workdir / "ours-threads0.mp4"
    seconds = timed_alternating({"verify": partial(verify_cache_video, ours, n, "bench")}, REPEATS)["verify"]
    verify_fps, verify_runs = fps_cell(n, seconds)
    rows.append(Row("1 re-encode", "verify_cache_video on our output (packet-by-packet layout check)", "",
                    f"{verify_fps:.0f}", "frames/s", "", f"{statistics.median(seconds) * 1e3:.0f} ms; {verify_runs}"))
    # With this flag the installed ffmpeg may stamp frames 1 tick apart, so x264 rate-controls for 15360 fps and
    # codes near-losslessly at ~1 frame/s: a few frames show the layout.
    abc_flag, few = workdir / "ffmpeg-enc-time-base.mp4", min(n, 5)
    encode_ffmpeg(frames[:few], abc_flag, 0, ("-enc_time_base", f"1/{layout.MP4_TIME_BASE}"))
    rows.append(Row("1 re-encode", f"ffmpeg CLI + -enc_time_base 1/{layout.MP4_TIME_BASE} (as the ABC release)",
                    "auto", "", "", f"{abc_flag.stat().st_size / 1024 / few:.0f} KB/frame",
                    f"not timed, first {few} frames; {layout_check(abc_flag, few)}"))
    return rows


def synthetic_episode(num_steps: int) -> Episode:
    """An in-memory episode with three 640×480 cameras whose frames cycle through a pool of SOURCE_POOL."""
    pools = {role: synthetic_frames(min(num_steps, SOURCE_POOL), CAMERA_WIDTH, CAMERA_HEIGHT, seed=10 + i)
             for i, role in enumerate(layout.CAMERA_ROLES)}

    def frames():
        for step in range(num_steps):
            yield {role: pool[step % len(pool)] for role, pool in pools.items()}

    rng = np.random.default_rng(3)
    return Episode(
        episode_id="bench", task="bench", prompt="benchmark episode",
        states=rng.normal(size=(num_steps, layout.DIM)), actions=rng.normal(size=(num_steps, layout.DIM)),
        frames=frames, camera_resolutions={role: (CAMERA_WIDTH, CAMERA_HEIGHT) for role in layout.CAMERA_ROLES},
        source_uri="memory://bench", source_format="synthetic",
    )


def bench_write_episode(num_steps: int, workdir: Path) -> list[Row]:
    episode = synthetic_episode(num_steps)
    rows = []
    for threads in (1, 0):
        dest = workdir / "cache" / "train" / f"episode_threads{threads}"
        log.log(f"write_episode, {num_steps} steps × 3 cameras, x264 threads={threads_label(threads)}")
        seconds = timed_alternating(
            {"write": partial(write_episode, episode, dest, encoder=EncoderSettings(threads=threads))}, REPEATS)
        fps, runs = fps_cell(num_steps, seconds["write"])
        rows.append(Row("1 re-encode", f"write_episode: letterbox 3 × {CAMERA_WIDTH}×{CAMERA_HEIGHT} → stack, "
                                       "encode, verify, metadata", threads_label(threads), f"{fps:.0f}", "frames/s",
                        f"{(dest / VIDEO).stat().st_size / 1024:.0f} KB", runs))
    return rows


# -- report --------------------------------------------------------------------------------------------------------
def report(rows: list[Row], title: str, caption: str) -> None:
    table = Table(title=title, caption=caption, show_lines=False)
    for column, justify in (("part", "left"), ("what is measured", "left"), ("x264 threads", "center"),
                            ("median", "right"), ("unit", "left"), ("output", "right"), ("check / notes", "left")):
        table.add_column(column, justify=justify, overflow="fold")
    part = None
    for row in rows:
        if part is not None and row.part != part:
            table.add_section()
        part = row.part
        table.add_row(row.part, row.what, row.threads, row.median, row.unit, row.output, row.notes)
    Console(width=max(Console().width, 180)).print(table)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.reencode", description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60, help="episode length in seconds (default 60)")
    parser.add_argument("--quick", action="store_true", help="smoke run: a 4 s episode")
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds = 4

    cores = len(os.sched_getaffinity(0))
    rows = [Row("0 machine", "load average 1 / 5 / 15 min at start", "", machine_load(), "",
                "", f"nproc {cores}, os.cpu_count {os.cpu_count()}")]
    ffmpeg_version = ensure_ffmpeg()
    num_steps = round(args.seconds * layout.FPS)
    log.log(f"generating {num_steps} synthetic {STACK_WIDTH}×{STACK_HEIGHT} frames")
    frames = synthetic_frames(num_steps, STACK_WIDTH, STACK_HEIGHT, seed=1)
    with tempfile.TemporaryDirectory(prefix="bench-reencode-") as tmp:
        workdir = Path(tmp)
        rows += bench_encoders(frames, workdir)
        del frames
        rows += bench_write_episode(num_steps, workdir)
    rows.insert(1, Row("0 machine", "load average 1 / 5 / 15 min at end", "", machine_load(), "", "",
                       f"nproc {cores}"))
    report(rows, title=f"Re-encode benchmark: {args.seconds:g} s episode ({num_steps} frames "
                       f"{STACK_WIDTH}×{STACK_HEIGHT})",
           caption=f"{ffmpeg_version}; PyAV {av.__version__}; x264 settings crf {EncoderSettings().crf}, preset "
                   f"{EncoderSettings().preset}, {X264_PARAMS}; encode medians of {REPEATS} runs (alternating "
                   f"ours/ffmpeg), ffmpeg timed including piping the frames")


if __name__ == "__main__":
    main()
