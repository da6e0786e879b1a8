"""Typed errors with messages a user can act on.

Every error that reaches the command line is a :class:`NeuralPuppetError`; the CLI prints
``error: <message>`` on one line and exits with status 2, never a traceback.
"""

from __future__ import annotations


class NeuralPuppetError(Exception):
    """Base class of every error the user should see as one clear line."""


class InputError(NeuralPuppetError, ValueError):
    """A file or argument given by the user is missing, corrupt or inconsistent."""


class PuppetError(NeuralPuppetError, ValueError):
    """A puppet cannot be built or loaded (bad masks, bad layers, wrong version)."""


class CheckpointError(NeuralPuppetError):
    """A checkpoint is missing, corrupt, or belongs to another puppet."""


class TrainingError(NeuralPuppetError):
    """Training cannot go on (NaN loss, run folder exists without --resume...)."""
