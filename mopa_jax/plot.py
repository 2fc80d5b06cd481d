"""Success-rate curves: `python -m mopa_jax.plot LOGDIR [LOGDIR ...] --out curve.png`.

Each LOGDIR is a training run's folder (it holds `metrics.csv` and `config.json`); several runs go
on one figure, labelled `algo (env, seed)` unless `--labels` is given. Like the paper's Figure 4.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from mopa_jax.paths import absolute


def read_metrics(log_dir: str | Path) -> dict[str, list[float]]:
    """Columns of `log_dir/metrics.csv` as float lists."""
    path = absolute(log_dir) / "metrics.csv"
    if not path.exists():
        raise FileNotFoundError(f"no metrics.csv in {log_dir}")
    rows = list(csv.DictReader(path.open()))
    return {k: [float(r[k]) if r[k] not in ("", None) else float("nan") for r in rows] for k in (rows[0] if rows else {})}


def _label(log_dir: Path) -> str:
    cfg_path = log_dir / "config.json"
    if cfg_path.exists():
        cfg = json.loads(cfg_path.read_text())
        return f"{cfg['algo']} ({cfg['env']}, seed {cfg['seed']})"
    return log_dir.name


def plot_runs(log_dirs: list[str | Path], out: str | Path, labels: list[str] | None = None,
              metric: str = "success_rate", title: str | None = None) -> Path:
    """Draw `metric` vs env steps for each run into the PNG `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, d in enumerate(log_dirs):
        m = read_metrics(d)
        label = labels[i] if labels else _label(absolute(d))
        ax.plot(m["env_steps"], m[metric], label=label, marker="o", markersize=3)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(metric.replace("_", " "))
    if metric == "success_rate":
        ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    out = absolute(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.plot", description=__doc__.splitlines()[0])
    parser.add_argument("log_dirs", nargs="+")
    parser.add_argument("--out", default="success_rate.png")
    parser.add_argument("--labels", nargs="+")
    parser.add_argument("--metric", default="success_rate")
    parser.add_argument("--title")
    args = parser.parse_args(argv)
    if args.labels and len(args.labels) != len(args.log_dirs):
        parser.error("--labels needs one label per log dir")
    try:
        out = plot_runs(args.log_dirs, args.out, args.labels, args.metric, args.title)
    except (FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
