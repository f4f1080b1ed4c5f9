"""Writing outputs so that nothing of the user's is ever lost.

Every file or folder sysid writes is recorded in a *manifest*, ``.sysid-manifest.json``: an
output folder holds its own (kind ``"folder"``: sysid owns the whole folder), and a folder
that receives single output files holds one listing just those files (kind ``"files"``).
Each entry keeps the file's SHA-256, so ``force`` replaces only an output that sysid wrote
and that is unchanged since; anything else is refused with one line naming it.

A target is planned before any work (:func:`plan_folder`, :func:`plan_file`): the checks run,
and an advisory lock (``flock`` on ``.NAME.sysid-lock`` beside the target) is taken and held
until the target is committed or closed, so a second run into the same target fails at once
instead of silently replacing the first one's result. Committing writes into a staging name
beside the target and swaps it in: with Linux's ``renameat2(RENAME_EXCHANGE)`` the swap is one
atomic step, so at every instant the target is the complete previous output or the complete
new one; where the file system lacks it, the previous output is renamed to
``.NAME.sysid-old-PID`` first and a later run recovers a half-done swap. SIGINT and SIGTERM
are held back during the swap.

Single files are recorded in their folder's manifest as one step with the files: the new
manifest is written to a temporary name (where a full disk fails it, nothing is installed)
before any file is renamed into place, and where a later rename fails the files installed
so far are put back as they were, so a command never reports failure with its output in
place. A ``.sysid-manifest.json`` that sysid did not write (a folder, a link, a user's file
that is not JSON of the manifest's form) is refused when the file is planned, never
replaced; so is a lock path that is a symbolic link (sysid's locks are plain files: a link
is not removed, it may be the user's, nor followed).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import signal
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from .errors import OutputError

T = TypeVar("T")

MANIFEST = ".sysid-manifest.json"
"""Name of the manifest file that records what sysid wrote in a folder."""

_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_BLOCKED = (signal.SIGINT, signal.SIGTERM)


# --- manifests -------------------------------------------------------------------------------


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_manifest(folder: Path) -> dict[str, Any] | None:
    """The manifest of ``folder`` (``{"kind", "files": {name: {"sha256", ...}}}``), or None
    when there is none or it is not one sysid wrote (unreadable, not the expected shape)."""
    path = Path(folder) / MANIFEST
    try:
        if path.is_symlink() or not path.is_file():
            return None
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    if (not isinstance(document, dict) or document.get("kind") not in ("folder", "files")
            or not isinstance(document.get("files"), dict)):
        return None
    for entry in document["files"].values():
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            return None
    return document


def _manifest_document(kind: str, files: Mapping[str, dict[str, Any]]) -> str:
    from . import __version__

    return json.dumps({"kind": kind, "written_by": f"sysid {__version__}",
                       "files": dict(sorted(files.items()))}, indent=2) + "\n"


def json_text(document: dict) -> str:
    """``document`` as indented, strict JSON (what every command writes): a number that is
    not finite (NaN, ±inf; no JSON number can hold it) is written as null, and the key
    ``"non_finite"`` lists each one by its place (``"logs[0].fit_percent.theta"``) with
    what it was (``"nan"``, ``"inf"``, ``"-inf"``), so a reader sees why it is null."""
    replaced: dict[str, str] = {}

    def strict(value, where: str):
        if isinstance(value, dict):
            return {key: strict(item, f"{where}.{key}" if where else str(key))
                    for key, item in value.items()}
        if isinstance(value, list | tuple):
            return [strict(item, f"{where}[{k}]") for k, item in enumerate(value)]
        if isinstance(value, float | np.floating) and not math.isfinite(value):
            replaced[where] = "nan" if math.isnan(value) else "inf" if value > 0 else "-inf"
            return None
        return value

    clean = strict(document, "")
    if replaced:
        clean["non_finite"] = {**clean.get("non_finite", {}), **replaced}
    return json.dumps(clean, indent=2, allow_nan=False) + "\n"


def write_atomically(path: str | os.PathLike, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temporary name beside ``path``, flush it to disk and rename
    it into place: ``path`` is the old file or the complete new one, never a partial one.
    The one atomic single-file writer (``save_params``, ``save_experiment``, manifests)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.sysid-tmp-{os.getpid()}")
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _write_atomically(path: Path, text: str) -> None:
    write_atomically(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _entry(path: Path, command: str) -> dict[str, Any]:
    return {"sha256": file_digest(path), "bytes": path.stat().st_size, "command": command}


def _unlisted_or_changed(folder: Path, manifest: Mapping[str, Any]) -> str | None:
    """Why ``folder`` is not wholly sysid's (the first foreign or changed entry), or None."""
    listed = manifest["files"]
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if entry.name == MANIFEST:
            continue
        where = Path(folder) / entry.name
        if entry.is_symlink() or not entry.is_file(follow_symlinks=False):
            return f"{where} is not a file sysid wrote"
        if entry.name not in listed:
            return f"{where} was not written by sysid"
        if file_digest(where) != listed[entry.name]["sha256"]:
            return f"{where} changed since sysid wrote it"
    return None


