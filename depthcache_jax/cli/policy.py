"""What the closed loop runs: the policy (a trained checkpoint or random weights), the compressor
names and the identity loop config (`resolve_loop`); ``experiments/`` start from it too."""

from __future__ import annotations

import json


def resolve_loop(args):
    """What the main job and ``experiments/eval_success.py`` both start from.

    Returns:
      ``(model config, params, note, compressor names, identity LoopConfig)``; ``note`` says
      whether the params are a trained checkpoint or random weights.
    """
    from depthcache_jax import compressors, rollout

    model, params, note = _policy(args)
    args.execute = 5 if args.execute is None else args.execute
    names = [n.strip() for n in args.compressors.split(",") if n.strip()]
    unknown = sorted(set(names) - set(compressors.names()))
    if unknown:
        raise SystemExit(f"unknown compressor(s) {unknown}; known: {compressors.names()}")
    base = rollout.make_loop_config(
        args.task,
        model,
        "identity",
        resolution=args.sim_resolution,
        max_steps=args.max_steps,
        execute=args.execute,
    )
    return model, params, note, names, base


def default_checkpoint(model_name: str, task: str, package_dir=None):
    """Where the main job looks for trained weights when ``--checkpoint`` is not given.

    First the package's multi-task checkpoint ``depthcache_jax/checkpoints/<model>`` (what
    ``experiments/train_policy.py`` writes) when its ``policy.json`` lists ``task``; then the
    single-task ``checkpoints/<model>_<task>`` of the working directory or of the repository. The
    returned path may not exist (then the job runs random weights and says so).
    """
    import pathlib

    from depthcache_jax.models.checkpoint import shipped_checkpoint

    package_dir = pathlib.Path(package_dir or pathlib.Path(__file__).resolve().parents[1])
    shipped = shipped_checkpoint(model_name, task, package_dir / "checkpoints")
    if shipped is not None:
        return shipped
    legacy = pathlib.Path(f"checkpoints/{model_name}_{task}")
    in_repo = package_dir.parent / legacy
    return legacy if legacy.is_dir() or not in_repo.is_dir() else in_repo


def shared_checkpoint(model_name: str, tasks, package_dir=None) -> None:
    """Checks that `default_checkpoint` gives one checkpoint for all of ``tasks`` (one multi-task
    policy, or none at all), as a run of several tasks in one compile needs.

    Raises:
      SystemExit: the tasks would load different (existing) checkpoints.
    """
    import pathlib

    found = {str(default_checkpoint(model_name, t, package_dir)) for t in tasks}
    if len(found) > 1 and any(pathlib.Path(f).is_dir() for f in found):
        raise SystemExit(
            f"--tasks: the default checkpoints differ per task ({sorted(found)}); give one "
            "multi-task --checkpoint or run the tasks one by one"
        )


def _policy(args):
    """``(model config, params, note)``: the trained checkpoint when there is one, else random."""
    import pathlib

    import jax

    from depthcache_jax import models

    if args.model in ("policy_cpu", "policy_small"):
        model = models.get_config(args.model)
    else:
        from depthcache_jax.models.config import tiny_config

        model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    asked_random = getattr(args, "random_weights", False)
    if asked_random and args.checkpoint is not None:
        raise SystemExit("--random-weights and --checkpoint: give one of them")
    if args.checkpoint is not None:
        path = pathlib.Path(args.checkpoint)
    else:
        path = default_checkpoint(model.name, args.task)
    if not asked_random and ((path / "params").is_dir() or (args.checkpoint and path.is_dir())):
        params = models.load_openpi_params(path, model)
        info = path / "policy.json"
        if getattr(args, "execute", None) is None and info.is_file():
            # Run the policy with the receding horizon it was trained for.
            args.execute = int(json.loads(info.read_text()).get("execute", 5))
        return model, params, f"trained checkpoint {path}"
    params = models.init_params(model, jax.random.key(args.seed))
    if asked_random:
        return model, params, "RANDOM WEIGHTS (--random-weights): success rates are meaningless"
    note = (
        f"RANDOM WEIGHTS: no trained checkpoint at {path} (train one with "
        "experiments/train_policy.py); success rates below are meaningless"
    )
    return model, params, note
