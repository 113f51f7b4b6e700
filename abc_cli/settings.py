"""CLI options made from a config dataclass: one `--name` per field, with the field's default and doc, so a
setting declared once in `abc_core` appears in every command that takes it."""

from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import MISSING, fields

import typer

from abc_cli.output import fail


def config_options(cls, param: str = "train"):
    """Decorate a command that takes `param: cls`: the command gets an option per field of `cls` instead, and
    is called with the config they make (a value the config refuses ends the command with its message)."""

    def decorate(command):
        signature = inspect.signature(command)
        hints = typing.get_type_hints(cls)
        own = [p for p in signature.parameters.values() if p.name != param]
        taken = {p.name for p in own}
        options = []
        for f in fields(cls):
            if f.name in taken:
                raise TypeError(f"{command.__name__}: its parameter {f.name!r} hides the {cls.__name__} setting")
            default = f.default if f.default is not MISSING else f.default_factory()
            flag = "--" + f.name.replace("_", "-")
            if hints[f.name] in (bool, bool | None):  # both ways, so that a setting on by default can be turned off
                flag = f"{flag}/--no-{flag[2:]}"
            option = typer.Option(default, flag, help=f.metadata.get("doc"), show_default=True)
            options.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                             annotation=hints[f.name]))
        names = [f.name for f in fields(cls)]

        @functools.wraps(command)
        def run(**kwargs):
            values = {name: kwargs.pop(name) for name in names}
            try:
                config = cls(**values)
            except (TypeError, ValueError) as e:
                fail(str(e))
            return command(**kwargs, **{param: config})

        run.__signature__ = signature.replace(parameters=own + options)
        own_hints = typing.get_type_hints(command)
        run.__annotations__ = {**{p.name: own_hints[p.name] for p in own if p.name in own_hints},
                               **{f.name: hints[f.name] for f in fields(cls)}}
        return run

    return decorate
