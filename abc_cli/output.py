"""What every `abc` command prints: tables, and errors that end the command with exit code 2."""

from __future__ import annotations

from collections.abc import Sequence

import typer
from rich.console import Console
from rich.table import Table

console = Console()


def fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def print_table(columns: Sequence[str], rows: Sequence[Sequence], title: str | None = None) -> None:
    table = Table(title=title)
    for c in columns:
        table.add_column(c)
    for r in rows:
        table.add_row(*[f"{v:.3f}" if isinstance(v, float) else ("" if v is None else str(v)) for v in r])
    console.print(table)


def print_rows(rows: Sequence[dict], title: str | None = None) -> None:
    print_table(list(rows[0]) if rows else [], [list(r.values()) for r in rows], title)
