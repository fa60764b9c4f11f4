"""Errors of the artifact store. Each prints as one line naming the cause and the fix."""


class StoreError(Exception):
    """Base class: a problem with stored data."""


class CorruptArtifactError(StoreError):
    """An artifact whose bytes do not match its manifest (truncated, flipped, no MCAP footer)."""
