"""Options declared once.  A field of an option dataclass (the
reconstruction's, the dense stage's, the georeferencing's, the tune's)
that a user sets from the command line says so with :func:`option`: its
help, its flag where it is not ``--name-of-the-field``, the values it takes
(a :class:`~tiepoint.methods.registry.Range` or a list of choices).  The
command line builds its arguments from these, with the field's default
(:func:`tiepoint.cli.common.add_fields`), so a default, a range or a help
text is written in one place: beside the option it describes.
"""

from __future__ import annotations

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
