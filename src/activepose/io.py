"""Atomic file writes: a reader never sees a half-written file, and a failure leaves none behind."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_write_texts",
           "check_writable", "new_file_mode", "output_lock", "pid_alive", "resume_folder"]


@functools.cache
def new_file_mode() -> int:
    """The mode ``open()`` gives a new file: 0o666 less the process's umask."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary sibling of ``path`` to write; renamed onto ``path`` when the block ends, removed if it raises.

    It gets a new file's mode (:func:`new_file_mode`), not ``mkstemp``'s 0600: outputs stay readable by the
    users and services that read a plain file written there."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_siblings(path, suffix)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, new_file_mode())
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _remove_dead_siblings(path: Path, suffix: str, legacy_age_s: float = 3600.0) -> None:
    """Remove the temporary siblings of ``path`` that a killed writer left (``.NAME.PID.*`` of a process that is
    gone; without a PID, older than ``legacy_age_s``): a kill -9 between write and rename leaves one each time."""
    for p in path.parent.glob(f".{path.name}.*{suffix}"):
        token = p.name[len(path.name) + 2:].split(".", 1)[0]
        try:
            dead = not pid_alive(int(token)) if token.isdigit() else time.time() - p.stat().st_mtime > legacy_age_s
            if dead:
                p.unlink()
        except OSError:  # another run removed it first
            continue


def check_writable(path: str | os.PathLike, name: str | None = None) -> Path:
    """Raise ``PermissionError`` (naming ``name``, default the path) unless ``path`` can be created or replaced:
    its nearest existing folder must be writable. Checked before a long job, not after it."""
    path = Path(path)
    parent = next((p for p in (path.parent, *path.parent.parents) if p.exists()), Path("."))
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"{name or path}: cannot write in {parent}")
    return path


def resume_folder(folder: str | os.PathLike, key, key_name: str = "run.json") -> bool:
    """Make ``folder`` the working folder of a run with settings ``key`` (JSON-able): a stopped run's folder of the
    same key is kept (True: resume from what it holds), one of another key is emptied first (False)."""
    folder = Path(folder)
    key = json.loads(json.dumps(key, default=str))
    try:
        same = json.loads((folder / key_name).read_text()) == key
    except (OSError, ValueError):
        same = False
    if not same and folder.exists():
        import shutil

        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / key_name, key)
    return same


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs (another user's counts)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def output_lock(target: str | os.PathLike) -> Iterator[Path]:
    """Hold ``.NAME.lock`` beside ``target`` (a file or folder to be written) for the block: a second run into the
    same output while this one lives gets ``FileExistsError``; a lock whose process died is taken over."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = target.parent / f".{target.name}.lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, new_file_mode())
        except FileExistsError:
            try:
                pid = int(lock.read_text() or 0)
                # an empty lock of the last seconds: taken by a run that has not written its PID yet
                fresh = pid == 0 and time.time() - lock.stat().st_mtime < 5.0
            except (OSError, ValueError):
                pid, fresh = 0, False
            if fresh or (pid_alive(pid) and pid != os.getpid()):
                raise FileExistsError(f"{target}: another run (process {pid}) is writing it; wait for it or choose "
                                      "another output") from None
            lock.unlink(missing_ok=True)  # left by a run that was killed
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        break
    else:
        raise FileExistsError(f"{target}: cannot take its lock {lock}")
    try:
        yield lock
    finally:
        lock.unlink(missing_ok=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` through a temporary file in the same folder, then rename it onto ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_texts(files: dict) -> list[Path]:
    """Write several UTF-8 files ``{path: text}`` that belong together: every one to its temporary sibling first,
    then all renamed into place, so a failure while writing (a full disk, a folder that cannot be written) replaces
    none of them and leaves no temporary behind."""
    with contextlib.ExitStack() as stack:
        tmps = [stack.enter_context(atomic_path(p)) for p in files]
        for tmp, text in zip(tmps, files.values(), strict=True):
            tmp.write_bytes(text.encode("utf-8"))
    return [Path(p) for p in files]


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def read_json(path: str | os.PathLike, what: str = "file"):
    """The JSON document at ``path``; ``FileNotFoundError`` or :class:`~activepose.InputError` naming the file
    (``what``: what the file should be, for the message) when it is missing, not UTF-8 or not JSON."""
    from activepose.errors import InputError

    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing ({what})") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e.reason} at byte {e.start})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None


def atomic_write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    """:func:`atomic_write_text` of ``obj`` as JSON."""
    return atomic_write_text(path, json.dumps(obj, indent=indent))
