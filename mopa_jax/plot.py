"""Success-rate curves: `python -m mopa_jax.plot LOGDIR [LOGDIR ...] --out curve.png [--mean] [--csv curve.csv]`.

Each LOGDIR is a training run's folder (it holds `metrics.csv` and `config.json`); several runs go on one figure,
labelled `algo (env, seed)` unless `--labels` is given. With `--mean` the runs of one method (the same label
without the seed, `algo (env)`, or the same `--labels` entry) are drawn as one curve: the mean over seeds with the
band between the lowest and the highest seed, as in the paper's Figure 4 (mean and spread over seeds). `--csv`
writes the drawn values (per method and env-step count: mean, min, max and each seed's value).

`python -m mopa_jax.plot LOGDIR --diagnostics --out diag.png` draws one run's learning diagnostics instead, in one
figure (`plot_diagnostics`): evaluation and training success, the critics' Q against the bound of the task's
rewards (config.json's derived.q_bound) and the soft bound with SAC's entropy bonus (`soft_q_bound`), the share of
direct decisions, alpha, the policy entropy, and the H of the planner options.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from mopa_jax.paths import absolute


def read_metrics(log_dir: str | Path) -> dict[str, list[float]]:
    """Columns of `log_dir/metrics.csv` as float lists."""
    path = absolute(log_dir) / "metrics.csv"
    if not path.exists():
        raise FileNotFoundError(f"no metrics.csv in {log_dir}")
    rows = list(csv.DictReader(path.open()))
    return {k: [float(r[k]) if r[k] not in ("", None) else float("nan") for r in rows]
            for k in (rows[0] if rows else {})}


def _config(log_dir: Path) -> dict | None:
    cfg_path = log_dir / "config.json"
    return json.loads(cfg_path.read_text()) if cfg_path.exists() else None


def _label(log_dir: Path, with_seed: bool = True) -> str:
    cfg = _config(log_dir)
    if cfg is None:
        return log_dir.name
    return f"{cfg['algo']} ({cfg['env']}, seed {cfg['seed']})" if with_seed else f"{cfg['algo']} ({cfg['env']})"


def group_runs(log_dirs: list[str | Path], labels: list[str] | None = None) -> dict[str, list[Path]]:
    """Runs by method: `labels[i]` or `algo (env)` of each run's config.json, in first-seen order."""
    groups: dict[str, list[Path]] = {}
    for i, d in enumerate(log_dirs):
        groups.setdefault(labels[i] if labels else _label(absolute(d), with_seed=False), []).append(absolute(d))
    return groups


def seed_curves(runs: list[Path], metric: str = "success_rate") -> tuple[np.ndarray, np.ndarray]:
    """(env steps (n,), values (seeds, n)) of `metric` of `runs`, on the env-step grid of the first run.

    The evaluations of runs of one method fall at nearly the same env steps (the interval rounded up to whole
    batch steps); each run is interpolated linearly onto the first run's steps (held flat up to half an
    evaluation interval beyond its first or last row, NaN further out, so a shorter run does not count where it
    has no data).
    """
    first = read_metrics(runs[0])
    steps = np.asarray(first["env_steps"], float)
    slack = 0.5 * float(np.median(np.diff(steps))) if len(steps) > 1 else 0.0
    values = []
    for run in runs:
        m = read_metrics(run)
        x, y = np.asarray(m["env_steps"], float), np.asarray(m[metric], float)
        v = np.interp(steps, x, y)
        values.append(np.where((steps >= x.min() - slack) & (steps <= x.max() + slack), v, np.nan))
    return steps, np.asarray(values)


