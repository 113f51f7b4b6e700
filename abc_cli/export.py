"""`abc export lerobot`: catalog episodes out as a LeRobot dataset (codebase v3.0)."""

from __future__ import annotations

from pathlib import Path

import typer

from abc_cli.output import console, fail
from abc_core.workspace import Workspace

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False)


@app.command()
def lerobot(out: Path = typer.Argument(..., help="the dataset folder to write (must not exist)"),
            where: str | None = typer.Option(None, "--where", help="SQL predicate over usable_episodes"),
            dataset: list[str] = typer.Option([], "--dataset", "-d", help="datasets to export (default: all)"),
            fps: int = typer.Option(30, "--fps", help="30, or a divisor of it (every k-th step)"),
            video_codec: str = typer.Option("h264", "--video-codec", help="h264 or av1"),
            episodes_per_file: int = typer.Option(500, "--episodes-per-file", help="episodes per data/video file"),
            ) -> None:
    """Export indexed episodes (each window their cuts leave is an episode) with their prompts as tasks."""
    import duckdb
    from tqdm import tqdm

    from abc_core.data.lerobot_export import ExportEpisode, export_lerobot
    from catalog import Catalog, ReadOnlyViolation

    catalog = Catalog(Workspace.from_env().create().catalog_path)
    try:
        rows = catalog.select_episodes(where, datasets=dataset or None)
    except (ReadOnlyViolation, duckdb.Error) as e:
        fail(str(e))
    if not rows:
        fail(f"no indexed episode matches where={where!r} datasets={dataset or 'all'}")
    episodes = [ExportEpisode(r["cache_uri"], r["dataset"], r["episode_id"], r["prompt"], r["operator_id"],
                              r.get("start", 0), r.get("stop")) for r in rows]
    with tqdm(total=len(episodes), desc="export", unit="ep") as bar:
        try:
            totals = export_lerobot(episodes, out, fps=fps, codec=video_codec, episodes_per_file=episodes_per_file,
                                    progress=bar.update)
        except (ValueError, FileExistsError) as e:
            fail(str(e))
    console.print(f"{out}: {totals['episodes']} episodes, {totals['frames']} frames, {totals['tasks']} tasks "
                  f"(LeRobot v3.0, {fps} fps, {video_codec})")
