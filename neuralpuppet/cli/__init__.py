"""The ``neuralpuppet`` command line.

One module per subcommand (in the manner of accelerate's CLI): each module defines
``add_parser(subparsers)``, which registers its parser and sets ``func`` to its command
function. They are registered here, in one place. Errors of type
:class:`~neuralpuppet.errors.NeuralPuppetError` print as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from neuralpuppet import __version__
from neuralpuppet.errors import NeuralPuppetError

# Subcommand modules, in the order `neuralpuppet --help` lists them.
COMMANDS: tuple[str, ...] = (
    "demo",
    "puppet",
    "frames",
    "synth",
    "train",
    "fit",
    "evaluate",
    "keypoints",
    "inbetween",
    "deform",
    "correspond",
    "render",
    "export",
    "serve",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="neuralpuppet",
        description="Generative layered cartoon characters: build a puppet from one segmented "
        "frame, learn to deform it to every frame, refine its appearance, animate it.",
    )
    parser.add_argument("--version", action="version", version=f"neuralpuppet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"neuralpuppet.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except NeuralPuppetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
