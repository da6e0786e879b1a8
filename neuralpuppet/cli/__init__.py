"""The ``neuralpuppet`` command line.

One module per subcommand (in the manner of accelerate's CLI): each module defines
``add_parser(subparsers)``, which registers its parser and sets ``func`` to its command
function. They are registered here, in one place. Errors of type
:class:`~neuralpuppet.errors.NeuralPuppetError` print as one line and exit with status 2, and
so do the file system's refusals to write (:data:`FILE_SYSTEM_ERRORS`: a full disk, a quota,
a read-only or forbidden folder), naming the file.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
from pathlib import Path

from neuralpuppet import __version__
from neuralpuppet.cli.options import COMMAND_KINDS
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
    "animate",
    "correspond",
    "render",
    "export",
    "serve",
)


#: the OSErrors that print as one line (exit status 2), by errno: what the user can act on
FILE_SYSTEM_ERRORS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
                      errno.EROFS: "read-only file system", errno.EACCES: "permission denied"}


def file_system_message(args, exc: OSError) -> str:
    """The one line of a write the file system refused: the file, why, and what was kept.

    Every file is written atomically (:func:`~neuralpuppet.utils.io.atomic_path`), so the file
    named keeps what it held before; for ``train`` that is the last checkpoint.
    """
    why = FILE_SYSTEM_ERRORS[exc.errno]
    full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
    where = exc.filename
    line = (f"could not write {where}: {why}" if full else f"{where}: {why}") if where else \
        f"a file could not be written: {why}"
    out = getattr(args, "out", None)
    if args.command == "train" and out is not None:
        from neuralpuppet.utils import run_folder

        out = Path(out)
        kept = [p for p in (out / run_folder.CHECKPOINT, out / run_folder.REFINE_DIR / run_folder.CHECKPOINT)
                if p.is_file()]
        if kept:
            line += (f"; the last checkpoint ({', '.join(map(str, kept))}) is intact: "
                     f"{'free some space' if full else 'fix that'}, then `neuralpuppet train --out {out} --resume`")
        else:
            line += "; no checkpoint had been written yet"
    elif args.command == "puppet" and getattr(args, "puppet_command", None) == "build" and out is not None:
        line += f"; {out} was left as it was (a puppet is written whole or not at all)"
    elif args.command in COMMAND_KINDS and out is not None and Path(out).is_dir():  # written file by file
        line += (f"; {out} holds what was written before: {'free some space' if full else 'fix that'}, "
                 "then run again with --force")
    return line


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
    except OSError as exc:
        if exc.errno not in FILE_SYSTEM_ERRORS:
            raise
        print(f"error: {file_system_message(args, exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
