"""Training loses nothing: no silent overwrite, model folders that appear only complete, resumable runs.

Shared by :mod:`train.train`, :mod:`train.imitation` and :mod:`train.sweep`:

- :func:`refuse_existing`: a command that writes a model folder refuses an existing one
  (:class:`FolderExistsError`, naming the folder and ``--overwrite``) and leaves it untouched.
- :func:`partial_path` and :func:`publish`: the folder is written under a hidden sibling,
  ``.<name>.partial-<pid>``, and renamed into place when it is complete. With ``overwrite`` the old
  folder is swapped out by one atomic ``renameat2(RENAME_EXCHANGE)`` (Linux; elsewhere two renames,
  the old folder moved aside first) and deleted after: at no moment does ``<name>`` hold a
  half-written folder. :func:`is_temporary` (a name starting with ``.``) is what the model
  discovery (:func:`train.policies.shipped_models`) skips.
- Run records: a run keeps ``resume.json`` in its run folder (``runs/<run>/``: the save folder,
  the arguments, ``status`` ``training`` or ``done``, the pid); :func:`find_stopped_run` finds the
  stopped run of a save folder for ``--resume``. Checkpoints are folders committed by a rename
  (:func:`commit_dir`): one that exists is complete.
- :func:`rng_state` / :func:`set_rng_state`: python's, numpy's and torch's global generators.
- :func:`fault_point`: a named point where a test makes the process kill itself with ``SIGKILL``
  (``CHAINED_TRAIN_FAULT=name`` or ``name@k``, the k-th time the point is reached), or raise
  :class:`SimulatedKill` (``name@k:raise``, for in-process tests). Nothing happens without the variable.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import pickle
import random
import re
import shutil
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FAULT_ENV",
    "FolderExistsError",
    "SimulatedKill",
    "commit_dir",
    "copy_tree",
    "fault_point",
    "find_stopped_run",
    "is_partial",
    "is_temporary",
    "partial_path",
    "pid_alive",
    "publish",
    "read_record",
    "refuse_existing",
    "remove_stale_partials",
    "rng_state",
    "set_rng_state",
    "write_json",
    "write_record",
]

#: The environment variable of :func:`fault_point`.
FAULT_ENV = "CHAINED_TRAIN_FAULT"
#: The run record's file name in a run folder.
RECORD = "resume.json"
_PARTIAL = re.compile(r"^\.(?P<name>.+)\.(?:partial|old)-(?P<pid>\d+)$")


class FolderExistsError(FileExistsError):
    """A command was asked to write a model folder that exists, without ``--overwrite``."""


class SimulatedKill(BaseException):  # (it stands for a kill, not an error)
    """Raised by :func:`fault_point` in ``:raise`` mode: the in-process stand-in for ``SIGKILL``
    (a ``BaseException``, so that no ``except Exception`` of the code under test catches it)."""


# -- no silent overwrite --------------------------------------------------------------------------------
def refuse_existing(folder: str | Path, overwrite: bool, option: str = "--overwrite") -> None:
    """Raise :class:`FolderExistsError` if ``folder`` exists and ``overwrite`` is false."""
    folder = Path(folder)
    if not overwrite and (folder.exists() or folder.is_symlink()):
        raise FolderExistsError(
            f"{folder} exists: refusing to replace it (left as it was); pass {option} to replace it "
            "(the old folder is replaced only when the new one is complete), or choose another --save-dir"
        )


def exit_on_refusal(main, argv: list[str] | None = None):
    """Run a command's ``main(argv)``; a :class:`FolderExistsError` ends the process with its
    message and exit status 2 instead of a traceback."""
    try:
        return main(argv)
    except FolderExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


# -- atomic model folders -------------------------------------------------------------------------------
def is_temporary(path: str | Path) -> bool:
    """A hidden name (``.<name>.partial-<pid>`` and the like): never a model folder."""
    return Path(path).name.startswith(".")


def is_partial(path: str | Path) -> bool:
    """A temporary sibling of a model folder (``.<name>.partial-<pid>`` or ``.<name>.old-<pid>``)."""
    return bool(_PARTIAL.match(Path(path).name))


def partial_path(folder: str | Path, pid: int | None = None) -> Path:
    """The hidden sibling ``.<name>.partial-<pid>`` a folder is written under."""
    folder = Path(folder)
    return folder.parent / f".{folder.name}.partial-{os.getpid() if pid is None else pid}"


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(folder: str | Path, log=print) -> list[Path]:
    """Delete the temporary siblings of ``folder`` (``.<name>.partial-<pid>``, ``.<name>.old-<pid>``)
    whose process is gone: what a killed run left (unpublished, so nothing refers to it)."""
    folder = Path(folder)
    removed = []
    if not folder.parent.is_dir():
        return removed
    for p in sorted(folder.parent.iterdir()):
        m = _PARTIAL.match(p.name)
        if m and m["name"] == folder.name and int(m["pid"]) != os.getpid() and not pid_alive(int(m["pid"])):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            log(f"[durable] removed {p} (left by a stopped process {m['pid']})")
    return removed


_RENAME_NOREPLACE, _RENAME_EXCHANGE = 1, 2


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """Linux ``renameat2``; False where it is not available (then the caller falls back)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd = -100
    if fn(at_fdcwd, os.fsencode(src), at_fdcwd, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(dst))


