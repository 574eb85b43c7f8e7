"""Options declared once.  A field of an option dataclass (the
reconstruction's, the dense stage's, the georeferencing's, the tune's)
that a user sets from the command line says so with :func:`option`: its
help, its flag where it is not ``--name-of-the-field``, the values it takes
(a :class:`~tiepoint.methods.registry.Range` or a list of choices).  The
command line builds its arguments from these, with the field's default
(:func:`add_fields`, :func:`from_args`), so a default, a range or a help
text is written in one place: beside the option it describes.
"""

from __future__ import annotations

import argparse
from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any, Callable

from .methods.registry import Range


@dataclass(frozen=True)
class Cli:
    """How a field is set on the command line: ``help``; ``flag`` (default
    ``--`` and the field's name with dashes); ``dest``, the argument's name
    where another option of the same name exists; ``valid`` or ``choices``;
    ``kind`` where the default (None) does not tell the type; ``off``, the
    flag that sets a field that is True by default to False."""

    help: str
    flag: str | None = None
    dest: str | None = None
    valid: Range | None = None
    choices: tuple[str, ...] | None = None
    kind: type | None = None
    metavar: str | None = None
    off: str | None = None
    short: str | None = None
    #: how the text is read where it is no plain number or word (a ValueError says what is wrong)
    parse: Callable[[str], Any] | None = None


def option(default: Any = MISSING, help: str = "", *, default_factory: Any = MISSING, **cli: Any) -> Any:
    """A dataclass field the command line offers (:class:`Cli`'s keywords)."""
    kw = {"default": default} if default_factory is MISSING else {"default_factory": default_factory}
    return field(metadata={"cli": Cli(help, **cli)}, **kw)


def offered(cls: type) -> list[tuple[Field, Cli]]:
    """The fields of an option dataclass the command line offers, in order."""
    return [(f, f.metadata["cli"]) for f in fields(cls) if "cli" in f.metadata]


# ------------------------------------------------ the command-line form of the declarations


def number(kind: type, valid: Range) -> Callable[[str], Any]:
    """An argparse type: ``kind`` of the string, refused outside ``valid``."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if value not in valid:
            got = text if len(text) <= 24 else f"{text[:12]}... ({len(text)} characters)"
            raise argparse.ArgumentTypeError(f"must be {valid}, got {got}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def checked(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse type from a library's parser: its ValueError is the
    argument's one-line error."""

    def f(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    f.__name__ = parse.__name__
    return f


def add_fields(g: Any, cls: type, only: tuple[str, ...] | None = None) -> None:
    """The argparse arguments of the fields of option dataclass ``cls``
    that the command line offers, with their defaults, help and checked
    values; ``only`` these fields, where given."""
    defaults = cls()
    for f, cli in offered(cls):
        if only is not None and f.name not in only:
            continue
        dest, default = cli.dest or f.name, getattr(defaults, f.name)
        flag = cli.flag or "--" + f.name.replace("_", "-")
        if cli.off:
            g.add_argument(cli.off, action="store_false", dest=dest, help=cli.help)
            continue
        if default is None and cli.kind is bool:  # on, off, or the library's choice
            g.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, dest=dest, help=cli.help)
            continue
        kw: dict[str, Any] = {"dest": dest, "help": cli.help, "default": None if default == "" else default}
        if isinstance(default, bool):
            kw["action"] = "store_true"
        elif cli.choices:
            kw["choices"] = cli.choices
        elif cli.parse is not None:
            kw["type"] = checked(cli.parse)
        else:
            kind = cli.kind or type(default)
            kw["type"] = number(kind, cli.valid) if cli.valid is not None else kind
        if not cli.choices and not isinstance(default, bool):
            kw["metavar"] = cli.metavar or flag.lstrip("-").replace("-", "_").upper()
        g.add_argument(flag, *([cli.short] if cli.short else []), **kw)


def from_args(cls: type, args: argparse.Namespace, **more: Any) -> Any:
    """An option dataclass from the arguments :func:`add_fields` made (a
    field given no value keeps its default), and ``more``."""
    values = {}
    for f, cli in offered(cls):
        v = getattr(args, cli.dest or f.name, None)
        if v is not None:
            values[f.name] = v
    return cls(**values, **more)
