"""What a run folder guarantees, in one place: one writer, atomic creation, writes that stay
inside it, and a log that is read back whole or refused.

- **One writer.** :func:`acquire_lock` takes an exclusive ``fcntl.flock`` on ``run.lock`` and
  writes the holder (PID, host, since when, command) into it. The kernel releases the lock when
  the holder exits, however it exits (SIGKILL included), so a lock file left by a dead process
  is stale by construction: the next run takes it over and says whose it was. A second run or
  a resume of a folder in use is refused with a message naming the holder.
- **Atomic creation.** :func:`create_folder` builds a new run folder in a hidden sibling
  (``.cablegrad-new-*``), writes its first state there and renames it into place, so the folder
  either does not exist or holds a run that ``--resume`` continues.
- **Nothing outside.** Every path a run writes goes through :func:`inside`, which refuses one
  that is absolute, climbs out with ``..`` or resolves (through a symbolic link) outside.
- **No lost line.** :func:`read_log` reads ``log.jsonl`` whole: a corrupt line is refused with
  its number, never dropped with what follows it; only a torn last line (a kill during the
  write) of an iteration the state does not count is dropped. :func:`reconcile` matches the log
  with ``state.json`` or refuses.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cablegrad.errors import CablegradError, InputError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: exclusive creation instead (see _lock_excl)
    fcntl = None

LOCK = "run.lock"
#: Prefix of the hidden sibling a new run folder is built in.
NEW_PREFIX = ".cablegrad-new-"
#: A sibling younger than this without a lock may still be starting: it is left alone.
ABANDONED_AFTER_S = 60.0


class RunFolderError(InputError):
    """A run folder that cannot be used as asked: in use, not a run folder, a log that does not
    match its state, a path that would leave the folder."""


class RunFailed(CablegradError):
    """A run that started and failed; ``summary.json`` says ``failed`` and why, and
    ``cablegrad run --resume`` finishes it once the cause is gone."""


class RunFolderNote(UserWarning):
    """Something a run did to its folder that the user should know (a stale lock taken over, a
    torn log line dropped)."""


def _link_in(out: Path, rel: Path) -> Path | None:
    """The first component of ``out / rel`` below `out` that is a symbolic link, else None."""
    current = Path(out)
    for part in rel.parts:
        current = current / part
        if current.is_symlink():
            return current
    return None


def inside(out: Path, relative: str | Path) -> Path:
    """The path `relative` inside the run folder `out`, checked to stay inside it.

    Every file a run, a sweep or ``cablegrad export`` writes or replaces in a folder goes
    through here (temporary siblings too, see :func:`write_json`).

    **Arguments:**

    - `out`: the run folder.
    - `relative`: a path relative to it, e.g. ``"distance_maps/ball.png"``.

    **Returns:** ``out / relative``.

    **Raises:** :class:`RunFolderError` when `relative` is absolute, has a ``..`` component,
    resolves outside `out`, or passes through a symbolic link inside the folder (wherever it
    points: a run folder holds no links, so a link there was planted).
    """
    rel = Path(relative)
    if rel.is_absolute() or rel.drive or ".." in rel.parts or str(relative) in ("", "."):
        raise RunFolderError(f"refusing to write {str(relative)!r}: a run writes only to paths "
                             f"inside its folder {out}")
    target = Path(out) / rel
    base = Path(out).resolve()
    link = _link_in(out, rel)
    if link is not None:
        real = link.resolve()
        where = "inside" if real == base or base in real.parents else "outside"
        raise RunFolderError(f"refusing to write {target}: {link} is a symbolic link (it "
                             f"resolves to {real}, {where} the run folder {base}); a run "
                             f"folder holds no links: remove the link")
    real = target.resolve()
    if real != base and base not in real.parents:
        raise RunFolderError(f"refusing to write {target}: it resolves to {real}, outside the "
                             f"run folder {base} (a symbolic link?); remove the link")
    return target


def subfolder(out: Path, name: str) -> Path:
    """``inside(out, name)``, created if missing."""
    folder = inside(out, name)
    folder.mkdir(exist_ok=True)
    return inside(out, name)  # again: the folder may have been a dangling link


def check_no_links(out: Path) -> None:
    """Refuse a run folder holding a symbolic link anywhere inside it, naming the link.

    Called before a resume or an export reads or writes anything, so a planted link (a
    ``run.lock`` pointing at a file elsewhere, say) is found before it is written through.
    """
    for root, dirs, files in os.walk(out):
        for name in sorted(dirs + files):
            path = Path(root) / name
            if path.is_symlink():
                raise RunFolderError(f"{path} is a symbolic link (to {os.readlink(path)}); a "
                                     f"run folder holds no links, so this one was planted: "
                                     f"remove it (nothing was changed)")


def _open_new(path: Path, flags: int) -> int:
    """``os.open`` of a file the project writes, never through a symbolic link."""
    try:
        return os.open(path, flags | getattr(os, "O_NOFOLLOW", 0), 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP or Path(path).is_symlink():
            raise RunFolderError(f"refusing to write {path}: it is a symbolic link; a run "
                                 f"folder holds no links: remove it") from None
        raise


def write_bytes(path: Path, data: bytes) -> None:
    """Write a file atomically (through a ``.tmp`` sibling, never through a link)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink():
        raise RunFolderError(f"refusing to write {tmp}: it is a symbolic link; a run folder "
                             f"holds no links: remove it")
    fd = _open_new(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if not tmp.is_symlink():
            tmp.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """:func:`write_bytes` of UTF-8 text."""
    write_bytes(path, text.encode())


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically: a reader (or a resumed run) never sees half a file."""
    write_text(path, json.dumps(data, indent=1))


def append_line(path: Path, row: dict) -> None:
    """Append one JSON line and make it durable before the state counts it."""
    data = (json.dumps(row) + "\n").encode()
    fd = _open_new(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def read_json(path: Path, what: str) -> Any:
    """Read a JSON file of the run folder, refusing a missing or corrupt one clearly."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunFolderError(f"{path.parent} is not a run folder: it has no {path.name} "
                             f"({what}); give the folder `cablegrad run` wrote") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{path} ({what}) is not valid JSON ({exc}); it is replaced "
                             f"atomically by the run, so it was damaged from outside: restore "
                             f"it or start a new run") from None
    except OSError as exc:
        raise RunFolderError(f"cannot read {path} ({what}): {exc.strerror}") from None


