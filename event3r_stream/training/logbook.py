"""Training logs: a CSV file written row by row (valid after an interruption) and its plot."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from ..io.files import atomic_path

COLUMNS = [
    "step", "epoch", "elapsed_s", "lr", "loss", "conf_loss", "regr", "silog", "corr", "mbm", "contrastive",
    "consistency", "grad_norm", "val_loss", "val_regr", "val_mbm", "val_contrastive", "val_consistency",
    "val_absrel", "val_absrel_const",
]


class CsvLog:
    """Appends rows to a CSV file with the columns :data:`COLUMNS` (an existing file keeps its own)."""

    def __init__(self, path: str | Path, after_step: int | None = None):
        """``after_step``: a resumed run's step; rows logged past it (work lost when the run was
        interrupted after its last checkpoint) are dropped so the steps stay increasing."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file() and self.path.stat().st_size:
            with open(self.path, newline="") as fh:
                rows = list(csv.reader(fh))
            self.columns = rows[0]
            if after_step is not None:
                self._keep_until(rows, after_step)
        else:
            self.columns = list(COLUMNS)
            with open(self.path, "w", newline="") as fh:
                csv.writer(fh).writerow(self.columns)

    def _keep_until(self, rows: list[list[str]], step: int) -> None:
        col = self.columns.index("step")
        kept = [rows[0]] + [r for r in rows[1:] if r and int(float(r[col])) <= step]
        if len(kept) < len(rows):
            with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as fh:
                csv.writer(fh).writerows(kept)

    def write(self, row: dict[str, Any]) -> None:
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([_fmt(row.get(c)) for c in self.columns])


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_log(path: str | Path) -> dict[str, list[float]]:
    """Columns of a CSV log as float lists (NaN where a row has no value)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols = rows[0].keys() if rows else []
    return {c: [float(r[c]) if r[c] not in ("", None) else math.nan for r in rows] for c in cols}


def plot_curves(log_path: str | Path, png_path: str | Path, title: str = "") -> None:
    """Loss terms against steps (log scale) and validation AbsRel against the constant depth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = read_log(log_path)
    if not data.get("step"):
        return
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    steps = data["step"]
    for key in ("loss", "regr", "mbm", "contrastive", "consistency", "val_loss"):
        pts = [(s, v) for s, v in zip(steps, data.get(key, [])) if math.isfinite(v) and v > 0]
        if pts:
            ax1.plot(*zip(*pts), label=key, marker="o" if key.startswith("val") else None, ms=3)
    ax1.set_xlabel("step")
    ax1.set_title("training loss")
    if ax1.lines:
        ax1.set_yscale("log")
        ax1.legend(fontsize=8)
    for key, style in (("val_absrel", "o-"), ("val_absrel_const", "s--")):
        pts = [(s, v) for s, v in zip(steps, data.get(key, [])) if math.isfinite(v)]
        if pts:
            ax2.plot(*zip(*pts), style, label={"val_absrel": "model", "val_absrel_const": "constant depth"}[key], ms=3)
    ax2.set_xlabel("step")
    ax2.set_title("validation depth AbsRel (median-scaled)")
    if ax2.lines:
        ax2.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(png_path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
