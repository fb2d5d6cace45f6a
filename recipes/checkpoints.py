"""Checkpoints that are whole or absent, read back with an error naming the file, and a
``last.ckpt`` that is always the newest.

:class:`AtomicCheckpointIO` is the trainer's ``CheckpointIO`` (the command line's and the
study's): a checkpoint is written to a temporary file in its own folder, flushed and
``fsync``-ed, then renamed over the final name, so a full disk or a killed process leaves the
previous checkpoint as it was. Lightning's own writer stages the file in the system's
temporary folder and moves it, which across file systems is a copy that a full disk truncates
under the final name. Reading, a file that is not a Lightning checkpoint is refused by name.

:class:`CheckpointFolders` (a callback the command line adds) gives every ``ModelCheckpoint``
its folder as a real path, so a run resumed with the folder spelled another way (relative
against absolute, through a link) is recognised as the same run, and makes ``save_last``
overwrite ``last.ckpt`` instead of writing ``last-v1.ckpt`` beside it.

Example:
    >>> import torch
    >>> from tempfile import TemporaryDirectory
    >>> with TemporaryDirectory() as folder:
    ...     io = AtomicCheckpointIO()
    ...     io.save_checkpoint({"state_dict": {"w": torch.ones(2)}}, f"{folder}/last.ckpt")
    ...     io.load_checkpoint(f"{folder}/last.ckpt")["state_dict"]["w"]
    tensor([1., 1.])
"""

from __future__ import annotations

import errno
import os
import secrets
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.cloud_io import _is_local_file_protocol
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO

# OSErrors of reaching a file (they name it already); any other failure to read one is a file
# that is not a checkpoint.
_ACCESS_ERRORS = (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0] if text else '(no message)'}"


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the OS allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into ``.<name>.<pid>.<random>.tmp`` in the checkpoint's folder, flush,
    ``os.fsync``, ``os.replace`` onto the final name; on any failure the temporary is removed and
    the error names the checkpoint. Remote (fsspec) paths keep Lightning's writer."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None or not _is_local_file_protocol(path):
            return super().save_checkpoint(checkpoint, path, storage_options=storage_options)
        final = Path(os.fspath(path)).expanduser()
        final.parent.mkdir(parents=True, exist_ok=True)
        temporary = final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            # O_EXCL: never another's file; the mode is the umask's, like any file the run writes.
            fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as file:
                torch.save(checkpoint, file)
                file.flush()
                os.fsync(file.fileno())
            os.replace(temporary, final)
        except BaseException as err:
            try:
                os.unlink(temporary)
            except OSError:
                pass
            if isinstance(err, OSError):  # named by the checkpoint, not the temporary (the errno keeps the kind)
                raise OSError(err.errno or errno.EIO, f"{err.strerror or err}; the checkpoint was not written "
                              "(an earlier one of that name is kept)", str(final)) from err
            raise
        _fsync_folder(final.parent)

    def load_checkpoint(self, path, map_location: Any = lambda storage, loc: storage,
                        weights_only: bool | None = None) -> dict[str, Any]:
        try:
            checkpoint = super().load_checkpoint(path, map_location=map_location, weights_only=weights_only)
        except _ACCESS_ERRORS:
            raise
        except Exception as err:  # a truncated file, another format, text: torch's messages do not name it
            raise ValueError(f"checkpoint {os.fspath(path)!r} is not a readable checkpoint ({_first_line(err)}); "
                             "it is truncated or not a file Lightning wrote") from err
        if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
            found = f"keys {sorted(map(str, checkpoint))[:5]}" if isinstance(checkpoint, dict) else type(checkpoint).__name__
            raise ValueError(f"checkpoint {os.fspath(path)!r} is not a Lightning checkpoint: it holds {found}, "
                             "expected a 'state_dict' beside the trainer's state (a file `kalmanbench fit` wrote)")
        return checkpoint


class CheckpointFolders(Callback):
    """Every ``ModelCheckpoint``'s folder resolved to a real path before it is used, and its
    ``last.ckpt`` overwritten by the run that writes there.

    Lightning compares a resumed checkpoint's folder with the callback's as strings: a folder
    spelled another way is taken for another run, the checkpoint's ``last_model_path`` is
    dropped, and ``save_last`` writes ``last-v1.ckpt`` (then ``last-v2.ckpt``) while
    ``last.ckpt`` keeps the first run's weights. Runs before ``ModelCheckpoint``'s own ``setup``
    (Lightning orders checkpoint callbacks last).
    """

    def setup(self, trainer, pl_module, stage: str) -> None:
        for callback in trainer.checkpoint_callbacks:
            if not isinstance(callback, ModelCheckpoint):
                continue
            dirpath = callback.dirpath
            if dirpath is None:  # resolved from the logger or default_root_dir, as Lightning does
                dirpath = trainer.strategy.broadcast(callback._ModelCheckpoint__resolve_ckpt_dir(trainer))
            if dirpath is not None and _is_local_file_protocol(dirpath):
                callback.dirpath = os.path.realpath(os.path.expanduser(dirpath))

    def on_train_start(self, trainer, pl_module) -> None:
        """After a resume restored the callbacks: a ``last.ckpt`` already in the folder (of a
        checkpoint written elsewhere or before this fix, or of an earlier run) is the one to
        overwrite, not to keep beside a ``last-v1.ckpt``."""
        for callback in trainer.checkpoint_callbacks:
            if (not isinstance(callback, ModelCheckpoint) or not callback.save_last or callback.dirpath is None
                    or "{" in callback.CHECKPOINT_NAME_LAST):
                continue
            last = callback.format_checkpoint_name({}, callback.CHECKPOINT_NAME_LAST)
            if callback.last_model_path != last and callback.file_exists(last, trainer):
                callback.last_model_path = last