# ----------------------------------------------------------------------------- the lock


@dataclass
class RunLock:
    """An exclusive lock on a run folder, held until :meth:`release`.

    **Fields:** `path` (the lock file), `previous` (the record of a dead holder whose lock was
    taken over, else None).
    """

    path: Path
    fd: int | None
    previous: dict | None = None
    _inode: int = field(default=0, repr=False)

    def moved(self, folder: Path) -> None:
        """The folder holding the lock was renamed to `folder`."""
        self.path = Path(folder) / LOCK

    def release(self) -> None:
        """Remove the lock file and release the lock (idempotent)."""
        if self.fd is None:
            return
        try:
            # Unlink while still holding it: a process waiting on the old file sees that its
            # inode is gone and tries again on a fresh one.
            if os.stat(self.path).st_ino == self._inode:
                os.unlink(self.path)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


def _holder_record() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "command": " ".join(["cablegrad", *sys.argv[1:]])[:300]}


def describe_holder(record: dict | None) -> str:
    """``PID 123 on host h since 2025-01-01T10:00:00 (cablegrad run ...)``."""
    if not record:
        return "another process (it has not written its name yet)"
    text = f"PID {record.get('pid')} on host {record.get('host')} since {record.get('since')}"
    return text + (f" ({record['command']})" if record.get("command") else "")


def _read_record(fd: int) -> dict | None:
    try:
        raw = os.pread(fd, 4096, 0)
        record = json.loads(raw) if raw.strip() else None
        return record if isinstance(record, dict) else None
    except (OSError, ValueError):
        return None


def acquire_lock(folder: Path) -> RunLock:
    """Take the exclusive lock of run folder `folder`.

    **Returns:** the :class:`RunLock`; its `previous` is the record of a dead holder whose
    stale lock was taken over (a :class:`RunFolderNote` warning says so too).

    **Raises:** :class:`RunFolderError` naming the holder when the folder is in use, or saying
    why the lock cannot be written (a read-only folder).
    """
    folder = Path(folder)
    path = folder / LOCK
    if fcntl is None:  # pragma: no cover
        return _lock_excl(folder)
    while True:
        try:
            fd = _open_new(path, os.O_RDWR | os.O_CREAT)
        except OSError as exc:
            raise RunFolderError(f"cannot lock the run folder {folder}: {exc.strerror} "
                                 f"({path}); it must be a folder you can write to") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_record(fd)
            os.close(fd)
            raise RunFolderError(
                f"the run folder {folder} is in use by {describe_holder(holder)}; wait for it "
                f"to end or stop it (kill {holder.get('pid') if holder else 'it'}), then "
                f"resume with cablegrad run --resume {folder}") from None
        except OSError as exc:
            os.close(fd)
            raise RunFolderError(f"cannot lock the run folder {folder}: {exc.strerror}; its "
                                 f"file system does not support locks (fcntl.flock): use a "
                                 f"local folder for --out") from None
        try:
            inode = os.fstat(fd).st_ino
            same = os.stat(path).st_ino == inode
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder released and removed it between our open and lock: again
    previous = _read_record(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(_holder_record()).encode(), 0)
    os.fsync(fd)
    lock = RunLock(path, fd, previous, inode)
    if previous:
        warnings.warn(f"took over the lock of {folder} left by {describe_holder(previous)}, "
                      f"which is no longer running", RunFolderNote, stacklevel=2)
    return lock


