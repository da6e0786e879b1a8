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
    """``--out DIR`` and ``--force``: a folder that holds something is refused unless ``--force``
    replaces it, and ``--force`` replaces only an earlier output of the same command."""
    p.add_argument("--out", type=Path, required=True, help=f"{what} (must be new or empty unless --force)")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier output of this command at --out (never another folder, nor an input's)")


#: the kind of output folder (:data:`neuralpuppet.utils.io.OUTPUT_KINDS`) each command writes
COMMAND_KINDS = {"fit": "fit", "render": "render", "inbetween": "inbetween", "deform": "deform", "animate": "animate",
                 "correspond": "correspond", "evaluate": "report"}


def run_inputs(run: Path) -> list[Path]:
    """A run folder and the frames folder its config records: inputs no ``--out`` may replace."""
    import json

    paths = [Path(run)]
    try:
        source = json.loads((Path(run) / "config.json").read_text()).get("frames_source")
    except (OSError, ValueError, AttributeError):
        source = None
    if isinstance(source, str) and source:
        paths.append(Path(source))
    return paths


def claim_out_folder(args, kind: str | None = None, inputs=()) -> Path:
    """Check ``args.out`` before any work (:func:`~neuralpuppet.utils.io.check_output_folder`):
    a new or empty folder is used; an earlier output of this command is replaced with
    ``--force``; anything else, or a folder that holds one of ``inputs``, is refused. So old
    and new outputs never mix. Returns the (new, empty, marked) folder.

    Args:
        kind: the kind of output (default: the one ``args.command`` writes, :data:`COMMAND_KINDS`).
        inputs: the files and folders the command reads (the run, the images, ...).

    Raises:
        InputError: in one line naming what is at ``--out``.
    """
    from neuralpuppet.utils.io import check_output_folder, write_output_marker

    kind = kind or COMMAND_KINDS[args.command]
    out: Path = Path(args.out)
    if check_output_folder(out, kind, getattr(args, "force", False), inputs):
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_output_marker(out, kind)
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
