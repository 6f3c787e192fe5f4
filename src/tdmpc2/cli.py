"""Command line: ``tdmpc2 <command> key=value ...`` with the reference's keys.

Commands:
    train      online training (``tdmpc2 train task=dog-run steps=7000000 model_size=5 seed=1``)
    evaluate   evaluate a checkpoint (``tdmpc2 evaluate checkpoint=logs/.../models/final.pt``)
    describe   architecture and parameter counts (``tdmpc2 describe task=mt80 model_size=5``)
    embeddings t-SNE plot of a multitask model's task embeddings (``tdmpc2 embeddings checkpoint=PATH``)
    bench      speed benchmark of planning and updates (``tdmpc2 bench task=cartpole-swingup model_size=1``)
    dataset    check, convert and export multitask datasets (``tdmpc2 dataset info PATH``)
    tasks      list the task names
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from .config import FAST_KEYS, Config, ConfigError, _closest, given_keys, parse_overrides

USAGE = __doc__


def _describe(cfg: Config) -> str:
    import torch

    from . import tasks as T
    from .envs import EnvSpec
    from .world_model import WorldModel

    per_task: list[str] = []
    episodic = bool(cfg.episodic)
    if cfg.multitask:
        from .config import discount_for
        from .envs.multitask import set_facts

        # static for DMControl / Meta-World tasks; other tasks of a set of your own are built to read their dims
        facts = set_facts(cfg.task, cfg)
        obs_shape: tuple[int, ...] = (facts.obs_dim,)
        action_dim = facts.action_dim
        action_dims = list(facts.action_dims)
        where = f"{len(facts.tasks)} tasks, padded obs {obs_shape[0]}, padded action {action_dim}"
        if cfg.episodic is None:  # as training has it: a termination head when a task of the set can terminate
            episodic = any(facts.can_terminate)
        per_task = ["", "tasks (id: name, obs dim, action dim = its action mask, episode length, discount):"]
        for i, name in enumerate(facts.tasks):
            L = facts.episode_lengths[i]
            per_task.append(f"  {i:>3}: {name:<28} obs {facts.obs_dims[i]:>4}  action {facts.action_dims[i]:>3}  "
                            f"episode {L:>5}  discount {discount_for(cfg, L):.4f}")
    else:
        try:
            if cfg.obs == "rgb":
                raise KeyError
            obs_dim, action_dim = T.task_dims(cfg.task)
            obs_shape = (obs_dim,)
        except KeyError:
            from .envs import make_env

            env, spec = make_env(cfg)
            env.close()
            obs_shape, action_dim = spec.obs_shape, spec.action_dim
        action_dims = None
        where = f"obs {obs_shape}, action {action_dim}"
    spec = EnvSpec(task=cfg.task, domain="", obs_shape=tuple(obs_shape), action_dim=action_dim, episode_length=1)
    with torch.device("meta"):  # no memory is allocated, so even the 317M model describes instantly
        model = WorldModel(cfg, spec.obs_shape, action_dim, action_dims=action_dims, episodic=episodic)
    title = T.set_label(cfg.task) if cfg.multitask else cfg.task
    lines = [f"TD-MPC2 world model for {title} ({where}); model_size={cfg.model_size or 5}, "
             f"task_dim={model.task_dim}", "", repr(model), "", "learnable parameters:"]
    for name, n in model.component_sizes().items():
        lines.append(f"  {name:<12} {n:>14,}")
    return "\n".join(lines + per_task)


def _evaluate(args: list[str]) -> int:
    from . import checkpoint as ckpt_io
    from .agent import TDMPC2
    from .envs import make_env
    from .evaluation import evaluate
    from .runs import set_seed

    cli = parse_overrides(args)
    if cli.checkpoint is None:
        raise ConfigError("evaluate needs checkpoint=PATH")
    ckpt = ckpt_io.load_file(cli.checkpoint)
    given = {a.split("=", 1)[0].removeprefix("--") for a in args}
    if "config" in ckpt:
        # The fast-path keys follow this machine (FAST_KEYS), the rest the checkpoint's record unless given.
        cfg = parse_overrides([], base=Config.from_saved(ckpt["config"]),
                              **{k: getattr(cli, k) for k in given | set(FAST_KEYS) if k != "model_size"},
                              **({"model_size": cli.model_size} if "model_size" in given else {}))
    else:  # official checkpoint: the command line says what it is (task, model_size, ...)
        cfg = cli
    set_seed(cfg.seed)
    env, spec = make_env(cfg)
    agent = TDMPC2(cfg, spec)
    if ckpt.get("official") and not agent.model.multitask:
        # Official single-task checkpoints may carry an unused action-mask buffer (upstream PR #67).
        ckpt["agent"]["model"].pop("action_masks", None)
    elif ckpt.get("official") and "action_masks" not in ckpt["agent"]["model"]:
        # The released multitask checkpoints (Oct 2023) hold no masks: the code of that time kept them outside the
        # state dict, built from the task set's action dims, which is what the new model holds (spec §3.3).
        ckpt["agent"]["model"]["action_masks"] = agent.model.action_masks.detach().clone()
    ckpt_io.check_compatible(ckpt, cfg, agent.model)
    agent.model.load_state_dict(ckpt["agent"]["model"])
    if "scale" in ckpt["agent"]:
        agent.scale.load_state_dict(ckpt["agent"]["scale"])
    if cfg.multitask:
        return _evaluate_set(agent, env, cfg)
    if cfg.eval_tasks is not None:
        raise ConfigError(f"eval_tasks= selects tasks of a task set (mt30, mt80, set:...); task={cfg.task} is a "
                          "single task")
    video: list | None = [] if cfg.save_video else None
    # progress as given on this command line (default on), not as the checkpoint's training run had it
    progress = _episode_progress(cfg.replace(progress=cli.progress), spec.has_success)
    from .stop import StopRequest

    # Ctrl-C / SIGTERM stop between episodes (a second one at once): the episodes run so far are reported.
    with StopRequest().handle_signals() as stop:
        # A finetuned multitask model is task-conditioned: its one task has id 0.
        result = evaluate(agent, env, cfg.eval_episodes, seed=cfg.seed, video=video,
                          task=0 if spec.multitask else None, on_episode=progress, stop=stop)
    done = result["episodes"]
    if done < cfg.eval_episodes:
        print(f"stopped ({stop.reason}) after {done} of {cfg.eval_episodes} episodes")
        if done == 0:
            return 0
    print(f"{cfg.task}: reward {result['episode_reward']:.1f}, success {result['episode_success']:.2f}, "
          f"length {result['episode_length']:.0f} ({done} episodes)")
    if video:
        from .video import save_video

        print("video:", save_video(video, cfg.run_dir / "videos" / f"{cfg.task}-eval.mp4"))
    return 0


def _episode_progress(cfg: Config, has_success: bool):
    """``on_episode`` callback of :func:`tdmpc2.evaluation.evaluate`: one line per finished episode with its return
    (and success where the domain reports it) and an ETA (an episode can take minutes on a CPU)."""
    from .logger import CountProgress

    progress = CountProgress(cfg.eval_episodes, "eval episode", enabled=cfg.progress)

    def on_episode(i: int, r: dict) -> None:
        success = f" | success {r['episode_success']:.0f}" if has_success else ""
        progress.update(i + 1, f"return {r['episode_reward']:.1f}{success} | length {r['episode_length']}")

    return on_episode


def _evaluate_set(agent, env, cfg: Config) -> int:
    """Per-task evaluation of a multitask agent (all tasks of the set, or those of ``eval_tasks``): one line per
    task as it finishes, then the reference's normalized score (mean of success x 100 on Meta-World tasks and
    reward / 10 on the others); the results also go to ``<run_dir>/eval.json``."""
    import json

    from . import tasks as T
    from .evaluation import evaluate, evaluate_tasks
    from .logger import CountProgress
    from .offline import eval_task_ids

    ids = eval_task_ids(cfg, env.tasks)
    # Tasks with the same episode length run side by side, so they finish in groups; the ETA is per task.
    progress = CountProgress(len(env.tasks) if ids is None else len(ids), "tasks evaluated", enabled=cfg.progress)
    finished: list[str] = []

    def report(name: str, r: dict) -> None:
        print(f"{name}: reward {r['episode_reward']:.1f}, success {r['episode_success']:.2f}, "
              f"length {r['episode_length']:.0f} ({cfg.eval_episodes} episodes)", flush=True)
        finished.append(name)
        progress.update(len(finished))

    from .stop import StopRequest

    with StopRequest().handle_signals() as stop:  # Ctrl-C / SIGTERM: stop between episode rounds, report so far
        out = evaluate_tasks(agent, env, cfg.eval_episodes, tasks=ids, seed=cfg.seed, on_task=report, stop=stop)
    if out["stopped"]:
        print(f"stopped ({stop.reason}): the results cover fewer episodes or tasks than asked")
    n, scored = len(out["tasks"]), len(out["scored_tasks"])
    mean = out["mean"]
    print(f"{T.set_label(cfg.task)}: mean over {n} tasks: reward {mean['episode_reward']:.1f}, success "
          f"{mean['episode_success']:.2f}")
    if scored == n:
        print(f"{T.set_label(cfg.task)}: normalized score {out['normalized_score']:.2f} over {n} tasks")
    elif scored:
        print(f"{T.set_label(cfg.task)}: normalized score {out['normalized_score']:.2f} over the {scored} of {n} "
              "tasks where it is defined (DMControl and Meta-World)")
    else:
        print(f"{T.set_label(cfg.task)}: no normalized score (defined for DMControl and Meta-World tasks only)")
    if cfg.save_video:
        from .video import save_video

        for name in out["tasks"]:
            frames: list = []
            evaluate(agent, env, 1, seed=cfg.seed, video=frames, task=env.task_index(name))
            print("video:", save_video(frames, cfg.run_dir / "videos" / f"{name}-eval.mp4"))
    path = cfg.run_dir / "eval.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"task": cfg.task, "eval_episodes": cfg.eval_episodes, **out}, indent=1))
    print("results:", path)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from . import usage

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in usage.HELP_FLAGS:
        # `tdmpc2 help train` is `tdmpc2 train --help`
        topic = argv[1] if len(argv) > 1 else None
        topic = usage.ALIASES.get(topic, topic) if topic is not None else None
        print(usage.command_help(topic) if topic in usage.COMMANDS else usage.main_help())
        return 0
    command, args = argv[0], argv[1:]
    if "=" in command:  # `tdmpc2 task=...` means train, like the reference's train.py
        command, args = "train", argv
    command = usage.ALIASES.get(command, command)
    if command in usage.COMMANDS and usage.wants_help(args):
        print(usage.command_help(command))
        return 0
    from .checkpoint import CheckpointError
    from .envs import MissingExtraError, UnknownTaskError

    try:
        if command == "train":
            from .train import train

            cfg = parse_overrides(args)
            result = train(cfg, given=given_keys(args))
            cfg = result.agent.cfg  # a resumed run may have kept settings of its own (train.keep_run_settings)
            from .distributed import launched_rank

            # offline multitask: steps are updates
            reached = (f"{result.num_updates:,} updates" if cfg.multitask
                       else f"{result.step:,} agent steps, {result.num_updates:,} updates")
            # An interrupted run says so here too, not "done": the last line is what a user reads.
            done = (f"stopped at {reached}; run dir {result.run_dir}; the same command continues it"
                    if result.interrupted else f"done: {reached}; run dir {result.run_dir}")
            if launched_rank() == 0:  # under torchrun rank 0 reports for the job
                print(done)
            # A stop at a safe point (Ctrl-C, SIGTERM) is a normal end: the checkpoint is written; 130 only when a
            # second signal stopped it at once.
            return 130 if result.forced else 0
        if command == "evaluate":
            return _evaluate(args)
        if command == "describe":
            print(_describe(parse_overrides(args)))
            return 0
        if command == "bench":
            from .bench import main as bench_main

            return bench_main(args)
        if command == "dataset":
            from .datasets import main as dataset_main

            return dataset_main(args)
        if command == "buffer":
            from .carry import main as buffer_main

            return buffer_main(args)
        if command == "embeddings":
            from .embeddings import main as embeddings_main

            return embeddings_main(args)
        if command == "tasks":
            from .envs.registry import DOMAINS

            for d in DOMAINS:
                names = ", ".join(d.tasks) if d.tasks else ""
                extra = f" (pip install 'tdmpc2[{d.extra}]')" if d.extra else ""
                pattern = f" + {d.prefix}<name>" if d.prefix else ""
                print(f"{d.name}{extra}: {names}{pattern}")
            print("multitask sets: mt30, mt80, or your own: set:<task>,<task>,... or set:<file> (one task per line)")
            return 0
        print(f"unknown command {command!r}.{_closest(command, list(usage.COMMANDS))}\n\n{usage.main_help()}",
              file=sys.stderr)
        return 2
    except (ConfigError, UnknownTaskError, MissingExtraError, CheckpointError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a second Ctrl-C outside a training loop (e.g. evaluate)
        print("stopped at once", file=sys.stderr)
        return 130
    except Exception as e:
        from .distributed import DistributedError
        from .runs import NonFiniteError

        if not isinstance(e, NonFiniteError | DistributedError):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
