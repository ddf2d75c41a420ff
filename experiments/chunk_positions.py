"""How good is each position of a policy's action chunk? The policy against the expert's label,
position by position, along the policy's own closed loop (CPU).

Issue 37: under RTC at a delay ``d`` the robot executes positions ``s .. s + d − 1`` of the
previous chunk while the model thinks (5–8 for ``policy_cpu``'s ``s = 5`` at 200 ms), positions
that the frozen-world loop never executes. This measures, for every call of ``--seeds``
closed-loop episodes (the policy executing its first ``--execute`` actions, the world frozen while
it thinks, uncompressed tokens), the policy's chunk next to the scripted expert's label for the
same state (`sim.experts.expert_chunk`, the training label), per chunk position ``i``:

- the mean |Δ| of the xyz actions (beside the label's own mean |a|, its scale), and of the yaw
  action;
- the share of calls where the gripper command's sign disagrees with the label's.

The labels' own far positions assume the waypoint of the current phase holds for the whole chunk
(`expert_chunk` integrates one waypoint), so a phase switch inside a chunk is in neither.
Calls after an episode's first success are left out.

Usage::

    python experiments/chunk_positions.py --tasks perturb,sort --seeds 32

Writes ``chunk_positions_<model>_<device>.{json,md}`` under ``--out`` with command, commit,
device and date.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_latency import load_policy  # noqa: E402
from common import device_tag, provenance, write_results  # noqa: E402

from depthcache_jax import training  # noqa: E402
from depthcache_jax.sim.experts import expert_chunk  # noqa: E402


def episode_chunks(model, params, task_name: str, seeds: int, calls: int, execute: int, seed: int):
    """``(policy [S, C, H, 7], expert [S, C, H, 7], live [S, C])`` along the closed loop."""
    bank = training.make_task_bank(
        (task_name,), resolution=model.vision.image_size, max_token_len=model.max_token_len
    )
    task, table = bank.template, bank.arrays()
    text = table["text_tokens"][0], table["text_mask"][0]

    def one(key):
        def call(carry, index):
            env, solved = carry
            rgb = task.observe(env).rgb
            own = training.policy_chunk(model, params, *text, rgb, jax.random.fold_in(key, index))
            label = expert_chunk(env, key, model.action_horizon)

            def act(state, action):
                nxt = task.step(state, action)
                return nxt, task.success(nxt)

            env_next, done = jax.lax.scan(act, env, own[:execute])
            return (env_next, solved | done.any()), (own, label, ~solved)

        env = task.reset(key)
        _, out = jax.lax.scan(call, (env, False), np.arange(calls))
        return out

    keys = jax.random.split(jax.random.key(seed), seeds)
    return jax.device_get(jax.jit(jax.vmap(one))(keys))


def position_errors(policy, expert, live) -> dict:
    """Per chunk position, over the live calls: mean |Δ| xyz and yaw, gripper sign disagreement."""
    flat = lambda x: x[live]  # [calls, H, 7]  # noqa: E731
    own, label = flat(policy), flat(expert)
    return {
        "calls": int(live.sum()),
        "xyz_abs_error": np.abs(own[..., :3] - label[..., :3]).mean(axis=(0, 2)).tolist(),
        "xyz_abs_label": np.abs(label[..., :3]).mean(axis=(0, 2)).tolist(),
        "yaw_abs_error": np.abs(own[..., 5] - label[..., 5]).mean(axis=0).tolist(),
        "gripper_sign_disagreement": (np.sign(own[..., 6]) != np.sign(label[..., 6]))
        .mean(axis=0)
        .tolist(),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="perturb,sort")
    parser.add_argument("--seeds", type=int, default=32)
    parser.add_argument("--calls", type=int, default=36, help="model calls per episode")
    parser.add_argument("--execute", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="0: the evaluation seeds")
    parser.add_argument("--model", default="policy_cpu")
    parser.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results"))
    args = parser.parse_args(argv)
    model, params, weights, _ = load_policy(args.model, "pick_place", 0, "float32")
    result = provenance() | {"model": args.model, "weights": weights, "tasks": {}}
    result |= {"seeds": args.seeds, "calls": args.calls, "execute": args.execute}
    for name in args.tasks.split(","):
        chunks = episode_chunks(
            model, params, name, args.seeds, args.calls, args.execute, args.seed
        )
        result["tasks"][name] = position_errors(*chunks)
        print(name, result["tasks"][name], flush=True)
    lines = [
        f"# Each position of `{args.model}`'s chunk against the expert's label",
        "",
        *(f"- {k}: `{result[k]}`" for k in ("command", "commit", "device", "date", "jax")),
        f"- {args.seeds} seeds a task (`split(key({args.seed}))`), {args.calls} calls, the first "
        f"{args.execute} actions executed, the world frozen while the model thinks; calls after "
        "the first success left out",
        "",
        "| task | calls | measure | "
        + " | ".join(f"i={i}" for i in range(model.action_horizon))
        + " |",
        "|---|---|---|" + "---|" * model.action_horizon,
    ]
    for name, row in result["tasks"].items():
        for key, label in (
            ("xyz_abs_error", "mean abs error, xyz"),
            ("xyz_abs_label", "mean abs label, xyz (the scale)"),
            ("yaw_abs_error", "mean abs error, yaw"),
            ("gripper_sign_disagreement", "gripper sign disagrees"),
        ):
            cells = " | ".join(f"{v:.3f}" for v in row[key])
            lines.append(f"| {name} | {row['calls']} | {label} | {cells} |")
    stem = os.path.join(args.out, f"chunk_positions_{args.model}_{device_tag()}")
    write_results(stem, result, lines)
    return result


if __name__ == "__main__":
    main()
