"""The interactive page: a local web server over a trained run (``neuralpuppet serve``).

:func:`~neuralpuppet.serve.app.create_app` builds the FastAPI application; the page itself
is plain HTML, CSS and JavaScript under ``static/``. The server only calls the applications
(:mod:`neuralpuppet.apps`): it adds no method of its own.
"""

from neuralpuppet.serve.app import MAX_UPLOAD_BYTES, create_app

__all__ = ["MAX_UPLOAD_BYTES", "create_app"]
