"""What the server's pages share below their routes: the ``Host`` check against DNS rebinding,
the refusal of state-changing requests from pages of another origin, body limits that hold while a body streams in, uploads decoded by Pillow only, file names
sent in headers, errors as ``{"error": message}`` and plain JSON and PNG responses.
"""

from __future__ import annotations

import base64
import errno
import io
import json
import os
import warnings

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from neuralpuppet.errors import NeuralPuppetError

#: largest upload accepted, bytes (8 MiB)
MAX_UPLOAD_BYTES = 8 * 1024 * 1024
#: largest upload accepted, pixels (W * H), against decompression bombs
MAX_UPLOAD_PIXELS = 4096 * 4096
UPLOAD_FORMATS = ("PNG", "JPEG", "WEBP", "BMP", "GIF")
#: largest JSON body accepted, bytes
MAX_JSON_BYTES = 1024 * 1024


def png(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array)).save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def b64(array: np.ndarray) -> str:
    return "data:image/png;base64," + base64.b64encode(png(array)).decode("ascii")


def json_response(obj) -> Response:
    """A JSON response of plain lists, dicts and numbers, serialised directly (FastAPI's
    ``jsonable_encoder`` walks every float of a vertex list: ~10 ms of a drag's budget)."""
    return Response(json.dumps(obj, separators=(",", ":"), allow_nan=False), media_type="application/json")


def error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


# ---------------------------------------------------------------------------------------------
# request checks: host names, body sizes
# ---------------------------------------------------------------------------------------------
#: the ``Host`` names of a server bound to loopback
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def host_name(header: str) -> str:
    """The host of a ``Host`` header without its port: ``[::1]:8765`` -> ``::1``."""
    h = header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


#: methods that change nothing: the other-origin check lets them through
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_DEFAULT_PORTS = {"http": 80, "https": 443, "ws": 80, "wss": 443}


def _authority(host: str, port: int | None, scheme: str) -> tuple[str, int | None]:
    return host.strip("[]").lower(), port if port is not None else _DEFAULT_PORTS.get(scheme.lower())


def host_authority(header: str, scheme: str) -> tuple[str, int | None]:
    """(name, port) of a ``Host`` header, the port defaulting to the scheme's: ``[::1]:8765`` -> ``("::1", 8765)``."""
    h = header.strip()
    name = host_name(h)
    rest = h[h.find("]") + 1:] if h.startswith("[") else (h.rsplit(":", 1)[1] if h.count(":") == 1 else "")
    port = rest.lstrip(":")
    return _authority(name, int(port) if port.isdigit() else None, scheme)


def foreign_origin(method: str, headers, scheme: str = "http") -> str | None:
    """Why a state-changing request comes from a page of another origin, or None.

    Any method but GET, HEAD and OPTIONS is refused when the browser says the request is not
    same-origin (``Sec-Fetch-Site`` other than ``same-origin`` or ``none``, ``same-site``
    included: another port of this machine is another origin), or when its ``Origin``
    names another scheme/host/port than its ``Host`` (``Origin: null`` included). A request
    with neither header (curl, scripts, the tests' client) passes: only browsers send them,
    and a browser always sends them with a cross-origin POST. This does not rest on any
    framework default (e.g. FastAPI's strict JSON content type since 0.132): a ``text/plain``
    POST, which a page may send anywhere without a CORS preflight, is refused here too.
    """
    from urllib.parse import urlsplit

    if method.upper() in SAFE_METHODS:
        return None
    site = (headers.get("sec-fetch-site") or "").strip().lower()
    if site and site not in ("same-origin", "none"):
        return (f"refused: a {site} request (sent by a page of another site) may not change anything here; "
                "use this server's own page")
    origin = headers.get("origin")
    if origin is None:
        return None
    try:
        u = urlsplit(origin.strip())
        theirs = _authority(u.hostname or "", u.port, u.scheme) if u.scheme and u.hostname else None
    except ValueError:
        theirs = None
    ours = host_authority(headers.get("host", ""), scheme)
    if theirs is None or theirs != ours or (u.scheme.lower() not in ("http", "https")):
        return (f"refused: a request from {origin.strip()[:80]!r}, another origin than this server's, may not "
                "change anything here; use this server's own page")
    return None


