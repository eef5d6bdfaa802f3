"""``summary.json`` and ``report.md`` of a run (SPEC §6).

``summary.json`` is strict JSON (no NaN literals: they become ``null``) in the contract's form
``{"experiment", "preset", "claims": [{"id", "statement", "statistic", "value", "threshold",
"holds"}], "wall_s", ...}``; ``report.md`` is its human-readable page, with the figures linked
relative to the output folder so that the folder can be moved or browsed on GitHub.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bumarl.analysis.stats import Claim
from bumarl.analysis.tables import atomic_open

SUMMARY_KEYS = ("experiment", "preset", "claims", "wall_s")
"""Keys every ``summary.json`` holds (``check_results.py``)."""


def _jsonable(x: Any) -> Any:
    """Plain JSON values: NumPy scalars/arrays unpacked, NaN and infinities as ``None``."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_summary(
    out_dir: str | os.PathLike[str],
    experiment: str,
    preset: str,
    claims: Iterable[Claim],
    wall_s: float,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``out_dir/summary.json`` atomically and return the dict written.

    ``extra`` adds experiment-specific entries (e.g. measured means) after the contract's keys;
    it may not override them.
    """
    extra = dict(extra or {})
    clash = sorted(set(extra) & set(SUMMARY_KEYS))
    if clash:
        raise ValueError(f"extra may not override contract keys {clash}")
    summary = _jsonable(
        {
            "experiment": experiment,
            "preset": preset,
            "claims": [c.to_dict() for c in claims],
            "wall_s": float(wall_s),
            **extra,
        }
    )
    with atomic_open(Path(out_dir) / "summary.json") as f:
        json.dump(summary, f, indent=2, allow_nan=False)
        f.write("\n")
    return summary


def _cell(x: Any) -> str:
    """A Markdown table cell: numbers to 4 significant digits, pipes escaped, one line."""
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x).replace("|", "\\|").replace("\n", " ")


def _value_cell(claim: dict[str, Any]) -> str:
    """The claim's value as :func:`_cell` shows it, with more digits where 4 would show a
    value that differs from its threshold as the threshold (p = 0.0499996 as 0.05, beside a
    "yes" that then reads as a contradiction)."""
    value, threshold = claim["value"], claim["threshold"]
    if not isinstance(value, float) or not isinstance(threshold, float) or value == threshold:
        return _cell(value)
    digits = next(d for d in range(4, 18) if f"{value:.{d}g}" != f"{threshold:.{d}g}")
    return f"{value:.{digits}g}"


def _wall_time(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "not recorded"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    clock = f"{hours} h {m:02d} min" if hours else f"{m} min {s:02d} s"
    return f"{seconds:.0f} s ({clock})"


def _link(fig: str | os.PathLike[str], out_dir: Path) -> str:
    """The figure's path relative to the report.

    Accepts paths relative to ``out_dir`` (``figures/x.png``), paths that start with
    ``out_dir`` as the figure functions return them, and absolute paths.
    """
    path = Path(fig)
    if path.is_absolute():
        return Path(os.path.relpath(path, out_dir.resolve())).as_posix()
    if path.is_relative_to(out_dir):
        return path.relative_to(out_dir).as_posix()
    return path.as_posix()


def write_report(
    out_dir: str | os.PathLike[str],
    title: str,
    summary: Mapping[str, Any],
    figures: Sequence[str | os.PathLike[str]],
    notes: str = "",
) -> Path:
    """Write ``out_dir/report.md`` from a summary dict (as returned by :func:`write_summary`).

    The page holds the title, experiment, preset and wall time, the claims as a table, the
    figures embedded as relative links and free-form Markdown ``notes``. Returns its path.
    """
    out = Path(out_dir)
    claims = list(summary["claims"])
    held = sum(bool(c["holds"]) for c in claims)
    lines = [
        f"# {title}",
        "",
        f"- experiment: `{summary['experiment']}`",
        f"- preset: `{summary['preset']}`",
        f"- wall time: {_wall_time(summary.get('wall_s'))}",
        "",
        "## Claims",
        "",
        f"{held} of {len(claims)} claims hold.",
        "",
        "| id | statement | statistic | value | threshold | holds |",
        "|---|---|---|---:|---:|:---:|",
    ]
    columns = ("id", "statement", "statistic", "value", "threshold", "holds")
    lines += [
        "| " + " | ".join(_value_cell(c) if k == "value" else _cell(c[k]) for k in columns) + " |"
        for c in claims
    ]
    if figures:
        lines += ["", "## Figures", ""]
        for fig in figures:
            link = _link(fig, out)
            lines += [f"![{Path(link).stem}]({link})", ""]
    if notes:
        lines += ["", "## Notes", "", notes.strip()]
    with atomic_open(out / "report.md") as f:
        f.write("\n".join(lines).rstrip("\n") + "\n")
    return out / "report.md"
