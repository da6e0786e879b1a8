"""One way for every training stage to talk: a progress bar and messages on stderr.

Both trainers (the deformation stage, :mod:`neuralpuppet.deform.train`, and the refinement
stage, :mod:`neuralpuppet.refine.train`) report through a :class:`StageLog`: the tqdm bar, its
postfix of current losses, *progress* messages shown only with the bar (a limb search's
outcome, a resume), and *notes* always shown (a skipped search, a stop on a signal). Both go
through the bar so that it redraws below them; data never goes to stderr (``--json`` prints
to stdout). A machine-readable account of the same run is ``RUN/progress.json``
(:func:`~neuralpuppet.utils.run_folder.write_progress`).
"""

from __future__ import annotations

import sys

from tqdm import tqdm


class StageLog:
    """The bar and messages of one training stage.

    Args:
        stage: the bar's label ("deform", "refine").
        total: steps of the whole stage; initial: steps already done (a resumed run).
        progress: show the bar and the progress messages (``--quiet`` turns both off).
    """

    def __init__(self, stage: str, total: int, initial: int = 0, progress: bool = True):
        self.progress = progress
        self.bar = tqdm(total=total, initial=initial, desc=stage, disable=not progress, dynamic_ncols=True,
                        file=sys.stderr)

    def say(self, message: str) -> None:
        """A progress message: shown with the bar only."""
        if self.progress:
            self.bar.write(message, file=sys.stderr)

    def note(self, message: str) -> None:
        """A message the user must see (a skipped step, a stop), with or without the bar."""
        if self.progress:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def step(self, **postfix: str) -> None:
        """One step done; ``postfix`` are the bar's current figures (already formatted)."""
        self.bar.update(1)
        if postfix:
            self.bar.set_postfix(refresh=False, **postfix)

    def close(self) -> None:
        self.bar.close()
