"""Output folders that several runs may meet: a fingerprint of what made them, a lock against a
second writer, and atomic writes.

A run that resumes into a folder made by another seed or config would mix its outputs with the
other run's and label them wrongly; two runs writing one folder delete each other's temporary
files. So each output folder holds ``echomark-run.json`` (what made it) and, while a run writes,
``echomark-run.lock`` (who is writing).

>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> with RunGuard(d, "simulate", {"seed": 11}):
...     pass
>>> with RunGuard(d, "simulate", {"seed": 12}):  # doctest: +ELLIPSIS
...     pass
Traceback (most recent call last):
...
echomark.errors.InputError: ...: the folder holds a simulate run with seed = 11, not 12 (...)
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from pathlib import Path

from ._version import code_version
from .errors import InputError

FINGERPRINT = "echomark-run.json"
LOCK = "echomark-run.lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunGuard:
    """``with RunGuard(folder, kind, settings):`` around a run that writes into ``folder``.

    On entry: refuses if another live process holds the folder's lock (a stale lock, whose
    process is gone, is taken over); refuses if the folder's fingerprint records another kind of
    run or other ``settings`` (they are compared key by key); warns, but goes on, when only the
    code version differs; else writes the fingerprint. On exit the lock is released.
    """

    def __init__(self, folder, kind: str, settings: dict, *, label: str | None = None):
        self.folder = Path(folder)
        self.kind = kind
        self.settings = json.loads(json.dumps(settings, default=list))  # as it will read back
        self.label = label or str(self.folder)
        self._lock = self.folder / LOCK

    def __enter__(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        self._acquire()
        try:
            self._check_fingerprint()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, *exc):
        self._release()
        return False

    def _acquire(self):
        for _ in range(2):
            try:
                fd = os.open(self._lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    pid = int(self._lock.read_text().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and pid != os.getpid() and _pid_alive(pid):
                    raise InputError(f"another echomark run (process {pid}) is writing into this folder",
                                     "wait for it to finish, or use another output", self.label) from None
                with contextlib.suppress(FileNotFoundError):
                    self._lock.unlink()  # stale: its process is gone
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(str(os.getpid()))
            return
        raise InputError("cannot take the folder's lock", f"remove {self._lock} if no run is writing", self.label)

    def _release(self):
        with contextlib.suppress(FileNotFoundError, ValueError, OSError):
            if int(self._lock.read_text().strip() or 0) == os.getpid():
                self._lock.unlink()

    def _check_fingerprint(self):
        path = self.folder / FINGERPRINT
        version = code_version()
        if path.exists():
            try:
                prev = json.loads(path.read_text())
                if not isinstance(prev, dict):
                    raise ValueError
            except (OSError, ValueError):
                raise InputError(f"{FINGERPRINT} is damaged", "use another output, or delete the folder to start "
                                 "afresh", self.label) from None
            if prev.get("kind") != self.kind:
                raise InputError(f"the folder holds a {prev.get('kind')} run, not a {self.kind} run",
                                 "use another output", self.label)
            old = prev.get("settings", {})
            for key in sorted(set(old) | set(self.settings)):
                if old.get(key) != self.settings.get(key):
                    raise InputError(f"the folder holds a {self.kind} run with {key} = {_short(old.get(key))}, "
                                     f"not {_short(self.settings.get(key))}",
                                     "use another output, or the same options to resume it", self.label)
            if prev.get("code_version") != version:
                warnings.warn(f"{self.label}: resuming a run made by echomark {prev.get('code_version')} with "
                              f"{version}: the outputs may mix code versions (each records its own)", stacklevel=3)
            return
        atomic_write_text(path, json.dumps(dict(kind=self.kind, settings=self.settings, code_version=version),
                                           indent=1))


def _short(v) -> str:
    text = json.dumps(v)
    return text if len(text) <= 80 else text[:77] + "..."


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder, renamed when complete."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_path(path):
    """``with atomic_path(p) as tmp:`` write ``tmp`` (same folder, same suffix); renamed to ``p`` on
    success, removed on failure."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
