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



def _parse(*argv):
    from neuralpuppet.cli import build_parser

    return build_parser().parse_args(list(argv))


def test_train_flags_default_to_the_dataclasses(tmp_path):
    from neuralpuppet.cli.train import _model_and_train_config
    from neuralpuppet.deform.config import DeformConfig, LossWeights

    args = _parse("train", "--out", str(tmp_path / "run"))
    model, train = _model_and_train_config(args, args.size)
    assert model == DeformConfig() and train == TrainConfig()
    assert LossWeights(mask=args.mask_weight) == LossWeights()
    assert RefineConfig().replace(seed=args.seed) == RefineConfig()  # --refine-steps / --critic-steps: None, its own
    assert args.refine_steps is None and args.critic_steps is None and args.steps is None


def test_the_help_states_the_dataclass_defaults(capsys):
    import pytest

    with pytest.raises(SystemExit):
        _parse("train", "--help")
    text = " ".join(capsys.readouterr().out.split())
    train, refine = TrainConfig(), RefineConfig()
    for phrase in (f"deformation stage (default {train.steps})", f"refinement stage (default {refine.steps})",
                   f"per optimisation step (default {train.batch_size})", f"(default {train.pose_augment};"):
        assert phrase in text, phrase


def test_evaluate_and_fit_flags_default_to_the_dataclasses(tmp_path):
    from neuralpuppet.cli.evaluate import eval_settings
    from neuralpuppet.deform.fit_settings import DEFAULT_FIT, fit_settings
    from neuralpuppet.eval.evaluate import EvalSettings

    assert eval_settings(_parse("evaluate", "run", "--out", str(tmp_path / "r"))) == EvalSettings()
    for command in ("fit", "render"):
        args = _parse(command, "run", "a.png", "--out", str(tmp_path / "o"))
        assert fit_settings(args) == DEFAULT_FIT, command


def test_puppet_build_flags_default_to_the_dataclass(tmp_path):
    from neuralpuppet.cli.puppet import build_settings
    from neuralpuppet.deform.config import DeformConfig
    from neuralpuppet.puppet.build import BuildSettings

    args = _parse("puppet", "build", "--parts", "p.png", "--out", str(tmp_path / "p"))
    assert build_settings(args) == BuildSettings().validate()
    # the mesh density is chosen for train's canvas (BuildSettings sits below deform: two fields, one value)
    assert BuildSettings().canvas_size == DeformConfig().canvas_size
