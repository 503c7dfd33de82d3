"""Report helpers shared by the studies: cells aggregated over seeds by a :class:`Key`, markdown
rows, CSV lines and PNG plots."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np


class Series(NamedTuple):
    """The cells of one curve: a method's returns against the noise level of one mode."""

    task: str
    method: str
    normalization: str
    sigma: float | None
    mode: str  # the ``obs_mode`` / ``act_mode`` of ``evaluate_under_noise``

    def at(self, level: float) -> Key:
        return Key(*self, level)


class Key(NamedTuple):
    """One aggregated entry: a series at one noise level (the CSV's key columns)."""

    task: str
    method: str
    normalization: str
    sigma: float | None
    mode: str
    level: float

    @property
    def series(self) -> Series:
        return Series(self.task, self.method, self.normalization, self.sigma, self.mode)


class Entry(NamedTuple):
    """One key aggregated over seeds (returns in the env's reward units)."""

    mean_return: float  # mean over seeds of each cell's mean episode return
    std_seeds: float  # std over seeds of the same; nan with one seed
    sem_episodes: float  # mean over seeds of the episode SEM of the return
    success_final: float  # mean over seeds of the final-step success rate
    success_any: float  # mean over seeds of the any-step success rate
    n_seeds: int

    @property
    def sem(self) -> float:
        """SEM of the mean return over seeds (the episode SEM with one seed)."""
        if self.n_seeds > 1:
            return self.std_seeds / float(np.sqrt(self.n_seeds - 1))  # std_seeds is ddof=0
        return self.sem_episodes


Table = Mapping[Key, Entry]


def rows_by_key(cells: Iterable[Mapping[str, Any]]) -> dict[Key, list[Mapping[str, Any]]]:
    """Key -> the rows of every seed at it, from stored ``cells`` (each: ``cell``, a
    :class:`~benchmarks.common.Cell` as a dict, and ``evaluations``, mode -> rows of
    ``evaluate_under_noise`` as dicts)."""
    groups: dict[Key, list[Mapping[str, Any]]] = {}
    for cell in cells:
        c = cell["cell"]
        for mode, rows in cell["evaluations"].items():
            series = Series(c["task"], c["method"], c["normalization"], c["sigma"], mode)
            for row in rows:
                groups.setdefault(series.at(row["level"]), []).append(row)
    return groups


def aggregate(cells: Iterable[Mapping[str, Any]]) -> dict[Key, Entry]:
    """Key -> Entry over the seeds of stored ``cells`` (:func:`rows_by_key`)."""
    table = {}
    for key, group in rows_by_key(cells).items():
        returns = np.array([r["mean_return"] for r in group])
        table[key] = Entry(
            mean_return=float(returns.mean()),
            std_seeds=float(returns.std()) if len(group) > 1 else float("nan"),
            sem_episodes=float(np.mean([r["sem_return"] for r in group])),
            success_final=float(np.mean([r["success_final"] for r in group])),
            success_any=float(np.mean([r["success_any"] for r in group])),
            n_seeds=len(group),
        )
    return table


def mean_at(table: Table, series: Series, level: float) -> float | None:
    """The mean return of ``series`` at ``level``; None when no cell has it."""
    entry = table.get(series.at(level))
    return None if entry is None else entry.mean_return


def fmt_entry(entry: Entry | None) -> str:
    """``mean ± spread (final-step success; n=seeds)``, the spread being the std over seeds, or
    the episode SEM with one seed; ``–`` for a missing entry."""
    if entry is None:
        return "–"
    spread = entry.std_seeds if entry.n_seeds > 1 else entry.sem_episodes
    return f"{entry.mean_return:.0f} ± {spread:.0f} ({entry.success_final:.2f}; n={entry.n_seeds})"


def fmt_return(row: Any) -> str:
    """``mean return (final-step success)`` of one ``evaluate_under_noise`` row."""
    return f"{row.mean_return:.0f} ({row.success_final:.2f})"


def md_row(*cells: str) -> str:
    """One markdown table row."""
    return "| " + " | ".join(cells) + " |"


def md_head(*columns: str) -> list[str]:
    """A markdown table's header row and rule."""
    return [md_row(*columns), "|" + "---|" * len(columns)]


def labels(values: Iterable[float]) -> list[str]:
    """Noise levels (or other numbers) as column labels, ``:g``-formatted."""
    return [f"{value:g}" for value in values]


def series_row(label: str, table: Table, series: Series, levels: Iterable[float]) -> str:
    """A markdown row: ``label``, then the formatted entry of ``series`` at each level."""
    return md_row(label, *(fmt_entry(table.get(series.at(level))) for level in levels))


def csv_lines(table: Table) -> list[str]:
    """Header and one line per key, sorted by the keys' string forms; key fields as ``str``,
    entry fields as ``:.6g``."""
    lines = [",".join(Key._fields + Entry._fields)]
    for key, entry in sorted(table.items(), key=lambda kv: tuple(str(x) for x in kv[0])):
        lines.append(",".join([*(str(x) for x in key), *(f"{v:.6g}" for v in entry)]))
    return lines


class Curve(NamedTuple):
    """One line of a plot: points ``(x, y)`` with error bars ``err`` (same length)."""

    label: str
    linestyle: str
    x: Sequence[float]
    y: Sequence[float]
    err: Sequence[float]


def series_curve(table: Table, series: Series, label: str, linestyle: str) -> Curve | None:
    """Mean return ± std over seeds of ``series`` by level (level 0 drawn at 1e-5 on a log
    axis); None when no cell has it."""
    points = {k.level: v for k, v in table.items() if k.series == series}
    if not points:
        return None
    levels = sorted(points)
    entries = [points[level] for level in levels]
    return Curve(
        label,
        linestyle,
        [max(level, 1e-5) for level in levels],
        [e.mean_return for e in entries],
        [0 if np.isnan(e.std_seeds) else e.std_seeds for e in entries],
    )


def notes_lines(path: Path) -> list[str]:
    """The hand-written findings in ``path`` (markdown, headed ``##``) and a line naming their
    file, for a generated report to include; none when the file does not exist."""
    if not path.exists():
        return []
    return [path.read_text().strip(), "", f"(Findings: `{path.name}`.)", ""]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the file-only Agg backend, or None without matplotlib (the
    reports then skip their figures)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def plot_curves(path: Path, curves: Sequence[Curve], title: str, xlabel: str, ylabel: str) -> None:
    """A 6 x 3.5 in, 110 dpi PNG of ``curves`` on a log x axis; nothing without matplotlib."""
    plt = pyplot()
    if plt is None:
        return
    figure, axis = plt.subplots(figsize=(6, 3.5))
    for curve in curves:
        axis.errorbar(
            curve.x,
            curve.y,
            yerr=curve.err,
            linestyle=curve.linestyle,
            marker="o",
            capsize=2,
            label=curve.label,
        )
    axis.set_xscale("log")
    axis.set_xlabel(xlabel)
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
