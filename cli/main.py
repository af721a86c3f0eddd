"""Entry point of the ``flair-rec`` command.

Each area lives in its own module that exposes ``register(app, bench_app)``;
this file only assembles them and turns user errors into one-line messages:

    error: items.parquet: column 'embedding' row 17 has 29 values, expected 30

with exit code 2 (usage) or 1 (runtime). ``--debug`` re-raises to show the
traceback.
"""

from __future__ import annotations

import importlib
import os
import sys

# numpy's BLAS would start one thread per core for small matrix products and
# fight torch / faiss for the 2 cores; the libraries set their own counts.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
from typing import Annotated

import typer

from flair_rec import __version__
from flair_rec.errors import FlairError

app = typer.Typer(
    name="flair-rec",
    help="FLAIR: listwise RL retrieval for recommendation over huge catalogs.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Performance benchmarks (results go to benchmarks/RESULTS.md).",
                        no_args_is_help=True)
def _benchmarks_here() -> bool:
    """``flair-rec bench`` runs the harness scripts of a source checkout (benchmarks/); an
    installed wheel has none, so it does not offer the command."""
    from flair_rec.utils import BENCHMARKS_DIR

    return BENCHMARKS_DIR.is_dir()


if _benchmarks_here():
    app.add_typer(bench_app, name="bench")

# Modules under flair_rec.cli that add commands; each defines register(app, bench_app).
COMMAND_MODULES = [
    "catalog",
    "bundle",
    "pipeline",
    "export",
    "recommend",
    "serve",
    "train",
    "evaluate",
    "collect",
    "logs",
    "envs",
    "agents",
]

TRAIN_EXTRA_MODULES = ("torch", "gymnasium", "mujoco", "matplotlib", "onnx", "imageio")
"""What ``pip install 'flair-rec[train]'`` adds to the base (serving and evaluation) install:
a command that needs one of them says so in one line."""


def _version(value: bool) -> None:
    if value:
        typer.echo(f"flair-rec {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
) -> None:
    """Declares the global options; ``main`` reads ``--debug`` from argv itself, because it
    must know it for errors raised while Typer is still parsing."""


for _name in COMMAND_MODULES:
    importlib.import_module(f"flair_rec.cli.{_name}").register(app, bench_app)


def _click_exception_types() -> tuple[tuple[type, ...], tuple[type, ...], tuple[type, ...]]:
    """(ClickException, Exit, Abort) classes: typer >= 0.2x vendors click as ``typer._click``;
    older typer raises the ``click`` package's classes. Catch both."""
    usage: list[type] = []
    exits: list[type] = [typer.Exit]
    aborts: list[type] = [typer.Abort]
    try:
        from typer._click import exceptions as vendored

        usage.append(vendored.ClickException)  # Exit / Abort are typer.Exit / typer.Abort here
    except ImportError:  # pragma: no cover - older typer
        pass
    try:
        import click

        usage.append(click.ClickException)
        exits.append(click.exceptions.Exit)
        aborts.append(click.exceptions.Abort)
    except ImportError:  # pragma: no cover - click is not installed with newer typer
        pass
    return tuple(usage), tuple(exits), tuple(aborts)


def main(argv: list[str] | None = None) -> None:
    """Run the CLI; user errors become ``error: ...`` and an exit code."""
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    usage_errors, exits, aborts = _click_exception_types()
    try:
        # standalone_mode=False: Typer returns the code of ``typer.Exit(code)`` instead of
        # exiting, and raises usage errors to us so they get the one-line format.
        result = app(args=args, standalone_mode=False)
    except SystemExit:
        raise
    except FlairError as exc:
        if debug:
            raise
        typer.echo(f"error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except exits as exc:
        sys.exit(exc.exit_code)
    except aborts as exc:
        # click turns an EOFError into Abort: a file that ended early, not the user's ^D
        ended = exc.__context__ if isinstance(exc.__context__, EOFError) else None
        if ended is not None and debug:
            raise ended from None
        typer.echo("aborted" if ended is None else
                   f"error: EOFError: {ended or 'a file ended early'} (run with --debug for "
                   f"the traceback)", err=True)
        sys.exit(1)
    except usage_errors as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()  # a bare group (``flair-rec catalog``): show its help
        else:
            typer.echo(f"error: {exc.format_message()}", err=True)
        sys.exit(exc.exit_code)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if debug or missing not in TRAIN_EXTRA_MODULES:
            raise
        command = next((a for a in args if not a.startswith("-")), "")
        typer.echo(f"error: flair-rec {command} needs {missing}, which this installation "
                   f"lacks (it serves and evaluates bundles): pip install 'flair-rec[train]'",
                   err=True)
        sys.exit(1)
    except OSError as exc:  # a file the user named cannot be read or written
        if debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        typer.echo(f"error: {where}{exc.strerror or exc}", err=True)
        sys.exit(1)
    except Exception as exc:  # noqa: BLE001 - last resort: never a traceback without --debug
        if debug:
            raise
        typer.echo(f"error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
                   err=True)
        sys.exit(1)
    if isinstance(result, int) and not isinstance(result, bool) and result != 0:
        sys.exit(result)


if __name__ == "__main__":  # pragma: no cover
    main()
