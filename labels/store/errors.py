"""What can go wrong with the store, by what the user should do about it (the CLI maps these to exit codes)."""

from __future__ import annotations


class StoreError(Exception):
    """A problem with the label store that the user can act on."""


class StoreBusyError(StoreError):
    """Another process holds the store file (and the wait for it, if any, is over)."""


class ReadOnlyQueryError(StoreError):
    """A statement given to ``LabelStore.query`` would write."""


class BadQueryError(StoreError):
    """User SQL that DuckDB rejects (a syntax or catalog error): bad input, exit 2."""


class BadSettingError(StoreError):
    """A store setting from the environment that makes no sense, e.g. ``LLMPPO_STORE_WAIT`` (bad input: exit 2)."""


class BadStoreError(StoreError):
    """No store, or a file that is not a label store (bad input: the CLI exits 2)."""
