"""The web pages of ``neuralpuppet serve``.

- :func:`~neuralpuppet.serve.studio.create_studio`: the start screen over a workspace of
  projects and runs: frames in, the template painted on the reference frame, the puppet built,
  training as a background job (:mod:`~neuralpuppet.serve.jobs`) with live previews, keypoints
  annotated; each run opens in the posing page under ``/runs/NAME/``.
- :func:`~neuralpuppet.serve.app.create_app`: the posing page over one trained run (drag,
  in-between, correspond, export).

The pages are plain HTML, CSS and JavaScript under ``static/``. The servers only call the
applications (:mod:`neuralpuppet.apps`), the puppet builder and the trainer's command line:
they add no method of their own. :mod:`~neuralpuppet.serve.headless` starts headless Chromium
for the browser tests and benchmarks.
"""

from neuralpuppet.serve.app import MAX_UPLOAD_BYTES, create_app
from neuralpuppet.serve.studio import create_studio

__all__ = ["MAX_UPLOAD_BYTES", "create_app", "create_studio"]