# --- locks -----------------------------------------------------------------------------------


class _Lock:
    """An exclusive, non-blocking ``flock`` on ``.NAME.sysid-lock`` beside a target."""

    def __init__(self, target: Path, label: str):
        self.path = target.with_name(f".{target.name}.sysid-lock")
        while True:
            try:  # never through a link: a link here is not sysid's, and is left alone
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW,
                             0o644)
            except OSError as err:
                if err.errno == errno.ELOOP or os.path.islink(self.path):
                    raise OutputError(f"{label}: the lock path {self.path} is a symbolic link "
                                      "(sysid's locks are plain files, and sysid does not "
                                      "write through links); remove the link") from None
                raise OutputError(f"{label}: cannot create the lock {self.path} "
                                  f"({err.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise OutputError(f"{label}: another sysid run is writing it (lock "
                                  f"{self.path}); wait for it to finish or choose another "
                                  "output") from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:  # not a lock file that its holder unlinked while we waited on it
                self.fd: int | None = fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            os.close(self.fd)
            self.fd = None


# --- signal-safe renames ---------------------------------------------------------------------


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back so a swap is never cut in half: while inside, a signal is
    only recorded, and on exit the handler it would have run is run.

    (Masking the signals with ``pthread_sigmask`` is not enough: it masks the calling thread
    only, and JAX's threads would still take the signal and have Python run the handler as
    soon as the main thread's system call returns.)
    """
    arrived: list[int] = []
    try:
        previous = {signum: signal.signal(signum, lambda n, frame: arrived.append(n))
                    for signum in _BLOCKED}
    except ValueError:  # not the main thread: signals are the main thread's business
        yield
        return
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in arrived[:1]:
            handler = previous[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


_renameat2: Any = None


def _rename2(source: Path, target: Path, flags: int) -> bool:
    """``renameat2(source, target, flags)``; False when the kernel or file system lacks it."""
    global _renameat2
    if _renameat2 is None:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        _renameat2 = getattr(libc, "renameat2", False)
        if _renameat2:
            _renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int,
                                   ctypes.c_char_p, ctypes.c_uint]
    if not _renameat2:
        return False
    status = _renameat2(_AT_FDCWD, os.fsencode(source), _AT_FDCWD, os.fsencode(target), flags)
    if status == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(target))


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _install(staged: Path, target: Path, *, replace: bool, old: Path,
             hook: Callable[[str], None]) -> None:
    """Put ``staged`` at ``target`` (swapping out a previous ``target`` when ``replace``);
    the caller holds the signals back."""
    if not replace:
        hook("install")
        if not _rename2(staged, target, _RENAME_NOREPLACE):
            if os.path.lexists(target):
                raise FileExistsError(errno.EEXIST, "appeared while sysid worked", str(target))
            os.rename(staged, target)
    elif _rename2(staged, target, _RENAME_EXCHANGE):
        hook("exchanged")  # target: the new output; staged: the previous one
        _remove(staged)
    else:
        os.rename(target, old)
        try:
            hook("old-moved")  # the half-done swap: a kill here is mended by recover()
            os.rename(staged, target)
        except BaseException:
            os.rename(old, target)
            raise
        try:
            hook("installed")
        finally:
            _remove(old)
    _fsync_folder(target.parent)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _no_hook(step: str) -> None:
    pass


# --- checks shared by files and folders ------------------------------------------------------


def _check_parent(target: Path, label: str) -> None:
    parent = target.parent
    try:
        if not parent.is_dir():
            raise OutputError(f"{label}: folder {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(f"{label}: folder {str(parent)!r} is not writable")
        os.lstat(target)
    except FileNotFoundError:
        return
    except OSError as err:
        raise OutputError(f"{label}: cannot use this path ({err.strerror})") from None


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def _holds(folder: Path, path: Path) -> bool:
    folder, path = _resolved(folder), _resolved(path)
    return path == folder or folder in path.parents


# --- folders ---------------------------------------------------------------------------------


class FolderTarget:
    """A planned output folder, locked for this run; :meth:`commit` writes it."""

    def __init__(self, path: Path, label: str, *, replace: bool, command: str,
                 force: bool, inputs: tuple[Path, ...]):
        self.path, self.label, self.replace = path, label, replace
        self.command, self.force, self.inputs = command, force, inputs
        self.committed = False
        self._lock: _Lock | None = None

    @property
    def existed(self) -> bool:
        """Whether there was a previous output (which stays unchanged until the commit)."""
        return self.replace

    def commit(self, fill: Callable[[Path], T], *,
               hook: Callable[[str], None] = _no_hook) -> T:
        """Call ``fill(staging)`` on a fresh hidden folder beside the target, record what it
        wrote in the manifest, and swap it in. ``hook(step)`` is called between the steps
        (fault-injection tests raise there). Returns what ``fill`` returns."""
        staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.sysid-new-{os.getpid()}-",
                                        dir=self.path.parent))
        try:
            os.chmod(staging, 0o777 & ~_umask())
            result = fill(staging)
            hook("filled")
            files = {}
            for entry in sorted(os.scandir(staging), key=lambda e: e.name):
                if not entry.is_file(follow_symlinks=False):
                    raise OutputError(f"{self.label}: {entry.name} is not a plain file")
                files[entry.name] = _entry(Path(entry.path), self.command)
            _write_atomically(staging / MANIFEST, _manifest_document("folder", files))
            hook("manifest")
            self._recheck()
            with _signals_held():  # a signal held here arrives once the swap is complete
                _install(staging, self.path, replace=self.replace,
                         old=self.path.with_name(f".{self.path.name}.sysid-old-{os.getpid()}"),
                         hook=hook)
                self.committed = True
            return result
        finally:
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)
            self.close()

    def _recheck(self) -> None:
        """The previous output may have gained a file while sysid worked: check again."""
        if os.path.lexists(self.path) != self.replace:
            raise OutputError(f"{self.label}: appeared or vanished while sysid worked; "
                              "nothing was written")
        if self.replace:
            _check_replaceable_folder(self.path, self.label, self.inputs)

    def __enter__(self) -> FolderTarget:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the lock (idempotent); the target is left as it is."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_replaceable_folder(path: Path, label: str, inputs: tuple[Path, ...]) -> None:
    for source in inputs:
        if _holds(path, source):
            raise OutputError(f"{label}: holds the input {source}; sysid never replaces a "
                              "folder holding its own input (choose another folder)")
    manifest = read_manifest(path)
    if manifest is None or manifest["kind"] != "folder":
        raise OutputError(f"{label}: is not a sysid output folder (no {MANIFEST} of kind "
                          "'folder'); --force replaces only what sysid wrote: move it away or "
                          "choose another folder")
    problem = _unlisted_or_changed(path, manifest)
    if problem is not None:
        raise OutputError(f"{label}: {problem}; --force replaces only sysid's unchanged "
                          "outputs: move it away or choose another folder")


def plan_folder(path: str | os.PathLike, *, force: bool, command: str, label: str | None = None,
                inputs: Iterable[str | os.PathLike] = ()) -> FolderTarget:
    """Check that ``path`` may receive a new output folder, lock it and mend an interrupted
    earlier swap; raise :class:`~sysid.OutputError` (one line) otherwise.

    Refused: the current folder or one above it, a symbolic link, anything but a folder, an
    existing folder without ``force``, and with ``force`` a folder that is not an unchanged
    sysid output (see the module docstring) or that holds one of ``inputs``.
    """
    path = Path(path)
    label = label or str(path)
    if path.name in ("", ".", "..") or _holds(path, Path.cwd()):
        raise OutputError(f"{label}: is the current folder or one above it; give a new "
                          "folder's name")
    _check_parent(path, label)
    target = FolderTarget(path, label, replace=False, command=command, force=force,
                          inputs=tuple(Path(p) for p in inputs))
    target._lock = _Lock(path, label)
    try:
        recover(path)
        if path.is_symlink():
            raise OutputError(f"{label}: is a symbolic link; sysid does not write through "
                              "links (give the folder itself)")
        if os.path.lexists(path):
            if not path.is_dir():
                kind = "a file" if path.is_file() else "a device, pipe or socket"
                raise OutputError(f"{label}: is {kind}, not a folder")
            if not force:
                raise OutputError(f"{label}: folder exists (pass --force to replace a "
                                  "previous sysid output)")
            _check_replaceable_folder(path, label, target.inputs)
            target.replace = True
    except BaseException:
        target.close()
        raise
    return target


def recover(path: Path) -> list[str]:
    """Mend what an interrupted swap into ``path`` left (call with the lock held): restore
    the previous output if the target is missing, and remove staging folders and temporary
    files. Returns one line per action taken."""
    path = Path(path)
    actions: list[str] = []
    parent = path.parent if str(path.parent) else Path(".")
    try:
        names = os.listdir(parent)
    except OSError:
        return actions
    olds = sorted(n for n in names if n.startswith(f".{path.name}.sysid-old-"))
    news = [n for n in names if n.startswith(f".{path.name}.sysid-new-")
            or n.startswith(f".{path.name}.sysid-tmp-")]
    for name in olds:
        old = parent / name
        if not os.path.lexists(path) and read_manifest(old) is not None:
            os.rename(old, path)
            actions.append(f"restored the previous {path} from an interrupted run")
        else:
            _remove(old)
    for name in news:
        _remove(parent / name)
        actions.append(f"removed {parent / name} left by an interrupted run")
    return actions


# --- single files ----------------------------------------------------------------------------


class FileTargets:
    """Planned output files, locked for this run; :meth:`commit` writes them all."""

    def __init__(self, command: str):
        self.command = command
        self.paths: list[tuple[Path, str, bool]] = []  # (path, label, replaces)
        self._locks: list[_Lock] = []
        self.committed = False

    @property
    def existed(self) -> bool:
        return any(replaces for _, _, replaces in self.paths)

    def commit(self, writers: Mapping[Path, Callable[[Path], None]], *,
               hook: Callable[[str], None] = _no_hook) -> None:
        """Write each planned file with ``writers[path](tmp)`` into a temporary file beside
        it, write each folder's new manifest to its own temporary file, then, with signals
        held, rename the files and the manifests into place. Either every file is installed
        and recorded or, where a step fails, the installed ones are put back as they were
        (a previous output restored, a new one removed) and the error names the file."""
        temporaries: dict[Path, Path] = {}
        manifests: dict[Path, Path] = {}  # folder -> its staged manifest
        folder_locks: list[int] = []
        try:
            for path, _label, _replaces in self.paths:
                tmp = path.with_name(f".{path.name}.sysid-tmp-{os.getpid()}")
                temporaries[path] = tmp
                try:
                    writers[path](tmp)
                except OSError as err:
                    raise OutputError(f"cannot write {path} ({err.strerror})") from None
                hook(f"wrote {path.name}")
            for path, label, replaces in self.paths:
                if os.path.lexists(path) != replaces:
                    raise OutputError(f"{label}: appeared or vanished while sysid worked; "
                                      "nothing was written")
                if replaces:
                    _check_replaceable_file(path, label)
            for folder, paths in _by_folder(p for p, _, _ in self.paths).items():
                folder_locks.append(_lock_folder(folder))  # other runs update this manifest
                manifests[folder] = _stage_manifest(
                    folder, {path.name: _entry(temporaries[path], self.command)
                             for path in paths})
            hook("manifest")
            with _signals_held():
                installed: list[tuple[Path, Path | None]] = []  # (target, its previous copy)
                try:
                    for path, _label, replaces in self.paths:
                        installed.append((path, _install_file(temporaries[path], path,
                                                              replace=replaces)))
                        hook(f"installed {path.name}")
                    for folder, staged in manifests.items():
                        manifest = folder / MANIFEST
                        _files_manifest(folder)  # still sysid's (or none)
                        try:
                            installed.append((manifest, _install_file(
                                staged, manifest, replace=os.path.lexists(manifest))))
                        except OSError as err:
                            raise OutputError(f"cannot write {manifest} ({err.strerror}); "
                                              "nothing was written") from None
                except BaseException:
                    for path, previous in reversed(installed):
                        _uninstall_file(path, previous)
                    raise
                self.committed = True
                for _path, previous in installed:
                    if previous is not None:
                        _remove(previous)
                for folder in manifests:
                    _fsync_folder(folder)
        finally:
            for tmp in (*temporaries.values(), *manifests.values()):
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
            for fd in folder_locks:
                os.close(fd)
            self.close()

    def __enter__(self) -> FileTargets:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the locks (idempotent); the targets are left as they are."""
        for lock in self._locks:
            lock.release()
        self._locks.clear()


def _by_folder(paths: Iterable[Path]) -> dict[Path, list[Path]]:
    """``paths`` by their folder, one entry per real folder (so that one folder named two
    ways gets one manifest and one lock), in a fixed order (so that runs that lock the same
    folders never wait on each other in a cycle)."""
    folders: dict[str, tuple[Path, list[Path]]] = {}
    for path in paths:
        folders.setdefault(os.path.realpath(path.parent), (path.parent, []))[1].append(path)
    return {folder: group for _, (folder, group) in sorted(folders.items())}


def _lock_folder(folder: Path) -> int:
    """An exclusive ``flock`` on ``folder`` itself (held briefly: other runs update the same
    manifest); returns the descriptor to close."""
    fd = os.open(folder if str(folder) else ".", os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def _files_manifest(folder: Path, label: str | None = None) -> dict[str, Any]:
    """The manifest that single output files in ``folder`` are added to: the folder's own,
    or a new empty one where there is none. Raise :class:`~sysid.OutputError` (one line)
    where ``.sysid-manifest.json`` is something sysid did not write (a folder, a link, a
    user's file that is not JSON of sysid's manifest form): sysid never replaces it."""
    path = Path(folder) / MANIFEST
    prefix = f"{label}: " if label else ""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return {"kind": "files", "files": {}}
    except OSError as err:
        raise OutputError(f"{prefix}cannot read {path} ({err.strerror})") from None
    manifest = read_manifest(folder) if stat.S_ISREG(mode) else None
    if manifest is None:
        what = ("a folder" if stat.S_ISDIR(mode) else "a symbolic link" if stat.S_ISLNK(mode)
                else "not a regular file" if not stat.S_ISREG(mode)
                else "not a sysid manifest (not JSON of sysid's manifest form)")
        raise OutputError(f"{prefix}{path} is {what}; sysid records its outputs there and "
                          "never replaces what it did not write: move it away or write into "
                          "another folder")
    return manifest


def _write_synced(path: Path, text: str) -> None:
    """Write ``text`` to the new file ``path`` and flush it to disk."""
    with open(path, "x", encoding="utf-8") as stream:
        stream.write(text)
        stream.flush()
        os.fsync(stream.fileno())


def _stage_manifest(folder: Path, entries: Mapping[str, dict[str, Any]]) -> Path:
    """Write ``folder``'s manifest with ``entries`` added to a temporary name beside it,
    flushed to disk, and return that name (the caller renames it into place)."""
    manifest = _files_manifest(folder)
    files = {**manifest["files"], **entries}
    staged = Path(folder) / f"{MANIFEST}.sysid-tmp-{os.getpid()}"
    try:
        with contextlib.suppress(FileNotFoundError):
            staged.unlink()  # left by a killed run whose process id this one has now
        _write_synced(staged, _manifest_document(manifest["kind"], files))
    except OSError as err:
        with contextlib.suppress(OSError):
            staged.unlink()
        raise OutputError(f"cannot write {Path(folder) / MANIFEST} ({err.strerror}); "
                          "nothing was written") from None
    return staged


def _install_file(staged: Path, target: Path, *, replace: bool) -> Path | None:
    """Rename ``staged`` to ``target``; return where the previous ``target`` now is (None
    when there was none), for :func:`_uninstall_file` or removal."""
    if not replace:
        if not _rename2(staged, target, _RENAME_NOREPLACE):
            if os.path.lexists(target):
                raise FileExistsError(errno.EEXIST, "appeared while sysid worked", str(target))
            os.rename(staged, target)
        return None
    if _rename2(staged, target, _RENAME_EXCHANGE):
        return staged  # now the previous file
    previous = target.with_name(f".{target.name}.sysid-old-{os.getpid()}")
    os.rename(target, previous)
    try:
        os.rename(staged, target)
    except BaseException:
        os.rename(previous, target)
        raise
    return previous


def _uninstall_file(target: Path, previous: Path | None) -> None:
    """Undo :func:`_install_file`: put the previous file back, or remove the new one."""
    with contextlib.suppress(OSError):
        if previous is None:
            target.unlink()
        else:
            os.replace(previous, target)


def _check_replaceable_file(path: Path, label: str) -> None:
    manifest = read_manifest(path.parent)
    entry = None if manifest is None else manifest["files"].get(path.name)
    if entry is None:
        raise OutputError(f"{label}: was not written by sysid (not in {path.parent / MANIFEST}); "
                          "--force replaces only sysid's own outputs: move it away or choose "
                          "another name")
    if file_digest(path) != entry["sha256"]:
        raise OutputError(f"{label}: changed since sysid wrote it; --force replaces only "
                          "sysid's unchanged outputs: move it away or choose another name")


def plan_file(targets: FileTargets, path: str | os.PathLike, *, force: bool,
              label: str, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """Check that ``path`` may receive an output file and lock it (added to ``targets``);
    raise :class:`~sysid.OutputError` (one line) otherwise. Refused: a folder, a symbolic
    link, a device or other non-regular file, an input of this run, an existing file without
    ``force``, and with ``force`` a file sysid did not write or that changed since."""
    path = Path(path)
    if path.name in ("", ".", ".."):
        raise OutputError(f"{label}: is a folder, not a file")
    _check_parent(path, label)
    for other, other_label, _ in targets.paths:
        if _resolved(path) == _resolved(other):
            raise OutputError(f"{label}: is the same file as {other_label.split(' ')[0]}")
    lock = _Lock(path, label)
    targets._locks.append(lock)
    try:
        with contextlib.suppress(OSError):
            for name in sorted(os.listdir(path.parent)):
                if name.startswith(f".{path.name}.sysid-old-") and not os.path.lexists(path):
                    os.rename(path.parent / name, path)  # a swap cut between its renames
                elif name.startswith((f".{path.name}.sysid-tmp-", f".{path.name}.sysid-old-")):
                    _remove(path.parent / name)
        if path.is_symlink():
            raise OutputError(f"{label}: is a symbolic link; sysid does not write through "
                              "links (give the file itself)")
        if path.is_dir():
            raise OutputError(f"{label}: is a folder, not a file")
        exists = os.path.lexists(path)
        if exists and not path.is_file():
            raise OutputError(f"{label}: exists and is not a regular file (a device, pipe or "
                              "socket); sysid never replaces one")
        for source in inputs:
            if exists and _resolved(path) == _resolved(Path(source)):
                raise OutputError(f"{label}: is an input of this command")
        if exists and not force:
            raise OutputError(f"{label}: file exists (pass --force to overwrite it)")
        if exists:
            _check_replaceable_file(path, label)
        _files_manifest(path.parent, label)
    except BaseException:
        targets.close()
        raise
    targets.paths.append((path, label, exists))
    return path