def plot_runs(log_dirs: list[str | Path], out: str | Path, labels: list[str] | None = None,
              metric: str = "success_rate", title: str | None = None, mean: bool = False,
              csv_out: str | Path | None = None) -> Path:
    """Draw `metric` vs env steps for each run (or, with `mean`, each method over its seeds) into the PNG `out`;
    `csv_out`: also write the drawn values there."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    rows = []
    if mean:
        for name, runs in group_runs(log_dirs, labels).items():
            steps, values = seed_curves(runs, metric)
            with np.errstate(all="ignore"):
                mid, lo, hi = np.nanmean(values, 0), np.nanmin(values, 0), np.nanmax(values, 0)
            line, = ax.plot(steps, mid, label=f"{name}, {len(runs)} seed{'s' * (len(runs) > 1)}", marker="o",
                            markersize=3)
            ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
            for k, s in enumerate(steps):
                rows.append([name, int(s), mid[k], lo[k], hi[k], *values[:, k]])
    else:
        for i, d in enumerate(log_dirs):
            m = read_metrics(d)
            label = labels[i] if labels else _label(absolute(d))
            ax.plot(m["env_steps"], m[metric], label=label, marker="o", markersize=3)
            rows += [[label, int(s), v, v, v, v] for s, v in zip(m["env_steps"], m[metric])]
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
    if csv_out is not None:
        seeds = max(len(r) for r in rows) - 5 if rows else 0
        with absolute(csv_out).open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["method", "env_steps", f"{metric}_mean", f"{metric}_min", f"{metric}_max",
                        *[f"seed_{k}" for k in range(seeds)]])
            for r in rows:
                w.writerow([r[0], r[1], *[f"{v:.4g}" for v in r[2:]]])
    return out


def mean_decision_h(direct_fraction: np.ndarray, planner_h_mean: np.ndarray) -> np.ndarray:
    """The mean H of a decision: a direct one takes 1 env step, a planner option `planner_h_mean` (nan where no
    option was planned: then every decision was direct)."""
    planned_h = np.where(np.isnan(planner_h_mean), 1.0, planner_h_mean)
    return direct_fraction + (1.0 - direct_fraction) * planned_h


def soft_q_bound(q_bound: float, gamma: float, alpha: np.ndarray, entropy: np.ndarray, mean_h: np.ndarray
                 ) -> np.ndarray:
    """The Q bound with SAC's entropy bonus: the soft Q adds alpha x entropy (= -alpha E[log pi]) at every later
    decision (`agents.sac.smdp_target`), decisions `mean_h` env steps apart, so on top of the reward bound
    `q_bound` comes alpha x entropy x sum_{j >= 1} gamma^(j H) = alpha x entropy x gamma^H / (1 - gamma^H).
    A negative bonus (entropy below 0) is left out: the bound stays at least `q_bound`. With the logged alpha
    and entropy (batch means) and the mean H this is an estimate, not a strict bound: a strict one takes H = 1."""
    discount = np.power(gamma, mean_h)
    return q_bound + np.maximum(alpha * entropy, 0.0) * discount / (1.0 - discount)


def plot_diagnostics(log_dir: str | Path, out: str | Path, title: str | None = None) -> Path:
    """Draw the learning diagnostics of the run in `log_dir` (metrics.csv, and config.json's bound and gamma when
    it has them) into the PNG `out`: six panels against env steps. Columns the CSV lacks (an older run's) are
    left out; Q at the policy's actions is recovered from the actor loss (-actor_loss - alpha x entropy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    log_dir = absolute(log_dir)
    m = {k: np.asarray(v, float) for k, v in read_metrics(log_dir).items()}
    cfg = _config(log_dir) or {}
    bound = (cfg.get("derived") or {}).get("q_bound")
    gamma = float((cfg.get("sac") or {}).get("gamma", 0.99))
    steps = m["env_steps"]
    nan = np.full_like(steps, np.nan)
    col = lambda name: m.get(name, nan)  # noqa: E731
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), sharex=True)
    (ax_s, ax_q, ax_d), (ax_a, ax_e, ax_h) = axes

    def draw(ax, name, label, **kw):
        if name in m and np.any(np.isfinite(m[name])):
            ax.plot(steps, m[name], label=label, marker="o", markersize=3, **kw)

    draw(ax_s, "success_rate", "evaluation")
    draw(ax_s, "train_success_rate", "training (ended episodes)")
    ax_s.set_ylim(-0.05, 1.05)
    ax_s.set_title("success rate")
    draw(ax_q, "q_mean", "Q (replay batch)")
    draw(ax_q, "target_q_mean", "target y")
    if "actor_loss" in m:
        policy_q = -m["actor_loss"] - np.nan_to_num(col("alpha")) * np.nan_to_num(col("entropy"))
        ax_q.plot(steps, policy_q, label="Q(s, pi(s)) from the actor loss", marker=".", linestyle="--")
    if bound is not None:
        ax_q.axhline(bound, color="k", linewidth=1, label=f"reward bound {bound:g}")
        if "alpha" in m and "entropy" in m:
            h = mean_decision_h(col("direct_fraction"), col("planner_h_mean")) if "direct_fraction" in m else (
                np.where(np.isfinite(col("mean_path_len")), col("mean_path_len"), 1.0))
            ax_q.plot(steps, soft_q_bound(bound, gamma, m["alpha"], m["entropy"], h), color="k", linestyle=":",
                      label="bound + entropy bonus (mean H)")
    ax_q.set_title("critic Q vs its bound (before any success)")
    draw(ax_d, "direct_fraction", "training decisions")
    if "mp_fraction" in m:
        ax_d.plot(steps, 1.0 - m["mp_fraction"], label="evaluation decisions", marker="o", markersize=3)
    ax_d.set_ylim(-0.05, 1.05)
    ax_d.set_title("direct fraction")
    draw(ax_a, "alpha", "alpha")
    if "alpha" in m and np.all(m["alpha"][np.isfinite(m["alpha"])] > 0):
        ax_a.set_yscale("log")
    ax_a.set_title("temperature alpha")
    draw(ax_e, "entropy", "-E[log pi]")
    ax_e.set_title("policy entropy")
    draw(ax_h, "planner_h_mean", "mean (window)")
    draw(ax_h, "planner_h_max", "max (run)")
    draw(ax_h, "mean_path_len", "planned path length (mean)", linestyle="--")
    ax_h.set_title("H of the planner options (env steps)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 20k, 1.5M: no overlapping labels
    fig.suptitle(title or _label(log_dir))
    fig.tight_layout()
    out = absolute(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.plot", description=__doc__.splitlines()[0])
    parser.add_argument("log_dirs", nargs="+")
    parser.add_argument("--out", default="success_rate.png")
    parser.add_argument("--labels", nargs="+")
    parser.add_argument("--metric", default="success_rate")
    parser.add_argument("--title")
    parser.add_argument("--mean", action="store_true",
                        help="one curve per method: mean over its seeds, band from the lowest to the highest")
    parser.add_argument("--csv", help="also write the drawn values to this CSV file")
    parser.add_argument("--diagnostics", action="store_true",
                        help="one run's learning diagnostics (success, Q vs its bound, direct fraction, alpha, "
                             "entropy, H) in one figure")
    args = parser.parse_args(argv)
    if args.labels and len(args.labels) != len(args.log_dirs):
        parser.error("--labels needs one label per log dir")
    if args.diagnostics and len(args.log_dirs) != 1:
        parser.error("--diagnostics draws one run: give one log dir")
    try:
        if args.diagnostics:
            out = plot_diagnostics(args.log_dirs[0], args.out, args.title)
        else:
            out = plot_runs(args.log_dirs, args.out, args.labels, args.metric, args.title, args.mean, args.csv)
    except (FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
