"""Opening the ``train`` command's data: the simulator's pair datasets, train and held-out parts.

The trainer takes any torch Dataset of sample dicts (ARCHITECTURE.md "Internal interfaces");
files on disk (``make-dataset`` shard folders) are read by ``event3r_stream.sim.dataset.
PairDataset``, which holds out a fixed fraction of the sequences (by name) for validation and
augments the training part per sample.
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from ..errors import InputError


def open_datasets(path: str | Path, labeled: bool, val_path: str | Path | None = None,
                  holdout_fraction: float = 0.05, sequence_fraction: float = 1.0) -> tuple[Dataset, Dataset | None]:
    """(train, validation) from ``path`` (validation: ``val_path``, else the held-out sequences);
    the training part keeps ``sequence_fraction`` of its sequences."""
    try:
        from ..sim.dataset import PairDataset
    except ImportError as exc:
        raise InputError(path, f"no dataset reader available (event3r_stream.sim.dataset: {exc})") from None
    for p in (path, val_path):
        if p is not None and not Path(p).exists():
            raise InputError(p, "training data not found")
    if val_path is not None:
        train = PairDataset(path, labeled=labeled, augment=True, sequence_fraction=sequence_fraction)
        val = PairDataset(val_path, labeled=labeled, augment=False)
    else:
        train = PairDataset(path, labeled=labeled, augment=True, split="train", holdout_fraction=holdout_fraction,
                            sequence_fraction=sequence_fraction)
        val = PairDataset(path, labeled=labeled, augment=False, split="holdout", holdout_fraction=holdout_fraction)
    if len(train) == 0:
        raise InputError(path, "holds no training pairs")
    return train, (val if len(val) else None)
