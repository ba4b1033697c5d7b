"""One writer per directory: an exclusive OS file lock held for a run's life.

    with DirectoryLock.for_workdir(workdir, "train.py"):        # WORKDIR/.lock
        ...                                                     # read, train, checkpoint, export
    with DirectoryLock.for_output(export_dir, "convert"):       # PARENT/.NAME.lock, beside the output

The lock is `fcntl.flock` on a small file, so the kernel releases it when the holder exits however it
exits (kill -9 included): nothing is left to clean up. A workdir's file stays; an output's is removed
when its write ends (a killed writer leaves it, harmless, for the next writer to take). While held, the file names
the holder (host, PID, start time, command), which a second writer's error repeats. A second writer
never waits: it raises `DirectoryBusyError` at once, before it reads or writes anything of the directory.

flock is per open file description: one process taking the same lock twice is refused like a second
process, so a caller that already holds it passes it down instead (`training.loop.train(config, lock=...)`).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import socket
import sys

LOCK_FILE = ".lock"


class DirectoryBusyError(RuntimeError):
    """Another process holds the directory's lock: it is running into that directory now."""


class DirectoryLock:
    """An exclusive, non-blocking lock on `path` (a lock file); a context manager, or `acquire`/`release`."""

    def __init__(self, path: str, directory: str, purpose: str, remove_on_release: bool = False):
        self.path, self.directory, self.purpose = path, directory, purpose
        # An output's lock file sits beside the output: removed when the write ends, so nothing is left.
        self.remove_on_release = remove_on_release
        self._handle = None

    @classmethod
    def for_workdir(cls, workdir: str, purpose: str) -> "DirectoryLock":
        """The lock of a training workdir: WORKDIR/.lock (the workdir is created)."""
        workdir = os.path.abspath(workdir)
        return cls(os.path.join(workdir, LOCK_FILE), workdir, purpose)

    @classmethod
    def for_output(cls, directory: str, purpose: str) -> "DirectoryLock":
        """The lock of an output directory written all at once (an export, a conversion): PARENT/.NAME.lock,
        beside it, so the output itself holds only what its writer puts there."""
        directory = os.path.abspath(directory)
        parent, name = os.path.split(directory)
        return cls(os.path.join(parent, f".{name}{LOCK_FILE}"), directory, purpose, remove_on_release=True)

    @property
    def held(self) -> bool:
        return self._handle is not None

    def acquire(self) -> "DirectoryLock":
        """Takes the lock or raises DirectoryBusyError naming the holder; PermissionError if the lock file
        cannot be created."""
        if self.held:
            return self
        while not self._try_acquire():  # the file was removed by a releasing holder after we opened it
            pass
        return self

    def _try_acquire(self) -> bool:
        """One attempt: True with the lock held, False when the locked file is no longer at `path` (a holder
        removed it on release between our open and our lock: locking an unlinked file excludes no one)."""
        try:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            handle = open(self.path, "a+")
        except OSError as error:
            raise PermissionError(
                f"{self.directory}: cannot create the lock file {self.path} "
                f"({error.strerror or error}); pass a writable directory"
            ) from error
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = _describe_holder(handle.read())
            handle.close()
            raise DirectoryBusyError(
                f"{self.directory} is in use by {holder}: wait for that run to end, or use another "
                "directory (two writers would overwrite each other's checkpoints, logs and exports)"
            ) from None
        except OSError as error:  # a filesystem without locks (some network mounts)
            handle.close()
            raise PermissionError(
                f"{self.directory}: cannot lock {self.path} ({error.strerror or error}); "
                "use a directory on a filesystem with file locks"
            ) from error
        try:
            same_file = os.fstat(handle.fileno()).st_ino == os.stat(self.path).st_ino
        except FileNotFoundError:
            same_file = False
        if not same_file:
            handle.close()
            return False
        handle.seek(0)
        handle.truncate()
        json.dump(
            {
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "purpose": self.purpose,
                "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                "command": " ".join(sys.argv),
            },
            handle,
        )
        handle.flush()
        self._handle = handle
        return True

    def release(self) -> None:
        """Lets the lock go (the file stays; it names no one once unlocked)."""
        if self._handle is not None:
            if self.remove_on_release:  # unlinked while still locked: a waiter that opened it retries
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
            fcntl.flock(self._handle, fcntl.LOCK_UN)
            self._handle.close()
            self._handle = None

    def __enter__(self) -> "DirectoryLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _describe_holder(text: str) -> str:
    """'PURPOSE (pid P on host H, started T)' from the lock file's record, or a plain phrase without one."""
    try:
        record = json.loads(text)
        return (
            f"{record['purpose']} (pid {record['pid']} on host {record['host']}, started {record['started']}: "
            f"{record['command']})"
        )
    except (ValueError, KeyError, TypeError):  # the holder has locked but not yet written its record
        return "another process (it is just starting)"


def lock_or_exit(lock: DirectoryLock, program: str) -> DirectoryLock:
    """`lock.acquire()` for a CLI's main: a busy or unlockable directory exits with one line `PROGRAM: ...`."""
    try:
        return lock.acquire()
    except (DirectoryBusyError, PermissionError) as error:
        raise SystemExit(f"{program}: {error}") from None
