r"""Run the rows of a paper table and print ours next to the paper's numbers.

  python -m experiments.sweep --table experiments/configs/table_ablation.py \
      --workdir runs/table_ablation --set data.root=/data/nuscenes
  python -m experiments.sweep --table experiments/configs/table_frames.py \
      --options synthetic --set train.steps=1200 --workdir runs/frames_synthetic

A table file (experiments/configs/table_*.py) names its ROWS, the paper's numbers
(PAPER) and `get_config("ROW,OPTIONS")`. Each row trains and evaluates in WORKDIR/ROW
(`bevjax.loop.train_and_evaluate`: an interrupted row resumes from its last
checkpoint; a finished row, one with eval_<steps>.json, is read back, not rerun).
After every row WORKDIR/table.md and table.json are rewritten (atomically) with the
rows done so far; rows still to run are marked pending, so a partial table never looks
complete.
"""

from __future__ import annotations

import importlib.util
import json
import os
from collections.abc import Callable, Mapping, Sequence
from types import ModuleType
from typing import Any

import ml_collections
from absl import app, flags

from bevjax import constants, loop
from bevjax import evaluate as evaluate_lib
from bevjax.config import apply_overrides, parse_overrides

_TABLE = flags.DEFINE_string("table", None, "Table config file (experiments/configs/table_*.py).")
_ROWS = flags.DEFINE_list("rows", None, "Rows to run (default: all of the table's).")
_OPTIONS = flags.DEFINE_list("options", [], "Options for every row, e.g. synthetic or tiny.")
_SET = flags.DEFINE_multi_string("set", [], "KEY=VALUE config override for every row.")
_WORKDIR = flags.DEFINE_string("workdir", None, "One run directory per row goes here.")


def load_table(path: str) -> ModuleType:
    """The table module at `path`, checked for ROWS, PAPER and get_config."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"table config {path} does not exist")
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    missing = [name for name in ("ROWS", "PAPER", "get_config") if not hasattr(module, name)]
    if missing:
        raise ValueError(f"{path} is not a table config: it lacks {missing}")
    return module


def row_config(
    table: ModuleType, row: str, options: Sequence[str], overrides: Mapping[str, Any]
) -> ml_collections.ConfigDict:
    config = table.get_config(",".join([row, *options]))
    apply_overrides(config, overrides)
    return config


def finished_eval(config: ml_collections.ConfigDict, rundir: str) -> dict[str, float] | None:
    """The summary of a row's final evaluation when it exists (the row is done)."""
    path = os.path.join(rundir, f"eval_{int(config.train.steps)}.json")
    if not os.path.isfile(path):
        return None
    loop.check_run_config(config, rundir)  # a finished row of another config is not reused
    with open(path) as f:
        return evaluate_lib.summary(json.load(f))


def markdown(table: ModuleType, results: Mapping[str, Mapping[str, float]], rows) -> str:
    """Ours next to the paper's for the metrics the paper reports (+ NDS, mAP)."""
    paper_keys = {k for numbers in table.PAPER.values() for k in numbers}
    keys = [k for k in constants.METRIC_KEYS if k in paper_keys | {"NDS", "mAP"}]
    caption = getattr(table, "CAPTION", table.__name__)
    done = sum(row in results for row in rows)
    lines = [
        f"{caption} ({done} of {len(rows)} rows done)",
        "",
        "| row | " + " | ".join(f"{k} | {k} (paper)" for k in keys) + " |",
        "|---|" + "---|---|" * len(keys),
    ]
    for row in rows:
        ours, paper = results.get(row), table.PAPER.get(row, {})
        cells = []
        for k in keys:
            cells.append("pending" if ours is None else f"{ours[k]:.3f}")
            cells.append(f"{paper[k]:.3f}" if k in paper else "-")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_sweep(
    table: ModuleType,
    workdir: str,
    rows: Sequence[str] | None = None,
    options: Sequence[str] = (),
    overrides: Mapping[str, Any] | None = None,
    train_fn: Callable[[ml_collections.ConfigDict, str], dict] | None = None,
) -> dict[str, dict[str, float]]:
    """Train and evaluate each row (skipping finished ones); returns {row: summary}."""
    rows = list(rows or table.ROWS)
    unknown = [row for row in rows if row not in table.ROWS]
    if unknown:
        raise ValueError(f"rows {unknown} are not in the table (rows: {list(table.ROWS)})")
    train_fn = train_fn or loop.train_and_evaluate
    configs = {row: row_config(table, row, options, overrides or {}) for row in rows}
    os.makedirs(workdir, exist_ok=True)
    results: dict[str, dict[str, float]] = {}
    for row in rows:
        rundir = os.path.join(workdir, row)
        results[row] = finished_eval(configs[row], rundir) or train_fn(configs[row], rundir)["eval"]
        evaluate_lib.write_atomically(
            os.path.join(workdir, "table.md"), markdown(table, results, rows)
        )
        record = {"rows": rows, "options": list(options), "results": results}
        evaluate_lib.write_atomically(
            os.path.join(workdir, "table.json"), json.dumps(record, indent=1)
        )
    return results


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    workdir = _WORKDIR.value
    if _TABLE.value is None or workdir is None:
        raise app.UsageError("--table and --workdir are required")
    loop.quiet_logs()
    table = load_table(_TABLE.value)
    rows = _ROWS.value or list(table.ROWS)
    run_sweep(table, workdir, rows, _OPTIONS.value, parse_overrides(_SET.value))
    with open(os.path.join(workdir, "table.md")) as f:
        print(f.read())


if __name__ == "__main__":
    app.run(main)