class BodyTooLarge(StarletteHTTPException):
    """A request body went over its limit while it was being read (HTTP 413, wherever the
    body is read: FastAPI passes HTTP exceptions through its body parsing)."""

    def __init__(self, message: str):
        super().__init__(413, message)


class StreamedBodyLimit:
    """ASGI middleware: stop reading a request body once it passes its limit (413).

    ``Content-Length`` alone is not enough: a chunked body declares no length, and would
    otherwise be read into memory whole by the JSON parser.
    """

    def __init__(self, app, limit_of):
        self.app, self.limit_of = app, limit_of

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit, total = self.limit_of(scope["path"]), 0
        started = False

        async def counted_receive():
            nonlocal total
            message = await receive()
            if message["type"] == "http.request":
                total += len(message.get("body", b""))
                if total > limit:
                    raise BodyTooLarge(f"request body is over the limit of {limit} bytes "
                                       f"({limit / (1024 * 1024):g} MiB)")
            return message

        async def tracked_send(message):
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except BodyTooLarge as exc:
            if started:
                raise
            body = json.dumps({"error": exc.detail}).encode()
            await send({"type": "http.response.start", "status": 413,
                        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                    (b"connection", b"close")]})
            await send({"type": "http.response.body", "body": body})
async def read_limited(request: Request, limit: int) -> bytes:
    """The request body, refusing (413) as soon as it passes ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > limit:
                raise HTTPException(413, f"upload of {int(declared)} bytes is over the limit of {limit} bytes "
                                         f"({limit // (1024 * 1024)} MiB)")
        except ValueError:
            raise HTTPException(400, "bad Content-Length header") from None
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise HTTPException(413, f"upload is over the limit of {limit} bytes ({limit // (1024 * 1024)} MiB)")
        chunks.append(chunk)
    return b"".join(chunks)


def decode_upload(data: bytes) -> np.ndarray:
    """Bytes of an uploaded image -> (H, W, 3|4) uint8, Pillow only (no code-executing loads).

    Raises:
        HTTPException: 400 empty body, 415 not an image of an accepted format, 413 too many pixels.
    """
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise HTTPException(400, "empty upload: send the image file as the request body")
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format not in UPLOAD_FORMATS:
                raise HTTPException(415, f"{im.format} images are not accepted: upload "
                                         f"{', '.join(UPLOAD_FORMATS)}")
            W, H = im.size
            if W * H > MAX_UPLOAD_PIXELS or W < 8 or H < 8:
                raise HTTPException(413 if W * H > MAX_UPLOAD_PIXELS else 400,
                                    f"image of {W} x {H} pixels: accepted 8 x 8 up to {MAX_UPLOAD_PIXELS} pixels")
            with warnings.catch_warnings():
                warnings.simplefilter("error", Image.DecompressionBombWarning)
                im.seek(0)
                im.load()
                alpha = im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info
                return np.array(im.convert("RGBA" if alpha else "RGB"))
    except HTTPException:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError,
            Image.DecompressionBombWarning) as exc:
        raise HTTPException(415, f"not a readable image ({exc.__class__.__name__}): upload "
                                 f"{', '.join(UPLOAD_FORMATS)}") from None


def header_name(value: str | None) -> str | None:
    """A file name sent in a header: percent-encoded UTF-8 (headers carry Latin-1 only), so that
    ``Ünïcode 字.png`` arrives as itself."""
    from urllib.parse import unquote

    return None if value is None else unquote(value, errors="replace")


def attachment(filename: str) -> dict[str, str]:
    """The ``Content-Disposition`` header of a download named ``filename``.

    Headers carry Latin-1 only: a name outside ASCII (``Кадр.png``) goes as RFC 5987's
    ``filename*=UTF-8''...`` (percent-encoded UTF-8, what browsers use), after an ASCII
    ``filename="..."`` for clients that read only that one.
    """
    import re
    import unicodedata
    from urllib.parse import quote

    if filename.isascii() and filename.isprintable() and not any(c in filename for c in '"\\'):
        return {"Content-Disposition": f'attachment; filename="{filename}"'}

    def ascii_part(text: str) -> str:
        text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
        return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")

    stem, dot, ext = filename.rpartition(".")
    stem, ext = (stem, ascii_part(ext)) if dot else (filename, "")
    fallback = (ascii_part(stem) or "download") + (f".{ext}" if ext else "")
    return {"Content-Disposition": f"attachment; filename=\"{fallback}\"; filename*=UTF-8''{quote(filename, safe='')}"}


def safe_label(text: str | None) -> str:
    """A display name from the client (never used as a path)."""
    base = (text or "").replace("\\", "/").rsplit("/", 1)[-1]
    keep = "".join(ch for ch in base if ch.isalnum() or ch in " ._-()")[:60].strip(" .")
    return keep or "upload"


def install_common(app: FastAPI, allowed_hosts: tuple[str, ...] | None, body_limit) -> None:
    """What every page of the server shares: errors as ``{"error": message}`` (a full disk as
    507 Insufficient Storage, naming the file; a bug as 500), the ``Host``
    check against DNS rebinding (``allowed_hosts``; None: any), the refusal (403) of
    state-changing requests from pages of another origin (:func:`foreign_origin`) and body
    limits (``body_limit(path) -> bytes``), streamed bodies included."""
    # -- errors as {"error": message} ---------------------------------------------------------
    @app.exception_handler(NeuralPuppetError)
    async def _nperror(_req, exc):
        return error(400, str(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _httperror(_req, exc):
        msg = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and msg == "Not Found":
            msg = "not found"
        return error(exc.status_code, msg)

    @app.exception_handler(RequestValidationError)
    async def _validationerror(_req, exc):
        parts = []
        for e in exc.errors()[:3]:
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            parts.append(f"{loc or 'body'}: {e.get('msg', 'invalid')}")
        return error(422, "bad request: " + "; ".join(parts))

    # inside the middleware below (added first, so it wraps the app directly): counts the bytes
    # of every body as they arrive, a chunked body without Content-Length included; raised
    # from here, its 413 reaches the exception handlers as itself, not in an exception group
    app.add_middleware(StreamedBodyLimit, limit_of=body_limit)

    @app.middleware("http")
    async def _limit_json(request: Request, call_next):
        if allowed_hosts is not None and host_name(request.headers.get("host", "")) not in allowed_hosts:
            return error(400, f"host {request.headers.get('host', '')!r} is not served here (this server answers "
                               f"{', '.join(allowed_hosts)} only; start it with --allow-host NAME to serve "
                               "another name)")
        refused = foreign_origin(request.method, request.headers, request.url.scheme)
        if refused is not None:
            return error(403, refused)
        n = request.headers.get("content-length")
        limit = body_limit(request.url.path)
        if n is not None and n.isdigit() and int(n) > limit:
            return error(413, f"request body of {n} bytes is over the limit of {limit} bytes "
                               f"({limit / (1024 * 1024):g} MiB)")
        try:
            return await call_next(request)
        except BodyTooLarge as exc:
            return error(413, exc.detail)
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):  # a full disk: 507 Insufficient Storage
                where = f" {exc.filename}" if exc.filename else " a file"
                return error(507, f"could not write{where}: {os.strerror(exc.errno).lower()} on the server")
            return error(500, f"internal error: {exc.__class__.__name__}: {exc}")
        except Exception as exc:  # noqa: BLE001 (a bug: still one JSON line for the page)
            return error(500, f"internal error: {exc.__class__.__name__}: {exc}")
