"""Writing outputs without ever losing user data: atomic files and folders, ownership checks.

Every file or folder the CLI and :meth:`geo_relight.scene.Scene.save` write
goes through here. The rules (README, "What happens when"):

* An output **folder** (a scene bundle, a demo folder, a synthetic scene) is
  built under a temporary name next to its target and then swapped in. It may
  replace only a folder that the tool itself wrote, recognised by a marker
  file (``scene.json`` for a bundle), or an empty folder. Anything else (a
  file, a folder holding anything else) is refused with
  :class:`OutputExistsError` and nothing is touched.
* The swap is atomic: Linux ``renameat2(RENAME_EXCHANGE)`` exchanges the new
  folder with the old one in one step, so a reader sees the old bundle until
  the new one is complete, then the new one; the old one is deleted after.
  Two writers onto one target are serialised by an ``flock`` on the parent
  folder: the result is one complete bundle, never a mix.
* An output **file** is written under a temporary name in its folder and
  renamed onto the target. An existing file is replaced only with
  ``overwrite=True`` (CLI ``--overwrite``); without it the final step is a
  hard link, which fails atomically if the target appeared meanwhile.
* Outputs get the user's umask (``mkdtemp``/``mkstemp`` create them private).
* Error messages name the user's path, never the temporary one.
* SIGINT and SIGTERM during the swap are deferred until it is done
  (:func:`critical`); elsewhere they raise :class:`KeyboardInterrupt`, and the
  temporary folder or file is removed on the way out.

Why by hand: the standard library has atomic ``os.replace`` for files but no
atomic exchange of non-empty folders, and no ownership rule for outputs.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "OutputExistsError",
    "TEMP_TAG",
    "user_umask",
    "check_output_dir",
    "check_output_file",
    "atomic_dir",
    "atomic_file",
    "critical",
    "install_signal_handlers",
    "restore_signal_handlers",
]

#: Part of every temporary name this module makes (``.<name>.geo_relight-tmp-XXXX``), so leftovers are recognisable.
TEMP_TAG = ".geo_relight-tmp-"


class OutputExistsError(ValueError):
    """The output path holds something the tool did not write (or a file, without ``overwrite``)."""


def user_umask() -> int:
    """The process umask, read without changing it where the system allows (Linux ``/proc``)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)  # not thread-safe, but only reached off Linux
    os.umask(old)
    return old


def _is_empty_dir(p: Path) -> bool:
    try:
        return p.is_dir() and not p.is_symlink() and not any(p.iterdir())
    except OSError:
        return False


def check_output_dir(target, is_ours: Callable[[Path], bool], what: str = "geo_relight output folder") -> Path:
    """Raise :class:`OutputExistsError` unless ``target`` is absent, an empty folder, or one of ours.

    Parameters
    ----------
    target : path-like
    is_ours : callable
        ``is_ours(path) -> bool`` recognises a folder the tool wrote (e.g. a
        bundle by its ``scene.json``).
    what : str
        Name of the kind of folder, for the message.

    Returns
    -------
    target : Path
        As given (not resolved), for messages.
    """
    t = Path(target)
    if not os.path.lexists(t):
        return t
    if t.is_symlink() or not t.is_dir():
        raise OutputExistsError(f"{t} exists and is not a folder; refusing to replace it (choose another --out)")
    if _is_empty_dir(t) or is_ours(t):
        return t
    raise OutputExistsError(
        f"{t} exists and is not a {what}; refusing to replace what is in it (choose another --out, or empty it)"
    )


def check_output_file(target, *, overwrite: bool = False) -> Path:
    """Raise :class:`OutputExistsError` if ``target`` exists (unless ``overwrite``) or is a folder."""
    t = Path(target)
    if t.is_dir():
        raise OutputExistsError(f"{t} is a folder; give a file name for the output")
    if os.path.lexists(t) and not overwrite:
        raise OutputExistsError(f"{t} exists; pass --overwrite to replace it")
    return t


# --- signals ----------------------------------------------------------------------------------

_STATE = threading.local()
_PENDING: list[int] = []


@contextlib.contextmanager
def critical():
    """Defer SIGINT / SIGTERM (handled by :func:`install_signal_handlers`) until the block is done."""
    depth = getattr(_STATE, "depth", 0)
    _STATE.depth = depth + 1
    try:
        yield
    finally:
        _STATE.depth = depth
        if depth == 0 and _PENDING and threading.current_thread() is threading.main_thread():
            _PENDING.clear()
            raise KeyboardInterrupt


