"""Evaluate a trained agent: `python -m mopa_jax.evaluate --checkpoint runs/x[/best] [--episodes N] [--video out.mp4]`.

Loads the run's `config.json` and the agent alone from its checkpoint (written by the trainer; the replay is not
read): the final one (`runs/x` or `runs/x/checkpoint`) or the agent of the run's best evaluation (`runs/x/best`);
if the newest there cannot be read, the previous one kept (`--keep-checkpoints`), with one line saying so.
Rebuilds the trainer's env, jitted rollout steps and planner pool from the config, and runs its
`evaluator.Evaluator` (the same code as the evaluation rows of metrics.csv: the first episode of each of
`num_envs` fresh envs, in rounds; MoPA-SAC samples the stochastic policy and routes large actions to the planner,
the baselines act deterministically). Prints success rate, return, contact force, episode length and planner use. With
`--video`, the first episode of env 0 is rendered offscreen (EGL or OSMesa) with the goal of each planned
path drawn as a translucent ghost of the robot, and written as an MP4 (imageio + ffmpeg); without a
headless GL backend the video is skipped with a message and the metrics are still printed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mopa_jax
from mopa_jax.paths import absolute

# metrics.csv column -> description
METRICS = (("success_rate", "episodes that succeeded"), ("return", "mean undiscounted episode return"),
           ("contact_force", "mean per-step robot contact force (N)"), ("episode_length", "mean env steps"),
           ("mp_fraction", "planner use: fraction of decisions sent to the planner"),
           ("eval_contact_overflow_steps", "env steps whose lean contact budget may have dropped a contact"))


class CheckpointError(RuntimeError):
    """The --checkpoint argument does not point at a usable training run."""


def find_run(path: str | Path) -> tuple[Path, Path]:
    """(run dir holding config.json, checkpoint dir), both absolute, for a run dir (its final `checkpoint/`) or one
    of its checkpoint folders (`checkpoint/`, or `best/`: the agent of the run's best evaluation), relative to the
    working directory unless absolute."""
    path = absolute(path)
    if not path.exists():
        raise CheckpointError(f"{path} does not exist")
    if not path.is_dir():
        raise CheckpointError(f"{path} is not a directory (pass a training run's log dir)")
    ckpt = path / "checkpoint"
    if (path / "meta.json").exists() and not (path / "config.json").exists():
        path, ckpt = path.parent, path  # a checkpoint folder itself
    if not (path / "config.json").exists():
        raise CheckpointError(f"{path} has no config.json: not a training run dir (python -m mopa_jax.train "
                              f"--log-dir DIR writes one)")
    if not (ckpt / "meta.json").exists():
        raise CheckpointError(f"{path} has no checkpoint ({ckpt}/meta.json); the run saves one "
                              f"every --ckpt-interval env steps, at the end and on Ctrl-C")
    return path, ckpt


def load_config(run_dir: Path, **overrides):
    """The run's `TrainConfig` from config.json, with `overrides` (flag field names, e.g. planner_workers) applied."""
    from mopa_jax.training.train_config import config_from_json, with_flags

    try:
        config = config_from_json(run_dir / "config.json")
    except (json.JSONDecodeError, TypeError, KeyError, ValueError) as err:
        raise CheckpointError(f"{run_dir / 'config.json'} is not a valid training config: {err}") from err
    return with_flags(config, **overrides)


def load_agent(steps, ckpt_dir: Path, log=None):
    """(agent state, meta) restored from `ckpt_dir` in the structure of `steps` (`programs.DeviceSteps`): of its
    newest checkpoint that can be read (`log`, if given, gets one line naming the newer ones that could not, and
    why); the checkpoint's replay is not read."""
    import jax

    from mopa_jax.training import checkpoint as ckpt_lib
    from mopa_jax.training.run_dir import fallback_line
    from mopa_jax.training.train import AGENT_KEY

    template = {AGENT_KEY: jax.eval_shape(steps.init_agent, jax.random.PRNGKey(0))}
    try:
        restored = ckpt_lib.load(ckpt_dir, template, partial=True)
    except (ValueError, KeyError, OSError) as err:
        # checkpoint.CheckpointError (a ValueError): another config's shapes, missing, old-format or corrupt arrays
        raise CheckpointError(f"cannot load the checkpoint in {ckpt_dir}: {type(err).__name__}: {err}") from err
    if restored.skipped and log is not None:
        log(f"warning: {fallback_line('evaluate', restored, action='evaluating', cost='env steps older')}")
    return restored.tree[AGENT_KEY], restored.meta


def evaluate(checkpoint: str | Path, episodes: int | None = None, video: str | Path | None = None, seed: int = 0,
             planner_workers: int | None = None, width: int = 480, height: int = 360, fps: int = 10,
             log=print, physics: str | None = None) -> dict:
    """Evaluate the agent of run `checkpoint`; returns the metrics (plus "video": path or None, "video_skipped").

    Args:
      checkpoint: the training run's log dir (or its checkpoint/ folder).
      episodes: episodes to run (default: the run's eval_episodes).
      video: MP4 path for the first episode of env 0 (None: no video).
      seed: PRNG seed of the evaluation episodes.
      planner_workers: planner processes (default: the run's setting).
      width / height / fps: video settings.
      log: where progress lines go.
      physics: "lean" or "full": the simulation model to evaluate in (default: the run's `--physics`).
    Raises:
      CheckpointError: no run / config / checkpoint, or the checkpoint does not fit the config.
    """
    run_dir, ckpt_dir = find_run(checkpoint)
    video = None if video is None else absolute(video)
    # One device, whatever the run trained on (--devices): the policy does not depend on it.
    # The run's folder as found now (config.json records where it was trained; it may have moved since).
    overrides = {"progress": False, "resume": False, "devices": 1, "log_dir": str(run_dir)}
    if episodes is not None:
        overrides["eval_episodes"] = episodes
    if planner_workers is not None:
        overrides["planner_workers"] = planner_workers
    if physics is not None:
        overrides["physics"] = physics
    try:
        config = load_config(run_dir, **overrides)
    except ValueError as err:
        raise CheckpointError(str(err)) from err

    import jax

    from mopa_jax.training.train import Trainer
    from mopa_jax.training.video import EpisodeRecorder, write_video

    trainer = Trainer(config)
    try:
        agent, meta = load_agent(trainer.device_steps, ckpt_dir, log=log)
        steps = meta.get("counters", {}).get("env_steps", "?")
        log(f"evaluating {config.algo} on {config.env} from {ckpt_dir} (env step {steps}): "
            f"{config.eval_episodes} episodes, {config.num_envs} envs")
        recorder = EpisodeRecorder() if video is not None else None
        metrics = trainer.evaluator.run(agent, jax.random.PRNGKey(seed), on_step=recorder)
    finally:
        trainer.close()
    metrics = {**metrics, "episodes": config.eval_episodes, "env_steps": steps, "video": None, "video_skipped": None}
    if recorder is not None:
        from mopa_jax.envs.render import RenderUnavailable

        try:
            metrics["video"] = str(write_video(trainer.device_steps.env, recorder, video, fps=fps, width=width,
                                               height=height))
        except RenderUnavailable as err:
            metrics["video_skipped"] = f"video skipped: {err} (set MUJOCO_GL=egl or osmesa; Debian packages " \
                                       f"libegl1 / libosmesa6)"
        metrics["video_frames"] = len(recorder.qpos)
    return metrics


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m mopa_jax.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True,
                        help="the training run's log dir or its checkpoint/ (the final agent), or its best/ (the "
                             "agent of its best evaluation)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (default: the run's --eval-episodes)")
    parser.add_argument("--video", default=None, help="write the first episode of env 0 to this MP4")
    parser.add_argument("--seed", type=int, default=0, help="seed of the evaluation episodes (default: 0)")
    parser.add_argument("--planner-workers", type=int, default=None, help="planner processes (default: the run's)")
    parser.add_argument("--physics", choices=("lean", "full"), default=None,
                        help="simulation model: lean or full (default: the run's)")
    parser.add_argument("--width", type=int, default=480, help="video width (even; default 480)")
    parser.add_argument("--height", type=int, default=360, help="video height (even; default 360)")
    parser.add_argument("--fps", type=int, default=10, help="video frames per second (default 10)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    mopa_jax.enable_compilation_cache()
    if args.episodes is not None and args.episodes < 1:
        print(f"error: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    if args.width < 2 or args.height < 2 or args.width % 2 or args.height % 2:
        print(f"error: --width and --height must be even and >= 2, got {args.width}x{args.height}", file=sys.stderr)
        return 2

    def log(msg):
        print(msg, file=sys.stderr)

    try:
        metrics = evaluate(args.checkpoint, args.episodes, args.video, args.seed, args.planner_workers,
                           args.width, args.height, args.fps, log=log, physics=args.physics)
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for key, label in METRICS:
        print(f"{key:15s} {metrics[key]:10.4f}   {label}")
    if metrics["video"]:
        print(f"video: {metrics['video']} ({metrics['video_frames']} frames)")
    elif metrics["video_skipped"]:
        print(metrics["video_skipped"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
