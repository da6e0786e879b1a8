"""Every default is written once, in its dataclass: the command line's flags and the studio's
training fields read it from there (issue 33). These tests change nothing; they fail when a
default is written a second time and the two disagree."""

from __future__ import annotations

import re

from neuralpuppet.deform.config import TrainConfig
from neuralpuppet.refine.config import RefineConfig


def test_the_studio_starts_training_with_the_dataclass_defaults():
    from neuralpuppet.serve.app import STATIC_DIR
    from neuralpuppet.serve.studio import TrainRequest, train_defaults

    deform, refine = TrainConfig(), RefineConfig()
    assert train_defaults() == {"steps": deform.steps, "batch_size": deform.batch_size, "search": bool(deform.search_at),
                                "pose_augment": deform.pose_augment, "refine_steps": refine.steps}
    body = TrainRequest()
    assert (body.steps, body.batch_size) == (deform.steps, deform.batch_size)
    assert body.pose_augment is None and body.refine_steps is None  # None: train's own default
    # the page's fields hold no default of their own: studio.js fills them from train_defaults
    page = (STATIC_DIR / "studio.html").read_text()
    for field_id in ("train-steps", "train-batch", "train-augment", "train-refine-steps"):
        tag = re.search(rf'<input[^>]*id="{field_id}"[^>]*>', page).group(0)
        assert "value=" not in tag, tag
    assert "checked" not in re.search(r'<input[^>]*id="train-search"[^>]*>', page).group(0)
    assert "fillTrainDefaults(s.train_defaults)" in (STATIC_DIR / "studio.js").read_text()

