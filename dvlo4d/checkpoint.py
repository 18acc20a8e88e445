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

Lightning's own load (``trainer.fit(ckpt_path=...)``) follows after :func:`require_checkpoint`
and gets ``weights_only=not trust``. :func:`load_trained` is the one place that builds a trained
network from a checkpoint (for evaluation, the online API, the demo), below both
:mod:`dvlo4d.training` and :mod:`dvlo4d.evaluation`.
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch.serialization import get_unsafe_globals_in_checkpoint

from dvlo4d.errors import DataFormatError

if TYPE_CHECKING:
    from dvlo4d.model.predict import TrainedNetwork

_GLOBAL_IN_MESSAGE = re.compile(r"GLOBAL ([\w.]+)")


class UntrustedCheckpointError(DataFormatError):
    """A checkpoint that holds more than tensors and plain containers: loading it fully would
    run code named in the file, so it was refused."""

    def __init__(self, path: str | os.PathLike, needs: list[str], opt_in: str):
        self.needs, self.opt_in = needs, opt_in
        super().__init__(
            path,
            f"refused: this checkpoint needs {', '.join(needs)}, which a checkpoint of "
            f"`dvlo4d fit` never holds; loading it would run code from the file. Only if "
            f"you trust where it came from, load it anyway with {opt_in}",
        )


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


def load_checkpoint(
    path: str | os.PathLike, opt_in: str, trust: bool = False, map_location: Any = "cpu", mmap: bool = False
) -> Any:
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
    if path.is_dir():
        return "a folder, not a checkpoint file"
    is_zip = False
    try:
        if path.stat().st_size == 0:
            return "empty file (0 bytes)"
        with path.open("rb") as f:
            head = f.read(2)
        is_zip = zipfile.is_zipfile(path)
        if head == b"PK" and not is_zip:
            return "truncated checkpoint (a zip archive without its end: the write was cut short, e.g. by a full disk)"
        # torch.save's zip format loads memory-mapped; a legacy (non-zip) file cannot, and loads whole
        ckpt = load_checkpoint(path, opt_in, trust, mmap=is_zip)
    except UntrustedCheckpointError:
        raise
    except Exception as exc:  # zip, EOF, unpickling errors come in many types
        kind = (
            "damaged checkpoint" if is_zip else "unreadable file (neither torch.save's zip format nor its legacy one)"
        )
        return f"{kind} ({type(exc).__name__}: {exc})"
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


def load_trained(
    path: str | os.PathLike, device: str | torch.device = "cpu", trust: bool = False, opt_in: str = "--trust-checkpoint"
) -> TrainedNetwork:
    """The network of a ``dvlo4d fit`` checkpoint with the config it was trained with, in eval
    mode on ``device``; a missing or damaged file is a :class:`DataFormatError` naming it, one
    that needs full unpickling is refused naming ``opt_in`` unless ``trust``."""
    from dvlo4d.config import from_dict
    from dvlo4d.model.network import DVLO4D
    from dvlo4d.model.predict import TrainedNetwork

    path = require_checkpoint(Path(path), opt_in, trust)
    ckpt = load_checkpoint(path, opt_in, trust, map_location=device)
    stored = ckpt.get("hyper_parameters", {}).get("config")
    if not isinstance(stored, dict):
        raise DataFormatError(
            path, "checkpoint holds no training config (hyper_parameters.config): not written by dvlo4d fit"
        )
    cfg = from_dict(stored)
    net = DVLO4D(cfg.model)
    prefix = "net."
    net.load_state_dict({k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)})
    return TrainedNetwork(cfg, net.to(device).eval())