def publish(partial: str | Path, folder: str | Path, overwrite: bool = False) -> Path:
    """Rename the complete ``partial`` to ``folder``.

    ``folder`` absent: one rename (``RENAME_NOREPLACE`` where available). ``folder`` present:
    :class:`FolderExistsError` without ``overwrite`` (``partial`` is kept, ``folder`` untouched);
    with it, the two are exchanged atomically and the old one (now under the partial's name)
    deleted. Fault points: ``publish`` (before the rename), ``published`` (after it).
    """
    partial, folder = Path(partial), Path(folder)
    fault_point("publish")
    if folder.exists() or folder.is_symlink():
        refuse_existing(folder, overwrite)
        if _renameat2(partial, folder, _RENAME_EXCHANGE):
            fault_point("published")
            shutil.rmtree(partial)
            return folder
        old = folder.parent / f".{folder.name}.old-{os.getpid()}"
        os.rename(folder, old)
        os.rename(partial, folder)
        fault_point("published")
        shutil.rmtree(old)
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    try:
        done = _renameat2(partial, folder, _RENAME_NOREPLACE)
    except FileExistsError:
        refuse_existing(folder, overwrite)  # appeared in the meantime
        raise
    if not done:
        os.rename(partial, folder)
    fault_point("published")
    return folder


def commit_dir(tmp: str | Path, final: str | Path) -> Path:
    """Rename the complete folder ``tmp`` to ``final`` (replacing an older ``final``)."""
    tmp, final = Path(tmp), Path(final)
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    return final


def copy_tree(src: str | Path, dst: str | Path) -> None:
    """Copy the files of ``src`` into ``dst`` (created); nothing if ``src`` does not exist."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        for p in src.iterdir():
            if p.is_file():
                shutil.copy2(p, dst / p.name)


def write_json(path: str | Path, obj: Any) -> Path:
    """Write JSON through a temporary file and a rename: a reader sees the old or the new file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=float) + "\n")
    os.replace(tmp, path)
    return path


# -- run records ----------------------------------------------------------------------------------------
def write_record(run_dir: str | Path, record: dict) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return write_json(run_dir / RECORD, record)


def read_record(run_dir: str | Path) -> dict | None:
    try:
        return json.loads((Path(run_dir) / RECORD).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def find_stopped_run(run_root: str | Path, save_dir: str | Path | None, kind: str, prefix: str = "",
                     status: str = "training") -> tuple[Path | None, list[Path]]:
    """``(run folder, other such runs)``: the latest run under ``run_root`` of this ``kind`` whose
    record's status is ``status`` (``training``: a stopped run, as a kill leaves it; ``done``) and
    that writes ``save_dir`` (``None``: the runs with a default save folder whose run name starts
    with ``prefix``)."""
    found = []
    root = Path(run_root)
    if not root.is_dir():
        return None, []
    target = None if save_dir is None else Path(save_dir).resolve()
    for rec_file in root.glob(f"*/{RECORD}"):
        rec = read_record(rec_file.parent)
        if not rec or rec.get("kind") != kind or rec.get("status") != status:
            continue
        if target is not None and Path(rec["save_dir"]).resolve() != target:
            continue
        if target is None and (rec.get("save_dir_given") or not rec.get("run_name", "").startswith(prefix)):
            continue
        found.append((rec.get("created", ""), rec_file.parent))
    found.sort()
    runs = [p for _, p in found]
    return (runs[-1] if runs else None), runs[:-1]


# -- random generators ----------------------------------------------------------------------------------
def rng_state() -> dict:
    """The global generators' states: python's ``random``, numpy's legacy ``np.random`` and torch's CPU one."""
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_rng_state(state: dict) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def dump_pickle(path: str | Path, obj: Any) -> None:
    with open(path, "wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)


def load_pickle(path: str | Path) -> Any:
    """Unpickle a file of a run folder (pickles run code: only your own runs' files)."""
    with open(path, "rb") as f:
        return pickle.load(f)  # (the run's own checkpoint)


# -- fault injection (tests) ----------------------------------------------------------------------------
_fault_counts: dict[str, int] = {}


def fault_point(name: str) -> None:
    """A named point of a run: with ``CHAINED_TRAIN_FAULT=name[@k][:raise]`` the process kills itself
    with ``SIGKILL`` (or raises :class:`SimulatedKill`) the k-th time (default first) it gets here."""
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    mode = "kill"
    if spec.endswith(":raise"):
        spec, mode = spec[: -len(":raise")], "raise"
    target, _, k = spec.partition("@")
    if target != name:
        return
    _fault_counts[name] = _fault_counts.get(name, 0) + 1
    if _fault_counts[name] != (int(k) if k else 1):
        return
    print(f"[durable] fault point {name} #{_fault_counts[name]}: {mode}", file=sys.stderr, flush=True)
    if mode == "raise":
        raise SimulatedKill(name)
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def reset_fault_counts() -> None:
    """Forget how often each fault point was reached (in-process tests run several trainings)."""
    _fault_counts.clear()