def lock_holder(folder: Path):
    """Whether a live process holds the lock of run folder `folder`, without taking it.

    **Returns:** False when nobody does; else the holder's record (None if it wrote none).
    """
    path = Path(folder) / LOCK
    if fcntl is None or not path.is_file() or path.is_symlink():
        return False
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_record(fd)
        except OSError:
            return False
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def _pid_alive(pid) -> bool:  # pragma: no cover - used where fcntl is missing
    try:
        os.kill(int(pid), 0)
    except (ProcessLookupError, ValueError, TypeError):
        return False
    except PermissionError:
        return True
    return True


def _lock_excl(folder: Path) -> RunLock:  # pragma: no cover - Windows
    path = folder / LOCK
    previous = None
    for _ in range(3):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            record = json.loads(path.read_text() or "null")
            if record and (record.get("host") != socket.gethostname()
                           or _pid_alive(record.get("pid"))):
                raise RunFolderError(f"the run folder {folder} is in use by "
                                     f"{describe_holder(record)}; wait for it to end") from None
            previous = record
            path.unlink(missing_ok=True)
            continue
        os.write(fd, json.dumps(_holder_record()).encode())
        return RunLock(path, fd, previous, os.fstat(fd).st_ino)
    raise RunFolderError(f"could not lock the run folder {folder}; try again")


# ----------------------------------------------------------------------------- creation


