"""The command line the benchmark scripts share: a parser described by the first line of the
script's docstring, with plain ``--name VALUE`` options whose defaults give their types.

    from script_options import options_parser

    parser = options_parser(__doc__, items=10_000, seconds=15.0)  # --items int, --seconds float
    parser.add_argument("--parts", default="a,b", help="...")  # options with more to them
    args = parser.parse_args()
"""

from __future__ import annotations

import argparse
from typing import Any


def options_parser(doc: str, **defaults: Any) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one option per keyword, in the order given: ``max_batch=64``
    becomes ``--max-batch``, parsed as the default's type (int, float, str, Path)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    for name, default in defaults.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default)
    return parser
