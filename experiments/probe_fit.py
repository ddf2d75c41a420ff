"""How fast does the policy fit the expert? Training variants side by side on the same data (CPU).

A closed-loop success rate needs thousands of updates on a GPU; this asks a cheaper question
first: after a few hundred updates on one fixed set of expert samples, how well do the sampled
chunks agree with the expert's on *held-out* states of the same task? Every variant starts from
the same parameters, sees the same batches, noise and flow-matching times, and differs only in
the auxiliary-loss weight (``--aux-weights``; 0 is the plain flow-matching policy), the
weight of the zero-padded action dims 7..31 in the flow loss (``--pad-weights``; 1 is openpi's
plain mean), the expert whose labels it learns (``--experts``: the proportional law or the first,
bang-bang one, on the same seeds and drift) and the image stem (``--stems``: the config's
convolutional stem, or ``linear``: openpi's single patchify conv). Variants are the product of
the experts, the stems and the loss weights.

Measured on the held-out states, from the EMA parameters (what `train_policy` saves):
  * ``approach_cos``: cosine between the policy's and the expert's xy motion (mean of the first
    `execute` actions), over the states where the expert moves in xy (``|xy| > 0.1``): does the
    hand go towards the cube?
  * ``grip_agree``: share of states where the first action's gripper command has the expert's
    sign (open vs close).
  * ``chunk_mse``: mean squared error of the whole 7-D chunk.
  * ``aux_cm``: with a head, the median error of its hand-to-cube positions (cm).

Data: ``--train-envs + --heldout-envs`` environments of ``--task`` run the expert (with DART
drift on 30 % of the calls, as training round 0 does) for ``--calls`` calls each; the first
``--train-envs`` environments are the training set, the others (other seeds) the held-out set.

Run (CPU, about 20 minutes per variant of policy_small on 2 shared cores)::

    python experiments/probe_fit.py --steps 300 --aux-weights 0,0.3
    python experiments/probe_fit.py --model policy_cpu --aux-weights 0 --batch 32 \
        --experts proportional,bang_bang --stems conv,linear

Writes ``experiments/results/probe_fit_<device>.{md,json}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import pathlib
import sys
import time

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import device_tag, provenance, write_results  # noqa: E402

from depthcache_jax import models, sim, training  # noqa: E402
from depthcache_jax.sim.experts import BANG_BANG_SPAN, PROPORTIONAL_SPAN  # noqa: E402


def image_stem(model, stem: str):
    """``model`` with its convolutional stem (``"conv"``: as configured) or without it
    (``"linear"``: openpi's single patchify conv of ``patch_size`` over RGB)."""
    if stem == "conv":
        return model
    if stem == "linear":
        return model.replace(
            name=f"{model.name}_linear", vision=dataclasses.replace(model.vision, stem=())
        )
    raise SystemExit(f"--stems: {stem!r} is neither 'conv' nor 'linear'")


#: Expert laws (`sim.experts.expert_chunk`'s saturation span) that ``--experts`` compares.
SPANS = {"proportional": PROPORTIONAL_SPAN, "bang_bang": BANG_BANG_SPAN}


def collect(
    bank, model, params, envs: int, calls: int, execute: int, key, span=PROPORTIONAL_SPAN
) -> training.Samples:
    """``[calls, envs]`` expert samples (β = 1, DART drift 0.3) of task 0, one compile."""
    collector = training.make_collector(bank, model, execute=execute, num_calls=calls, span=span)
    ids = jnp.zeros((envs,), jnp.int32)
    samples, _ = collector(params, ids, jax.random.split(key, envs), 1.0, 0.3)
    return jax.block_until_ready(samples)


def make_agreement(model, text, execute: int, chunk_batch: int = 32):
    """``(params, head, samples, key) -> metrics`` of the module docstring; compiles once."""

    @jax.jit
    def chunks(params, rgb, task, keys):
        one = lambda rgb, t, k: training.policy_chunk(model, params, text[0][t], text[1][t], rgb, k)
        return jax.vmap(one)(rgb, task, keys)

    @jax.jit
    def positions(params, head, rgb):
        images = {training.CAMERA_MAP[c]: x for c, x in zip(sim.CAMERAS, rgb, strict=True)}
        tokens, mask = models.concat_cameras(models.encode_images(model, params, images))
        return training.aux_predict(head, tokens, mask)

    def agreement(params, head, samples, key) -> dict:
        rows = samples.chunk.shape[0]
        if rows % chunk_batch:
            raise ValueError(f"agreement: {rows} samples are not a multiple of {chunk_batch}")
        keys = jax.random.split(key, rows)
        part = lambda x, i: jax.tree.map(lambda y: y[i : i + chunk_batch], x)
        own = np.concatenate(
            [
                np.asarray(
                    chunks(params, part(samples.rgb, i), part(samples.task, i), part(keys, i))
                )  # fmt: skip
                for i in range(0, rows, chunk_batch)
            ]
        )
        label = np.asarray(samples.chunk)
        mine, theirs = own[:, :execute, :2].mean(1), label[:, :execute, :2].mean(1)
        moving = np.linalg.norm(theirs, axis=-1) > 0.1
        cos = np.sum(mine * theirs, -1) / (
            np.linalg.norm(mine, axis=-1) * np.linalg.norm(theirs, axis=-1) + 1e-9
        )
        out = {
            "states": int(rows),
            "moving_states": int(moving.sum()),
            "approach_cos": float(cos[moving].mean()) if moving.any() else float("nan"),
            "grip_agree": float(np.mean(np.sign(own[:, 0, 6]) == np.sign(label[:, 0, 6]))),
            "chunk_mse": float(np.mean((own - label) ** 2)),
        }
        if head is not None:
            pred = np.concatenate(
                [
                    np.asarray(positions(params, head, part(samples.rgb, i)))
                    for i in range(0, rows, chunk_batch)
                ]  # fmt: skip
            )
            error = np.linalg.norm(pred[:, 1:] - np.asarray(samples.aux)[:, 1:], axis=-1)
            out["aux_cm"] = float(np.median(error) * training.AUX_SCALE * 100)
        return out

    return agreement


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_place")
    parser.add_argument(
        "--model", default="policy_small", choices=("policy_cpu", "policy_small", "tiny")
    )
    parser.add_argument(
        "--experts", default="proportional", help=f"expert laws, each its own data: {list(SPANS)}"
    )
    parser.add_argument(
        "--stems", default="conv", help="image stems: conv (as configured), linear (none)"
    )
    parser.add_argument("--train-envs", type=int, default=16)
    parser.add_argument("--heldout-envs", type=int, default=8)
    parser.add_argument("--calls", type=int, default=24)
    parser.add_argument("--execute", type=int, default=5)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--lr", type=float, default=4e-4)
    parser.add_argument("--shift", type=int, default=3)
    parser.add_argument("--aux-weights", default="0,0.3", help="per variant (or one for all)")
    parser.add_argument(
        "--pad-weights", default="1", help="padded action dims' loss weight, per variant (or one)"
    )
    parser.add_argument("--eval-batch", type=int, default=32, help="states per sampling call")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)
    aux_weights = [float(w) for w in args.aux_weights.split(",")]
    pad_weights = [float(w) for w in args.pad_weights.split(",")]
    count = max(len(aux_weights), len(pad_weights))
    if {len(aux_weights), len(pad_weights)} - {1, count}:
        raise SystemExit("--aux-weights and --pad-weights: one value, or one per variant")
    losses_spec = [
        (aux_weights[i % len(aux_weights)], pad_weights[i % len(pad_weights)]) for i in range(count)
    ]
    experts = [e.strip() for e in args.experts.split(",") if e.strip()]
    if set(experts) - set(SPANS):
        raise SystemExit(f"--experts: unknown {sorted(set(experts) - set(SPANS))}")
    stems = [x.strip() for x in args.stems.split(",") if x.strip()]
    variants_spec = list(itertools.product(experts, stems, losses_spec))

    model = models.get_config(args.model)
    if args.model == "tiny":
        model = model.replace(cameras=model.cameras[:2])
    bank = training.make_task_bank(
        (args.task,), resolution=model.vision.image_size, max_token_len=model.max_token_len
    )
    table = bank.arrays()
    text = (table["text_tokens"], table["text_mask"])
    key = jax.random.key(args.seed)
    init = training.init_policy_params(model, jax.random.fold_in(key, 0))
    start = time.perf_counter()
    envs = args.train_envs + args.heldout_envs
    split = {}
    for law in experts:  # the same seeds and drift for every expert: only the labels differ
        both = collect(
            bank, model, init, envs, args.calls, args.execute, jax.random.fold_in(key, 1),
            SPANS[law],
        )  # fmt: skip
        # Environments (so seeds) split into training and held-out: disjoint episodes.
        train = training.flatten(jax.tree.map(lambda x: x[:, : args.train_envs], both))
        heldout = training.flatten(jax.tree.map(lambda x: x[:, args.train_envs :], both))
        split[law] = (train, heldout)
    collect_s = time.perf_counter() - start
    agreements = {}
    rows = train.chunk.shape[0]
    optimizer = training.make_optimizer(args.lr, args.steps)

    variants = []
    for law, stem, (weight, pad) in variants_spec:
        train, heldout = split[law]
        data = training.append(training.empty_dataset(train, rows), train)
        variant_model = image_stem(model, stem)
        if stem not in agreements:
            agreements[stem] = make_agreement(variant_model, text, args.execute, args.eval_batch)
        agreement = agreements[stem]
        start_params = training.init_policy_params(variant_model, jax.random.fold_in(key, 0))
        head = training.init_aux_head(model, jax.random.fold_in(key, 3)) if weight else None
        state = training.init_train_state(start_params, optimizer, head=head)
        curve, aux_curve, window, aux_window = [], [], [], []
        start = time.perf_counter()
        name = f"{law} expert, {stem} stem, aux {weight}, pad {pad}"
        for step in tqdm(range(args.steps), desc=name, mininterval=10):
            step_key = jax.random.fold_in(jax.random.fold_in(key, 4), step)
            state, loss = training.train_step(
                variant_model, optimizer, state, data, text, step_key,
                batch=args.batch, shift=args.shift, aux_weight=weight, pad_weight=pad,
            )  # fmt: skip
            window.append(loss)
            aux_window.append(state.aux_loss)
            if len(window) == 100 or step == args.steps - 1:
                curve.append(round(float(np.mean(jax.device_get(window))), 4))
                aux_curve.append(round(float(np.mean(jax.device_get(aux_window))), 4))
                window, aux_window = [], []
        train_s = time.perf_counter() - start
        metrics = agreement(state.ema, state.head, heldout, jax.random.fold_in(key, 5))
        held = heldout.chunk.shape[0]
        same_size = jax.tree.map(lambda x, held=held: x[:held], train)
        train_metrics = agreement(state.ema, None, same_size, jax.random.fold_in(key, 5))
        variants.append(
            {
                "expert": law,
                "stem": stem,
                "aux_weight": weight,
                "pad_weight": pad,
                "train_s": round(train_s, 1),
                "loss_per_100": curve,
                "aux_loss_per_100": aux_curve if head is not None else [],
                "heldout": metrics,
                "train": train_metrics,
            }
        )
        print(f"{name}: {variants[-1]}", flush=True)

    result = {
        **provenance(),
        "task": args.task,
        "model": model.name,
        "dtype": model.dtype,
        "train_samples": int(rows),
        "heldout_samples": int(heldout.chunk.shape[0]),
        "steps": args.steps,
        "batch": args.batch,
        "lr": args.lr,
        "shift": args.shift,
        "collect_s": round(collect_s, 1),
        "variants": variants,
    }
    lines = [
        "# How fast the policy fits the expert: training variants on the same data",
        "",
        *(f"- {k}: `{v}`" for k, v in provenance().items()),
        f"- {model.name} ({model.dtype}), task {args.task}: {rows} expert samples for training, "
        f"{heldout.chunk.shape[0]} held-out (disjoint seeds, DART drift on 30 % of calls); "
        f"{args.steps} updates of batch {args.batch}, lr {args.lr}, shift {args.shift} px; "
        "every variant from the same start, batches, noise and times.",
        "",
        "| expert | stem | aux weight | pad weight | flow loss per 100 | approach cos (held-out / "
        "train) | grip agree (held-out / train) | chunk MSE (held-out / train) | aux error, "
        "held-out (cm) | train s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in variants:
        h, t = v["heldout"], v["train"]
        lines.append(
            f"| {v['expert']} | {v['stem']} | {v['aux_weight']} | {v['pad_weight']} | "
            f"{v['loss_per_100']} | {h['approach_cos']:.3f} / "
            f"{t['approach_cos']:.3f} | {h['grip_agree']:.3f} / {t['grip_agree']:.3f} | "
            f"{h['chunk_mse']:.4f} / {t['chunk_mse']:.4f} | {h.get('aux_cm', float('nan')):.1f} | "
            f"{v['train_s']} |"
        )
    lines += [
        "",
        "approach cos: cosine of the policy's and the expert's xy motion over the first "
        f"{args.execute} actions, on states where the expert moves in xy; grip agree: the first "
        "action's gripper sign matches; aux error: median distance of the head's hand-to-cube "
        "positions to the sim's.",
    ]
    write_results(str(pathlib.Path(args.out) / f"probe_fit_{device_tag()}"), result, lines)
    return result


if __name__ == "__main__":
    main()
