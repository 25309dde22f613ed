"""User-facing errors: the CLI turns these into one line on stderr and a non-zero exit."""

from __future__ import annotations


class MVSError(Exception):
    """An expected failure caused by input, configuration or environment (not a bug).

    The message must be one line that says what is wrong and, where possible, what to try.
    """

    exit_code = 2


class ConfigError(MVSError):
    """A configuration file or option is invalid (unknown key, bad value)."""


class InputError(MVSError):
    """Input photos, cameras or workspace contents are missing or unusable."""


class StageError(MVSError):
    """A stage ran but could not produce a usable result (e.g. SfM registered too few images)."""
