"""One name per idea (issue 33): the refinement network is "refine", the test-time fit is "fit",
look-alike parts are "look-alike"; what was written under the old names still reads."""

from __future__ import annotations

import re
from pathlib import Path

import neuralpuppet
from neuralpuppet.deform.fit_settings import DEFAULT_FIT, FitSettings
from neuralpuppet.eval.evaluate import EvalSettings, results_fit

ROOT = Path(neuralpuppet.__file__).parent


def test_an_old_evaluation_s_fit_still_reads():
    old = {"refine": "vertices", "refine_steps": 7, "network_only": False}
    new = {"fit_mode": "vertices", "fit_steps": 7, "network_only": False}
    assert results_fit(old) == results_fit(new) == FitSettings("vertices", 7)
    assert results_fit({}) == DEFAULT_FIT
    st = EvalSettings(fit_mode="z", fit_steps=3)
    assert st.fit == FitSettings("z", 3)


def test_the_library_names_the_test_time_fit_fit():
    # "refine" is the refinement network (neuralpuppet/refine, train --refine-steps, the studio's
    # refinement steps); nowhere else is it the test-time fit
    offenders = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("refine/"):
            continue
        text = path.read_text()
        for pat in (r"\brefine_adam\b", r"\bsearch_and_refine\b", r"\bREFINE_CHOICES\b", r"\bst\.refine\b",
                    r"\brefine=\"(none|z|vertices|search)\"", r"test-time refinement", r"\btwin_pass\b",
                    r"deform\.twins\b", r"\btwins\b"):
            if re.search(pat, text):
                offenders.append(f"{rel}: {pat}")
    assert not offenders, offenders