def _remove_abandoned(parent: Path) -> None:
    """Remove hidden siblings left by runs killed while creating their folder."""
    if fcntl is None:  # pragma: no cover - without flock a live creator cannot be told apart
        return
    try:
        candidates = [p for p in parent.iterdir() if p.name.startswith(NEW_PREFIX)]
    except OSError:
        return
    for p in candidates:
        try:
            if time.time() - p.stat().st_mtime < ABANDONED_AFTER_S or not (p / LOCK).is_file():
                continue
            fd = os.open(p / LOCK, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # its creator is alive
            finally:
                os.close(fd)
            shutil.rmtree(p, ignore_errors=True)
        except OSError:
            continue


class FolderExists(RunFolderError):
    """The asked-for run folder already holds files."""


def _check_target(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder; choose another --out")
    if out.is_dir() and any(out.iterdir()):
        hint = (f"pass --resume {out} to continue that run, or choose another --out"
                if (out / "state.json").is_file() else "choose another --out or empty it")
        raise FolderExists(f"run folder {out} already holds files; {hint}")


def create_folder(out: Path, write_first_state) -> RunLock:
    """Create the run folder `out` atomically with its first state, and lock it.

    **Arguments:**

    - `out`: the folder to create; it may exist if empty.
    - `write_first_state`: called with the hidden sibling being built; writes every file the
      folder starts with.

    **Returns:** the :class:`RunLock` of the new folder (held).

    **Raises:** :class:`RunFolderError` when `out` is a file, holds files, or its parent cannot
    be written.
    """
    out = Path(out)
    target = out.resolve() if out.is_symlink() else out
    _check_target(target)
    parent = target.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        _remove_abandoned(parent)
        tmp = Path(tempfile.mkdtemp(prefix=NEW_PREFIX, dir=parent))
    except OSError as exc:
        raise RunFolderError(f"cannot create the run folder {out}: {exc.strerror} "
                             f"({exc.filename}); choose an --out you can write to") from None
    lock = None
    try:
        lock = acquire_lock(tmp)
        write_first_state(tmp)
        try:
            os.rename(tmp, target)  # replaces an empty folder atomically (POSIX)
        except OSError as exc:
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                _check_target(target)  # someone else's run got there first
            raise
        lock.moved(target)
        return lock
    except BaseException as exc:
        if lock is not None:
            lock.release()
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise RunFolderError(f"cannot create the run folder {out}: {exc.strerror}; choose "
                                 f"an --out you can write to (nothing was left there)") from None
        raise


# ----------------------------------------------------------------------------- the log


def read_log(path: Path, completed: int) -> tuple[list[dict], bool]:
    """Every iteration's row of ``log.jsonl``, checked line by line.

    **Arguments:**

    - `path`: the log.
    - `completed`: the iterations ``state.json`` counts as done.

    **Returns:** ``(rows, torn)``: the whole lines, and whether a torn last line (a write cut
    by a kill, of an iteration the state does not count) was left out.

    **Raises:** :class:`RunFolderError` naming the line when a whole line is not JSON or is not
    the iteration its position says, or when the torn line is one the state counts.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        if completed == 0:
            return [], False
        raise RunFolderError(f"{path} is missing but state.json counts {completed} iterations; "
                             f"restore the log or start a new run") from None
    lines = data.split(b"\n")
    torn = lines.pop()  # b"" when the file ends with a newline, as every whole line does
    rows = []
    for number, raw in enumerate(lines, 1):
        try:
            row = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunFolderError(
                f"{path}: line {number} of {len(lines)} is not valid JSON ({exc}); a run never "
                f"writes such a line, so the log was damaged: restore it (nothing was changed)"
                f" or start a new run") from None
        if not isinstance(row, dict) or row.get("iteration") != number - 1:
            found = row.get("iteration") if isinstance(row, dict) else type(row).__name__
            raise RunFolderError(f"{path}: line {number} should hold iteration {number - 1}, "
                                 f"found {found!r}; restore the log (nothing was changed) or "
                                 f"start a new run")
        missing = [key for key in ("loss", "p", "grad") if key not in row]
        if missing:
            raise RunFolderError(f"{path}: line {number} lacks {missing[0]!r}; a run never "
                                 f"writes such a line, so the log was damaged: restore it "
                                 f"(nothing was changed) or start a new run")
        rows.append(row)
    if torn and completed > len(rows):
        raise RunFolderError(f"{path}: line {len(rows) + 1} is cut short, but state.json counts "
                             f"{completed} iterations done; restore the log or start a new run")
    return rows, bool(torn)


def reconcile(out: Path, state: dict, *, write: bool = True):
    """The log rows of the iterations `state` counts, with ``log.jsonl`` rewritten (atomically)
    when it holds a torn last line or the line of the iteration written after the last state.

    With ``write=False`` nothing is rewritten: returns ``(rows, whether a rewrite is due)``.

    **Raises:** :class:`RunFolderError` when the state is ahead of the log, the log more than
    one iteration ahead of the state, or the last counted line disagrees with the state.
    """
    path = out / "log.jsonl"
    completed = int(state["iteration"])
    rows, torn = read_log(path, completed)
    dropped = []
    if torn:
        dropped.append(f"a torn last line (iteration {len(rows)})")
    if len(rows) == completed + 1:
        # A kill between the log line and the state: the iteration is done again on resume.
        dropped.append(f"the line of iteration {completed}, written after the last state")
        rows = rows[:completed]
    elif len(rows) > completed + 1:
        raise RunFolderError(f"{path} holds {len(rows)} iterations but state.json counts "
                             f"{completed}: more than the one line a kill can leave ahead; the "
                             f"files do not belong together; restore state.json or start a new "
                             f"run (nothing was changed)")
    elif len(rows) < completed:
        raise RunFolderError(f"state.json counts {completed} iterations but {path} holds only "
                             f"{len(rows)}: the log lost lines; restore it or start a new run "
                             f"(nothing was changed)")
    if completed and rows[-1].get("loss") != state.get("prev_loss"):
        raise RunFolderError(f"{path}: line {completed} (loss {rows[-1].get('loss')!r}) does "
                             f"not match state.json (previous loss {state.get('prev_loss')!r}):"
                             f" the two files are not from the same run; restore them or start "
                             f"a new run (nothing was changed)")
    if not write:
        return rows, bool(dropped)
    if dropped:
        write_text(path, "".join(json.dumps(r) + "\n" for r in rows))
        warnings.warn(f"{path}: dropped {' and '.join(dropped)}; the run continues from "
                      f"iteration {completed}", RunFolderNote, stacklevel=2)
    return rows
