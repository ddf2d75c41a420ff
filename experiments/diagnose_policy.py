"""One closed-loop episode of a trained policy, call by call, next to the expert's label (CPU).

For each model call: the hand's error to the stage cube (xy m, height m, yaw rad), the gripper
aperture, and the policy's first action next to the scripted expert's first action for the same
state. It shows *how* a policy fails where `train_policy`'s phase counts only say *where*.

Usage::

    python experiments/diagnose_policy.py --checkpoint /tmp/ck/policy_small --task pick_place
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

import jax  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import provenance  # noqa: E402

from depthcache_jax import models, training  # noqa: E402
from depthcache_jax.sim import tasks as sim_tasks  # noqa: E402


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)
    model = models.get_config("policy_small")
    params = models.load_openpi_params(args.checkpoint, model)
    bank = training.make_task_bank(
        (args.task,), resolution=model.vision.image_size, max_token_len=model.max_token_len
    )
    task, table = bank.template, bank.arrays()
    text = table["text_tokens"][0], table["text_mask"][0]

    @jax.jit
    def call(env, key):
        obs = task.observe(env)
        own = training.policy_chunk(model, params, *text, obs.rgb, key)
        label = training.expert_chunk(env, key, model.action_horizon)
        env_next, _ = jax.lax.scan(lambda s, a: (task.step(s, a), None), env, own[:5])
        error = training.stage_error(task.scene, env)
        return env_next, own[0], label[0], error, sim_tasks.aperture(env.data)

    env = jax.jit(task.reset)(jax.random.key(args.seed))
    rows = []
    for index in range(args.calls):
        env, own, label, error, aperture = jax.device_get(call(env, jax.random.key(1000 + index)))
        rows.append(
            {"call": index, "error": error, "aperture": aperture, "policy": own, "expert": label}
        )
    fmt = lambda v: "[" + ", ".join(f"{x:+.2f}" for x in v) + "]"
    lines = [
        f"# Policy vs expert, call by call: `{args.task}`, seed {args.seed}",
        "",
        *(f"- {k}: `{v}`" for k, v in provenance().items()),
        f"- checkpoint: `{args.checkpoint}`",
        "",
        "| call | xy err m | height m | yaw err rad | aperture m | policy a[0] (xyz, roll, pitch, "
        "yaw, grip) | expert a[0] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["error"]
        lines.append(
            f"| {r['call']} | {e[0]:.3f} | {e[1]:.3f} | {e[2]:.2f} | {r['aperture']:.3f} | "
            f"{fmt(r['policy'])} | {fmt(r['expert'])} |"
        )
    xyz_sign = np.mean([np.sign(r["policy"][:3]) == np.sign(r["expert"][:3]) for r in rows])
    lines += ["", f"xyz sign agreement with the expert: {xyz_sign:.2f}", ""]
    out = pathlib.Path(args.out) / f"diagnose_policy_{args.task}.md"
    out.write_text("\n".join(lines))
    print("\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
