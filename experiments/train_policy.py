"""Train the small pi0.5-style policy by behaviour cloning on the scripted experts.

Data: expert episodes collected closed loop in MJX under ``vmap`` + ``lax.scan`` (render both
cameras, ask the expert for a chunk, execute its first ``--execute`` actions, repeat) — exactly the
receding-horizon loop the policy will run in. Only successful expert episodes are kept. Training:
openpi's flow-matching loss (`depthcache_jax.models.compute_loss`) with AdamW and a cosine
schedule; the images go through the model's own SigLIP, so the whole policy is trained end to end.
Actions are LIBERO-style 7-D commands already in [-1, 1] (the sim's convention), zero-padded to the
model's 32 dims, so the normalisation is the identity and is recorded as such.

Run (GPU machine; a few minutes)::

    python experiments/train_policy.py --task pick_place --episodes 256 --steps 4000

CPU smoke run (seconds; the model is not meant to succeed)::

    python experiments/train_policy.py --small

Writes ``<out>/params`` (orbax, openpi layout: restorable with `load_openpi_params`),
``<out>/policy.json`` (config name, task, resolution, loop settings, data and loss statistics,
command, commit, device, date) and ``experiments/results/train_policy.md``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from tqdm import tqdm  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import provenance  # noqa: E402

from configs import policy_small  # noqa: E402
from depthcache_jax import models, sim  # noqa: E402

CAMERA_MAP = {"third_person": "base_0_rgb", "wrist": "left_wrist_0_rgb"}


def make_collector(task, horizon: int, execute: int, num_chunks: int):
    """A jitted, vmapped function: keys ``[B]`` → expert episodes of ``num_chunks`` chunks."""
    policy = sim.expert(task.name, horizon)

    def episode(key):
        def chunk_step(state, index):
            obs = task.observe(state)
            chunk = policy(state, jax.random.fold_in(key, index))
            state, _ = jax.lax.scan(lambda s, a: (task.step(s, a), None), state, chunk[:execute])
            return state, (obs.rgb, chunk)

        final, (rgb, chunks) = jax.lax.scan(chunk_step, task.reset(key), jnp.arange(num_chunks))
        return rgb, chunks, task.success(final)

    return jax.jit(jax.vmap(episode))


def collect(
    task, episodes: int, horizon: int, execute: int, batch: int, seed: int, keep_all: bool = False
):
    """Expert demonstrations: (rgb per camera ``[M, H, W, 3]``, chunks ``[M, H_a, 7]``), success.

    Only successful episodes are kept unless ``keep_all`` (the CPU smoke run's short episodes).
    """
    num_chunks = -(-task.max_steps // execute)
    collector = make_collector(task, horizon, execute, num_chunks)
    rgbs, chunks, successes = [[] for _ in task.cameras], [], []
    keys = jax.random.split(jax.random.key(seed), episodes)
    for start in tqdm(range(0, episodes, batch), desc="collect", unit="batch"):
        rgb, chunk, success = jax.device_get(collector(keys[start : start + batch]))
        keep = np.ones_like(success) if keep_all else success
        for camera, images in enumerate(rgb):
            rgbs[camera].append(images[keep])
        chunks.append(chunk[keep])
        successes.append(success)
    successes = np.concatenate(successes)
    flat = lambda parts: np.concatenate(parts).reshape(-1, *parts[0].shape[2:])
    return [flat(parts) for parts in rgbs], flat(chunks), successes


def train(config, images, chunks, text, steps: int, batch: int, lr: float, seed: int):
    """Flow-matching BC; returns params and the loss curve (mean per 100 steps)."""
    params = models.init_params(config, jax.random.key(seed))
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, lr, min(500, steps // 10 + 1), steps, lr / 20
    )
    optimizer = optax.chain(
        optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=1e-4)
    )
    opt_state = optimizer.init(params)
    actions = np.zeros((len(chunks), config.action_horizon, config.action_dim), np.float32)
    actions[:, :, : chunks.shape[-1]] = chunks[:, : config.action_horizon]
    text_tokens, text_mask = (jnp.asarray(np.broadcast_to(x, (batch, len(x)))) for x in text)
    cameras = [CAMERA_MAP[name] for name in sim.CAMERAS]
    data = [jnp.asarray(x) for x in images] + [jnp.asarray(actions)]

    def loss_fn(params, frames, target, key):
        tokens = models.encode_images(config, params, dict(zip(cameras, frames, strict=True)))
        image_tokens, image_mask = models.concat_cameras(tokens)
        loss = models.compute_loss(
            config, params, image_tokens, image_mask, None, text_tokens, text_mask, target, key
        )
        return loss.mean()

    @jax.jit
    def update(params, opt_state, key):
        pick, loss_key = jax.random.split(key)
        index = jax.random.randint(pick, (batch,), 0, len(actions))
        *frames, target = (x[index] for x in data)
        loss, grads = jax.value_and_grad(loss_fn)(params, frames, target, loss_key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    curve, window = [], []
    key = jax.random.key(seed + 1)
    for step in tqdm(range(steps), desc="train", unit="step"):
        params, opt_state, loss = update(params, opt_state, jax.random.fold_in(key, step))
        window.append(loss)
        if len(window) == 100 or step == steps - 1:
            curve.append(float(np.mean(jax.device_get(window))))
            window = []
    return params, curve


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="pick_place", choices=sim.TASK_NAMES)
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--collect-batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--execute", type=int, default=5, help="actions executed per chunk")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="checkpoint dir (default checkpoints/...)")
    parser.add_argument("--small", action="store_true", help="CPU smoke run: tiny data, 20 steps")
    args = parser.parse_args(argv)
    if args.small:
        args.episodes, args.steps, args.batch, args.collect_batch = 2, 20, 8, 2
    config = policy_small.get_config()
    out = pathlib.Path(args.out or ROOT / "checkpoints" / f"policy_small_{args.task}")
    task = sim.make(args.task, resolution=config.vision.image_size)
    if args.small:
        task = sim.make(args.task, resolution=config.vision.image_size, max_steps=20)
    info = {"provenance": provenance(), "config": config.name, "task": args.task}

    start = time.perf_counter()
    images, chunks, successes = collect(
        task,
        args.episodes,
        config.action_horizon,
        args.execute,
        args.collect_batch,
        args.seed,
        keep_all=args.small,
    )
    info["collect_s"] = round(time.perf_counter() - start, 1)
    info["expert_success"] = float(successes.mean())
    info["episodes_kept"] = int(successes.sum())
    info["samples"] = int(len(chunks))
    if len(chunks) == 0:
        raise SystemExit("train_policy: no successful expert episode to learn from")

    tokenizer = models.BuiltinTokenizer()
    text = tokenizer.encode(task.instruction, max_len=config.max_token_len)
    start = time.perf_counter()
    params, curve = train(config, images, chunks, text, args.steps, args.batch, args.lr, args.seed)
    info["train_s"] = round(time.perf_counter() - start, 1)
    info["loss_curve_per_100_steps"] = [round(x, 5) for x in curve]
    info.update(
        instruction=task.instruction,
        resolution=config.vision.image_size,
        horizon=config.action_horizon,
        execute=args.execute,
        cameras=dict(CAMERA_MAP),
        action_normalization="identity (sim actions are already in [-1, 1]; dims 7..31 zero)",
        steps=args.steps,
        batch=args.batch,
        lr=args.lr,
    )
    models.save_params(out, params, overwrite=True)
    (out / "policy.json").write_text(json.dumps(info, indent=2))
    results = ROOT / "experiments" / "results"
    results.mkdir(parents=True, exist_ok=True)
    if not args.small:
        lines = [
            f"# Small policy: behaviour cloning on the `{args.task}` expert",
            "",
            *(f"- {k}: `{v}`" for k, v in info["provenance"].items()),
            "",
            "| episodes (kept) | expert success | samples | steps | batch | final loss | collect s | train s |",
            "|---|---|---|---|---|---|---|---|",
            f"| {args.episodes} ({info['episodes_kept']}) | {info['expert_success']:.3f} | "
            f"{info['samples']} | {args.steps} | {args.batch} | {curve[-1]:.4f} | "
            f"{info['collect_s']} | {info['train_s']} |",
            "",
            f"Loss per 100 steps: {info['loss_curve_per_100_steps']}",
        ]
        (results / "train_policy.md").write_text("\n".join(lines) + "\n")
    print(json.dumps({k: v for k, v in info.items() if k != "loss_curve_per_100_steps"}, indent=2))
    print(f"loss: first {curve[0]:.4f} -> last {curve[-1]:.4f}; saved {out}")


if __name__ == "__main__":
    main()
