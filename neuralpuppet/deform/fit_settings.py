"""The test-time fit's settings, shared by every command (no torch here: the command line
builds its parsers from this module)."""

from __future__ import annotations

from dataclasses import dataclass

from neuralpuppet.errors import InputError

#: what the test-time fit moves: nothing, the latent, the vertices, or the limb search + vertices
FIT_MODES = ("none", "z", "vertices", "search")


@dataclass(frozen=True)
class FitSettings:
    """The test-time fit (beyond the paper), one setting for every command.

    ``fit``, ``correspond``, ``evaluate``, ``render``, ``inbetween``, ``deform`` and the page
    all fit a frame this way unless told otherwise (``--fit-mode``, ``--fit-steps``):

    Attributes:
        mode: "none" (the paper: v = D(E(x))), "z" (Adam steps on the latent), "vertices"
            (Adam steps on the vertices) or "search" (:mod:`~neuralpuppet.deform.search`: two
            rounds of the whole-character, free-part and limb search, each followed by
            ``steps`` vertex steps).
        steps: the fit's Adam steps (for "search": after each round).
    """

    mode: str = "search"
    steps: int = 30

    def __post_init__(self) -> None:
        if self.mode not in FIT_MODES:
            raise InputError(f"--fit-mode must be one of {', '.join(FIT_MODES)}, got {self.mode!r}")
        if not isinstance(self.steps, int) or self.steps < 0:
            raise InputError(f"--fit-steps must be an integer >= 0, got {self.steps!r}")

    @property
    def network_only(self) -> bool:
        return self.mode == "none" or (self.mode in ("z", "vertices") and self.steps == 0)

    def describe(self) -> str:
        if self.network_only:
            return "the network alone"
        if self.mode == "search":
            return f"the limb search, two rounds of {self.steps} vertex steps"
        return f"{self.steps} steps on {'the latent' if self.mode == 'z' else 'the vertices'}"


#: the default test-time fit, chosen from benchmarks/test_time_fit.py on gbot and brawler
#: (docs/results.md): the search adds 1-2 points of PCK where a limb or the whole character is
#: turned far from the network's fit, the vertex steps cut the rendered L2 by a third.
DEFAULT_FIT = FitSettings()


#: the spellings of one release before (``--refine`` meant the cGAN's steps in ``train``); still read
OLD_SPELLINGS = {"--refine": "--fit-mode", "--refine-steps": "--fit-steps"}


def _deprecated(new: str):
    """An argparse action for an old spelling: stores like ``new`` and says so on stderr."""
    import argparse
    import sys

    class Deprecated(argparse._StoreAction):
        def __call__(self, parser, namespace, values, option_string=None):
            print(f"note: {option_string} is now {new} ({option_string} will be removed in the next release)",
                  file=sys.stderr)
            super().__call__(parser, namespace, values, option_string)

    return Deprecated


def add_fit_options(parser, default: FitSettings = DEFAULT_FIT) -> None:
    """``--fit-mode`` and ``--fit-steps`` on a command line (one spelling for every command that
    fits frames; ``train --refine-steps`` is the refinement network's training, another thing).
    The old spellings ``--refine`` / ``--refine-steps`` still work, with a note."""
    import argparse

    parser.add_argument("--fit-mode", choices=FIT_MODES, default=default.mode, dest="fit_mode",
                        help=f"test-time fit: none (the network alone, as the paper), z (steps on the latent), "
                        f"vertices (steps on the vertices) or search (whole-character, free-part and limb turns, then "
                        f"vertex steps); default {default.mode}")
    parser.add_argument("--fit-steps", type=int, default=default.steps, dest="fit_steps",
                        help=f"steps of the test-time fit (for search: after each of its two rounds); default {default.steps}")
    parser.add_argument("--refine", choices=FIT_MODES, dest="fit_mode", help=argparse.SUPPRESS,
                        action=_deprecated("--fit-mode"))
    parser.add_argument("--refine-steps", type=int, dest="fit_steps", help=argparse.SUPPRESS,
                        action=_deprecated("--fit-steps"))


def fit_settings(args) -> FitSettings:
    """The :class:`FitSettings` of parsed ``--fit-mode`` / ``--fit-steps``, validated."""
    return FitSettings(args.fit_mode, args.fit_steps)
