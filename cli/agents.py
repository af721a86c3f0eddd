"""``flair-rec agents list`` and ``flair-rec agents show NAME``: the registered agents, what
each declares (its env kinds, whether it exports) and the options (AgentConfig fields) it
reads, torch-free (``flair_rec.registry``)."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

agents_app = typer.Typer(help="Registered agents and their options.", no_args_is_help=True)


def _value(value: Any) -> str:
    """A default as it is written in ``--set agent.x=V`` / TOML."""
    if isinstance(value, tuple):
        value = list(value)
    return json.dumps(value)


@agents_app.command("list")
def list_agents() -> None:
    """Print every registered agent and what it is (its class docstring's first sentence)."""
    from flair_rec.registry import agent_description, agent_names

    width = max(map(len, agent_names()))
    for name in agent_names():
        typer.echo(f"{name:{width}s}  {agent_description(name)}")


@agents_app.command("show")
def show_agent(
    name: Annotated[str, typer.Argument(help="A registered agent (flair-rec agents list).")],
) -> None:
    """Print the options of one agent: its own, then those every agent shares (name, default,
    the first sentence of the field's docstring). Set them with ``--set agent.NAME=VALUE``
    or a config file's [agent] table; options of other agents are a ConfigError there."""
    import dataclasses

    from flair_rec.registry import agent_info, agent_options, check_agent_name, first_sentence
    from flair_rec.spec import SHARED_OPTIONS, AgentConfig, field_docs

    check_agent_name(name)
    info = agent_info(name)
    docs = field_docs()
    defaults = AgentConfig()
    own = [f for f in agent_options(name) if f not in SHARED_OPTIONS]
    shared = [f.name for f in dataclasses.fields(AgentConfig) if f.name in SHARED_OPTIONS]
    typer.echo(f"{name}: {info.description}")
    typer.echo(f"runs on: {', '.join(info.envs)} envs; exports a bundle: "
               f"{'yes' if info.exports else 'no'}; trains from logs: "
               f"{'yes' if info.trains_from_logs else 'no'}")
    width = max(len(f) for f in own + shared)
    value_width = min(max(len(_value(getattr(defaults, f))) for f in own + shared), 16)
    for title, group in ((f"options of {name}", own), ("options of every agent", shared)):
        if not group:
            continue
        typer.echo(f"{title} (--set agent.NAME=VALUE):")
        for field_name in group:
            where = " [training from logs]" if field_name in info.offline_options else ""
            default = _value(getattr(defaults, field_name))
            about = first_sentence(docs.get(field_name, ""))
            typer.echo(f"  {field_name:{width}s} = {default:{value_width}s}  {about}{where}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    """Add ``agents`` to the CLI."""
    app.add_typer(agents_app, name="agents")
