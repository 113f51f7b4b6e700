"""What every `abc` command prints: tables, and errors that end the command with its exit code. Everything is
printed as text, never as Rich markup: a cell or a message can hold a path, an error or a query's result, and
`[/abs/path]` is not a closing tag."""

from __future__ import annotations

from collections.abc import Sequence

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

console = Console(markup=False, emoji=False)


#: exit codes: 0 everything asked for was done; 2 refused (bad arguments, nothing started)
EXIT_REFUSED = 2
EXIT_SOME_FAILED = 3  #: done, but some episodes failed (the summary lists them with their reasons)
EXIT_NOTHING_DONE = 4  #: nothing could be done (no usable episode)


def fail(message: str, code: int = EXIT_REFUSED) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def print_table(columns: Sequence[str], rows: Sequence[Sequence], title: str | None = None) -> None:
    table = Table(title=None if title is None else Text(title))
    for c in columns:
        table.add_column(Text(str(c)))
    for r in rows:
        table.add_row(*[Text(f"{v:.3f}" if isinstance(v, float) else ("" if v is None else str(v))) for v in r])
    console.print(table)


def print_rows(rows: Sequence[dict], title: str | None = None) -> None:
    print_table(list(rows[0]) if rows else [], [list(r.values()) for r in rows], title)