def _handler(signum, frame):
    if getattr(_STATE, "depth", 0) > 0:
        _PENDING.append(signum)
        return
    raise KeyboardInterrupt


def install_signal_handlers() -> dict:
    """Make SIGTERM behave like SIGINT (a :class:`KeyboardInterrupt`, so cleanup runs), deferred in :func:`critical`.

    Call from the main thread of a command-line program only. Returns the
    previous handlers, for :func:`restore_signal_handlers`.
    """
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, _handler)
    return old


def restore_signal_handlers(old: dict) -> None:
    """Put back the handlers :func:`install_signal_handlers` replaced."""
    for sig, h in old.items():
        signal.signal(sig, h)


# --- folders ----------------------------------------------------------------------------------

_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2``); False where the system cannot."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def _locked(folder: Path):
    """An exclusive ``flock`` on a folder (serialises writers of one target; no lock file left behind)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _public(path: Path, mode: int) -> None:
    os.chmod(path, mode & ~user_umask())


def _user_message(exc: BaseException, tmp: Path, target: Path):
    """The same exception with the temporary path replaced by the user's in its message."""
    msg = str(exc).replace(str(tmp), str(target)).replace(tmp.name, target.name)
    if isinstance(exc, OSError) and exc.errno is not None:
        return type(exc)(exc.errno, (exc.strerror or msg).replace(str(tmp), str(target)), str(target))
    try:
        return type(exc)(msg)
    except Exception:  # noqa: BLE001 - an exception type with another constructor
        return ValueError(msg)


def atomic_dir(target, build: Callable[[Path], None], *, is_ours: Callable[[Path], bool],
               what: str = "geo_relight output folder") -> Path:
    """Build a folder under a temporary name, then swap it in for ``target`` atomically.

    Parameters
    ----------
    target : path-like
        The folder to write. It may exist only as an empty folder or as one
        ``is_ours`` recognises; it is checked before ``build`` runs and again,
        under a lock, before the swap.
    build : callable
        ``build(tmp_dir)`` writes the folder's content into ``tmp_dir``.
    is_ours : callable
        Recognises a folder the tool wrote.
    what : str
        Kind of folder, for messages.

    Returns
    -------
    target : Path
        Resolved.
    """
    target = Path(target)
    check_output_dir(target, is_ours, what)
    target = target.absolute()
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}{TEMP_TAG}", dir=parent))
    try:
        try:
            _public(tmp, 0o777)
            build(tmp)
        except (ValueError, OSError) as exc:
            raise _user_message(exc, tmp, target) from None
        with critical(), _locked(parent):
            check_output_dir(target, is_ours, what)  # again: someone may have written it meanwhile
            if os.path.lexists(target) and not _is_empty_dir(target):
                if not _exchange(tmp, target):
                    old = Path(tempfile.mkdtemp(prefix=f".{target.name}{TEMP_TAG}old-", dir=parent))
                    os.rename(target, old / "bundle")
                    os.rename(tmp, target)
                    tmp = old
            else:
                os.rename(tmp, target)  # replaces an empty folder, or creates the target
                return target
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(tmp, ignore_errors=True)  # tmp now holds the old folder
    return target


def atomic_file(target, write: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Write a file under a temporary name in its folder, then move it onto ``target``.

    Parameters
    ----------
    target : path-like
    write : callable
        ``write(tmp_path)`` writes the file; ``tmp_path`` has ``target``'s
        extension, so writers that dispatch on it see the right one.
    overwrite : bool
        Replace an existing ``target`` (else :class:`OutputExistsError`, checked
        before ``write`` and, atomically, at the end).

    Returns
    -------
    target : Path
    """
    target = Path(target)
    check_output_file(target, overwrite=overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{target.stem}{TEMP_TAG}", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        try:
            write(tmp)
            _public(tmp, 0o666)
        except (ValueError, OSError) as exc:
            raise _user_message(exc, tmp, target) from None
        with critical():
            if overwrite:
                os.replace(tmp, target)
            else:
                try:
                    os.link(tmp, target)  # fails atomically if the target appeared meanwhile
                except FileExistsError:
                    raise OutputExistsError(f"{target} exists; pass --overwrite to replace it") from None
                except OSError:  # a file system without hard links
                    if os.path.lexists(target):
                        raise OutputExistsError(f"{target} exists; pass --overwrite to replace it") from None
                    os.replace(tmp, target)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return target
