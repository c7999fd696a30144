"""A dataset folder's life: what may be written over, the hidden folder a run writes in, resuming a stopped run.

``generate_dataset`` writes in ``.OUT.partial`` beside ``OUT`` (a lock holding its PID, the settings it was started
with, each finished scene and its counts) and renames it onto ``OUT`` at the end; a run with the same settings
resumes there, one with other settings starts it anew.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from ..io import atomic_write_json, check_writable, pid_alive, resume_folder

if TYPE_CHECKING:
    from .dataset import SynthConfig

__all__ = ["check_output", "die_with_parent", "is_dataset", "partial_folder", "remove_leftovers", "run_key"]

log = logging.getLogger(__name__)


def die_with_parent(parent: int) -> None:
    """Worker initialiser: the worker is killed when the process that started it (``parent``) dies (Linux), so a
    killed ``synth`` leaves no worker rendering on. A parent killed while the worker was still starting is gone
    already: the worker then leaves at once."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        os._exit(1)


def run_key(model, cfg: SynthConfig) -> dict:
    """What a stopped run must have had for its finished scenes to be kept."""
    return {"config": asdict(cfg), "model_hash": model.model_hash}


def partial_folder(out: Path, model, cfg: SynthConfig) -> Path:
    """The folder this run writes in: a stopped run's of the same settings (resumed), else a new one. Raises
    ``FileExistsError`` while another run writes there."""
    tmp = out.parent / f".{out.name}.partial"
    lock, key_file = tmp / ".lock", tmp / ".run.json"
    if tmp.exists():
        try:
            pid = int(lock.read_text())
        except (OSError, ValueError):
            pid = 0
        if pid and pid != os.getpid() and pid_alive(pid):
            raise FileExistsError(f"{out}: another activepose synth (process {pid}) is writing it; wait for it or "
                                  "choose another output")
    existed = tmp.exists()
    if resume_folder(tmp, run_key(model, cfg), key_file.name):
        log.info("%s: resuming a stopped run (%d scenes done)", out, len(list(tmp.glob("[0-9]" * 6))))
    elif existed:
        log.info("%s: removed a stopped run of other settings", out)
    atomic_write_json(lock, os.getpid())
    return tmp


def is_dataset(path: Path) -> bool:
    """Whether ``path`` is a folder that :func:`generate_dataset` wrote (its ``dataset_info.json`` says so)."""
    try:
        info = json.loads((path / "dataset_info.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("generator") == "activepose synth"


def check_output(out: Path, overwrite: bool) -> bool:
    """Refuse an output that must not be written, before any work; whether an existing dataset will be replaced."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: is a file, not a dataset folder; choose another output")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: output folder exists; choose another or pass overwrite (--overwrite)")
    if out.exists() and not is_dataset(out):
        raise FileExistsError(f"{out}: not a dataset written by activepose synth (no dataset_info.json of it); "
                              "overwrite replaces only those: remove it yourself or choose another output")
    check_writable(out)
    return out.exists()


def remove_leftovers(out: Path) -> None:
    """Remove the partial outputs of runs into ``out`` that were killed (their process is gone)."""
    for p in out.parent.glob(f".{out.name}.partial-*"):
        pid = p.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)
            log.info("removed %s, left by a run that was stopped", p)
