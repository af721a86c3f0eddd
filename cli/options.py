"""What several commands' options share: the options they declare alike, and the choices of
an option, made from the library's own list of accepted values."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer


def choice_enum(name: str, values: tuple[str, ...]) -> type[StrEnum]:
    """The StrEnum an option is typed with to offer ``values`` as its choices, in that order:
    member ``one_hot`` stands for ``"one-hot"`` (``-`` is ``_`` in a name).

    Built from the tuple the library checks its arguments against (``METRICS``,
    ``MISSING_RULES``, ...), so the command line offers exactly what the library accepts."""
    return StrEnum(name, [(value.replace("-", "_"), value) for value in values])


# options that several commands declare alike
NewLogDir = Annotated[Path, typer.Option("--out", help="New decision log directory.")]
BundleDir = Annotated[Path, typer.Argument(help="Model bundle directory (flair-rec export).")]
FiguresJson = Annotated[
    Path | None, typer.Option("--out-json", help="Also write the figures as JSON.")
]
