"""Storage exceptions: one type per failure a caller may want to handle differently."""
from __future__ import annotations

import os


class StorageError(Exception):
    """Base class of every error raised by `storage`."""


class ShardError(StorageError):
    """A file is not a readable shard of the expected kind (truncated, corrupt, wrong version...)."""

    def __init__(self, path: str | os.PathLike, reason: str):
        self.path = os.fspath(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class OverwriteError(ShardError, FileExistsError):
    """Refused to replace an existing file whose content differs (pass overwrite=True to allow)."""

    def __init__(self, path: str | os.PathLike, reason: str = "exists with a different checksum; pass overwrite=True to replace it"):
        super().__init__(path, reason)


class RunDirError(StorageError):
    """The run directory or its manifest is inconsistent with the request."""


class CorruptShardError(ShardError):
    """A finished file no longer matches the checksum the manifest recorded for it (never read it)."""


class RunLockedError(RunDirError):
    """Another process holds the run's exclusive lock (RunDir.exclusive): refuse, never wait."""

    def __init__(self, root: str | os.PathLike, holder: str):
        self.root = os.fspath(root)
        self.holder = holder
        super().__init__(f"{self.root}: the run is in use by {holder} (lock {os.path.join(self.root, '.run.lock')}); "
                         "wait for it to finish, or give it its own run directory")


class CheckpointError(ShardError, ValueError):
    """A file given as a network checkpoint is not one (not a zip, a foreign pickle, a refused pickle...)."""
