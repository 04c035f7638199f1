"""Opening training data for the ``train`` command, and the held-out split.

The trainer takes any torch Dataset of sample dicts (ARCHITECTURE.md "Internal interfaces");
files on disk are read by the simulator package's ``event3r_stream.sim.dataset.open_dataset(path,
labeled=...)``, the one place that knows the shard format.
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset, Subset

from ..errors import InputError


def open_dataset(path: str | Path, labeled: bool = True) -> Dataset:
    """The dataset at ``path`` (labeled pairs, or windows only for MBM pretraining)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "training data not found")
    try:
        from ..sim.dataset import open_dataset as open_sim_dataset
    except ImportError as exc:
        raise InputError(path, f"no dataset reader available (event3r_stream.sim.dataset: {exc})") from None
    return open_sim_dataset(path, labeled=labeled)


def holdout(dataset: Dataset, fraction: float) -> tuple[Dataset, Dataset | None]:
    """(train, validation): the last ``fraction`` of the samples held out (None when it is empty)."""
    n = len(dataset)
    k = int(round(n * fraction)) if fraction > 0 else 0
    if k == 0 or k >= n:
        return dataset, None
    return Subset(dataset, range(n - k)), Subset(dataset, range(n - k, n))
