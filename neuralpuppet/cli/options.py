"""Options shared by several commands, with one meaning and one help text each."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

def say(*parts) -> None:
    """A message for the person at the terminal: on stderr (stdout is for ``--json`` and data)."""
    print(*parts, file=sys.stderr)


DEVICE_HELP = "torch device: cpu, cuda or cuda:N (default cpu)"


def add_run_argument(p: argparse.ArgumentParser) -> None:
    """The positional RUN of every command that uses a trained run."""
    p.add_argument("run", type=Path, help="run folder from `neuralpuppet train`")


def add_device_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help=DEVICE_HELP)


def add_out_folder(p: argparse.ArgumentParser, what: str = "output folder") -> None:
    """``--out DIR`` and ``--force``: a folder that exists is refused unless ``--force`` replaces it."""
    p.add_argument("--out", type=Path, required=True, help=f"{what} (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")


def claim_out_folder(args) -> Path:
    """Check ``args.out`` before any work: refuse an existing folder (or replace it with
    ``--force``), so old and new outputs never mix. Returns the (new, empty) folder.

    Raises:
        InputError: ``--out`` exists (and no ``--force``), or is a file.
    """
    from neuralpuppet.errors import InputError

    out: Path = args.out
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: --out is a file, expected a folder")
        if any(out.iterdir()):
            if not getattr(args, "force", False):
                raise InputError(f"{out}: output folder exists (use --force to replace it)")
            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def add_json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print what was written as one JSON object on stdout")


def written_files(folder: Path) -> list[str]:
    """Every file under ``folder``, relative, sorted (hidden temporaries left out)."""
    return sorted(str(q.relative_to(folder)) for q in Path(folder).rglob("*")
                  if q.is_file() and not q.name.startswith("."))


def emit_json(args, doc: dict) -> None:
    """With ``--json``: ``doc`` on stdout, one line (human messages stay on stderr)."""
    import json

    if getattr(args, "json", False):
        print(json.dumps(doc, default=str), flush=True)
