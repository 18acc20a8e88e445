"""Targeted filters for known, harmless framework noise (installed by :func:`dvlo4d.training.train.build_trainer`).

Each filter matches one message from one framework module, so every other warning still shows:

* Lightning's "Tip: ... litlogger" advert, logged at every Trainer construction;
* ``lightning.pytorch.utilities._pytree`` building a ``LeafSpec``, which torch >= 2.10 deprecates
  (Lightning's own code, nothing a user can change);
* "Your `IterableDataset` has `__len__` defined": the project's clip datasets split their clips
  by rank and worker themselves (:mod:`dvlo4d.data.datasets`), so ``__len__`` is exact.

(The "`weights_only` was not set" line is fixed where it arose: ``LastCheckpoint`` passes it.)
"""

from __future__ import annotations

import logging
import warnings


class _DropLitLoggerTip(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "litlogger" not in str(record.msg)


_TIP_FILTER = _DropLitLoggerTip()


def silence_known_noise() -> None:
    """Install the filters (idempotent: ``warnings`` drops a duplicate filter, ``logging`` too)."""
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_TIP_FILTER)
    warnings.filterwarnings(
        "ignore", message=r".*isinstance\(treespec, LeafSpec\)", module=r"lightning\.pytorch\.utilities\._pytree"
    )
    warnings.filterwarnings(
        "ignore", message=r"Your `IterableDataset` has `__len__` defined", module=r"lightning\.pytorch\.utilities\.data"
    )
