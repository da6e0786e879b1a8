"""`neuralpuppet serve`: the interactive page (drag to pose, in-betweens, correspondences, exports)."""

from __future__ import annotations

import argparse
import errno
import ipaddress
import sys
from pathlib import Path

from neuralpuppet.cli.options import add_device_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("serve", help="the web page: from frames to a puppet, then pose it by hand, in-between and export",
                       description="Start a local web server. With RUN (a trained run): pick or upload a frame, drag "
                       "points of the character (constrained deformation on the learned pose space, with the "
                       "vertex-space solve beside it), scrub in-betweens of two keyframes, click correspondences, "
                       "and export PNG, GIF, MP4 or a sprite sheet. Without RUN, or with a folder of runs: the "
                       "start screen, where frames come in, the template is painted, the puppet built, trained "
                       "with live previews and keypoints annotated. Binds to 127.0.0.1 unless --host says otherwise.")
    p.add_argument("run", type=Path, nargs="?", default=None,
                   help="a run folder from `neuralpuppet train` (the posing page), or a folder of runs and "
                   "projects (the start screen); default: the start screen over --workspace")
    p.add_argument("--workspace", type=Path, default=Path("neuralpuppet-projects"),
                   help="the start screen's folder of projects when no RUN is given (default ./neuralpuppet-projects)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1, this machine only; anything else exposes the run)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="a host name (or address) that other machines use to reach the server, answered besides "
                   "the loopback names and --host's own; repeat it or separate names by commas (the server "
                   "answers no other Host header, against DNS rebinding, also with --host 0.0.0.0)")
    add_device_option(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default torch's choice)")
    p.set_defaults(func=run)
    return p


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def allowed_host_names(host: str, allow: list[str] | tuple[str, ...] = ()) -> tuple[str, ...]:
    """The ``Host`` names the server answers: the loopback names, ``host`` itself unless it is
    a wildcard address (0.0.0.0, ::), and each ``--allow-host`` name (commas separate names).

    Raises:
        InputError: an ``--allow-host`` name that is empty or not a host name.
    """
    from neuralpuppet.errors import InputError
    from neuralpuppet.serve.http import LOOPBACK_HOSTS, host_name

    names = list(LOOPBACK_HOSTS)
    if host.strip("[]") not in ("0.0.0.0", "::", ""):
        names.append(host_name(host))
    for item in allow:
        for raw in item.split(","):
            name = host_name(raw)
            if not name or any(ch.isspace() or ch in "/@?#*" for ch in name):
                raise InputError(f"--allow-host {raw.strip()!r}: give a host name or address, e.g. "
                                 "--allow-host mybox.local")
            names.append(name)
    return tuple(dict.fromkeys(names))


def _banner(host: str) -> str:
    line = "!" * 78
    return (f"{line}\n!! WARNING: serving on {host}, not on 127.0.0.1: anyone who can reach this machine\n"
            f"!! can use the page, upload images and run solves. There is no login. Use --host 127.0.0.1\n"
            f"!! unless you mean it.\n{line}")


def make_app(args, hosts, loopback: bool):
    """The page ``serve`` opens: the posing page over a run (or over a folder that looks like
    a broken one, so that its loader says what is wrong), else the start screen over the
    folder given or ``--workspace``."""
    from neuralpuppet.errors import InputError
    from neuralpuppet.serve.app import create_app
    from neuralpuppet.serve.studio import create_studio, is_run

    if args.run is not None and not args.run.exists():
        raise InputError(f"{args.run}: no such run folder")
    looks_like_run = args.run is not None and (not args.run.is_dir() or is_run(args.run) or any(
        (args.run / f).exists() for f in ("config.json", "checkpoint.pt", "manifest.json")))
    if looks_like_run:  # a run, or a broken one: the posing page's loader says what is wrong
        print(f"loading {args.run} ...", file=sys.stderr)
        return create_app(args.run, device=args.device, allowed_hosts=hosts)
    workspace = args.run if args.run is not None else args.workspace
    print(f"start screen over {workspace} (projects and runs)", file=sys.stderr)
    return create_studio(workspace, device=args.device, local_paths=loopback, allowed_hosts=hosts)


def run(args) -> int:
    import socket

    from neuralpuppet.errors import InputError

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must lie in 0..65535, got {args.port}")
    if args.threads is not None:
        if args.threads < 1:
            raise InputError(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    try:
        import uvicorn

        from neuralpuppet.serve.http import MAX_UPLOAD_BYTES
    except ImportError as exc:
        raise InputError(f"serve needs the web server packages: pip install fastapi uvicorn ({exc})") from None
    loopback = is_loopback(args.host)
    if not loopback:
        print(_banner(args.host), file=sys.stderr)
    # only these Host names are answered, whatever the address bound (no DNS rebinding)
    hosts = allowed_host_names(args.host, getattr(args, "allow_host", ()) or ())
    if not loopback:
        print(f"!! answering the host names {', '.join(hosts)} only (--allow-host NAME adds one)", file=sys.stderr)
    if args.run is not None and not args.run.exists():  # said before a port is taken
        raise InputError(f"{args.run}: no such run folder")
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    # the port first: a busy one is refused before the run is loaded or a temporary folder made.
    # proto IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on sockets that say they are TCP,
    # and without it every response waits ~40 ms for a delayed ACK (Nagle)
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host.strip("[]"), args.port))
    except OSError as exc:
        sock.close()
        why = exc.strerror or str(exc)
        if exc.errno == errno.EADDRINUSE:
            why += " (another server?); choose another --port, or --port 0 for a free one"
        raise InputError(f"cannot listen on {args.host}:{args.port}: {why}") from None
    try:
        app = make_app(args, hosts, loopback)
    except BaseException:
        sock.close()
        raise
    sock.listen(128)  # connections wait in the backlog from now on, so the printed URL works at once
    port = sock.getsockname()[1]
    shown = f"[{args.host}]" if family == socket.AF_INET6 else args.host
    print(f"neuralpuppet serve: open http://{shown}:{port}/  (uploads up to {MAX_UPLOAD_BYTES // (1024 * 1024)} MiB; "
          f"Ctrl-C stops)", file=sys.stderr, flush=True)
    if not loopback:
        print(f"!! reachable from other machines on {args.host}:{port}", file=sys.stderr, flush=True)
    config = uvicorn.Config(app, log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    server.run(sockets=[sock])
    return 0
