"""Checkpoint files opened without running code from them.

A ``.ckpt`` is a pickle: fully unpickling a crafted file runs whatever it names (``os.system``,
``open``, ...). Every checkpoint read of the package goes through this module, which loads with
PyTorch's weights-only unpickler (``torch.load(weights_only=True)``, see
https://pytorch.org/docs/stable/notes/serialization.html#weights-only): tensors, numbers, strings
and plain containers only. A checkpoint written by ``dvlo4d fit`` holds nothing else (the config
is stored as plain dicts; Lightning's loop, callback and optimizer states are plain containers),
so no extra type is allowlisted. A file that needs more is refused with an
:class:`UntrustedCheckpointError` naming what it would import and the explicit opt-in of the
entry point that read it (``--trust-checkpoint``, ``trust_checkpoint=True``,
``run.trust_checkpoint=true``), which loads it with full unpickling.

Lightning's own loads (``trainer.fit(ckpt_path=...)``, ``load_from_checkpoint``) follow after
:func:`require_checkpoint` and get ``weights_only=not trust``.
"""
from __future__ import annotations

import os
import pickle
import re
from pathlib import Path
from typing import Any

import torch
from torch.serialization import get_unsafe_globals_in_checkpoint

from dvlo4d.errors import DataFormatError

_GLOBAL_IN_MESSAGE = re.compile(r"GLOBAL ([\w.]+)")


class UntrustedCheckpointError(DataFormatError):
    """A checkpoint that holds more than tensors and plain containers: loading it fully would
    run code named in the file, so it was refused."""

    def __init__(self, path: str | os.PathLike, needs: list[str], opt_in: str):
        self.needs, self.opt_in = needs, opt_in
        super().__init__(path, f"refused: this checkpoint needs {', '.join(needs)}, which a checkpoint of "
                               f"`dvlo4d fit` never holds; loading it would run code from the file. Only if "
                               f"you trust where it came from, load it anyway with {opt_in}")


def unsafe_globals(path: str | os.PathLike) -> list[str]:
    """What the checkpoint's pickle imports beyond the weights-only allowlist, read without
    unpickling (sorted; [] for a plain checkpoint, or a file that is not a zip checkpoint:
    the weights-only load judges that one)."""
    try:
        return sorted(get_unsafe_globals_in_checkpoint(os.fspath(path)))
    except Exception:  # not a torch.save zip archive (legacy format, damaged): torch.load decides
        return []


def refuse_untrusted(path: str | os.PathLike, opt_in: str) -> None:
    """Raise :class:`UntrustedCheckpointError` if ``path`` needs more than the allowlist."""
    needs = unsafe_globals(path)
    if needs:
        raise UntrustedCheckpointError(path, needs, opt_in)


def load_checkpoint(path: str | os.PathLike, opt_in: str, trust: bool = False,
                    map_location: Any = "cpu", mmap: bool = False) -> Any:
    """``torch.load`` of a checkpoint: weights-only, or (``trust``) full unpickling.

    ``opt_in`` is how the caller's user trusts a file (named in the refusal). Errors other
    than a refusal (a truncated or empty file) propagate as ``torch.load`` raises them."""
    if trust:
        return torch.load(path, map_location=map_location, weights_only=False, mmap=mmap)
    refuse_untrusted(path, opt_in)
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as exc:  # a legacy-format file the zip scan could not read
        found = _GLOBAL_IN_MESSAGE.search(str(exc))
        if found is None:
            raise
        raise UntrustedCheckpointError(path, [found.group(1)], opt_in) from None


def checkpoint_problem(path: Path, opt_in: str, trust: bool = False) -> str | None:
    """None if ``path`` loads as a training checkpoint, else what is wrong with it (memory-mapped
    load: the tensors are not read). A checkpoint that needs trust is not "damaged": it raises
    :class:`UntrustedCheckpointError` instead of being passed over."""
    try:
        if path.stat().st_size == 0:
            return "empty file (0 bytes)"
        ckpt = load_checkpoint(path, opt_in, trust, mmap=True)
    except UntrustedCheckpointError:
        raise
    except Exception as exc:  # zip, EOF, unpickling errors come in many types
        return f"unreadable checkpoint, probably truncated ({type(exc).__name__}: {exc})"
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "loops" not in ckpt:
        return "not a training checkpoint (no state_dict / loop state)"
    return None


def require_checkpoint(path: Path, opt_in: str, trust: bool = False, what: str = "") -> Path:
    """``path`` if it is a loadable checkpoint, else a :class:`DataFormatError` naming it
    (``what`` prefixes the "not found" message, e.g. the config key that named the file)."""
    if not path.is_file():
        raise DataFormatError(path, f"{what}checkpoint not found")
    problem = checkpoint_problem(path, opt_in, trust)
    if problem:
        raise DataFormatError(path, problem)
    return path
