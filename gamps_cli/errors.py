"""The library's errors. Each carries a one-line message that names the offending value
and the fix; only the CLI turns them into an exit code."""

from __future__ import annotations


class GampsError(Exception):
    """Base class: a user-facing problem (bad input, missing or corrupt data)."""

    exit_code = 2


class UnknownEnvError(GampsError):
    """An environment name that no domain answers to."""


class InvalidValueError(GampsError):
    """A parameter outside its valid range."""


class NotFoundError(GampsError):
    """An id that the store does not hold."""


class CorruptArtifactError(GampsError):
    """A dataset/model file that is missing, unreadable or fails its checksum."""


class SchemaError(GampsError):
    """A database that is not a gamps store of the expected schema version."""


class ConfigError(GampsError):
    """A malformed or unknown experiment in experiments.toml."""


class MismatchError(GampsError):
    """An artifact of another kind than asked (e.g. a dataset of another env)."""


class DuplicateError(GampsError):
    """A row whose identity (e.g. a run's config and seed) the store already holds."""


class LeaseLostError(GampsError):
    """A run that another process took over while this one was running it."""


class StoreBusyError(GampsError):
    """The database stayed locked through every retry."""
