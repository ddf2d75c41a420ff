"""Latency of served policies through the real openpi-client: one robot, then N robots at once.

For each config (default ``tiny`` and ``policy_small``, random weights unless ``--checkpoint``)
and compressor (default ``identity`` and ``depthcache`` with its default settings), the driver
starts `depthcache_jax.serve.PolicyServer` in process on a free loopback port (warmup: every
bucket compiled first) and runs ``depthcache_jax/serve/probe.py`` under the openpi-client
environment (``.venv-client``):

* ``episode``: one client, ``--calls`` LIBERO observations (224² images, 112² depth, a static
  tabletop) in sequence, ``--rounds`` times with the compressors interleaved: client round trip,
  the server's ``infer_ms`` and its encode / compressor / model split (p50/p99), image tokens;
* ``load``: ``--clients`` clients × ``--calls`` calls at once (model calls are serialised on one
  worker thread), then each sequence replayed alone: p50/p99 round trip, throughput, and whether
  any reply differs from its replay (mixed state).

Writes ``experiments/results/serve_load_<device>.{json,md}`` with command, commit, device, date.

Usage:
  python experiments/serve_load.py                                   # CPU, tiny + policy_small
  python experiments/serve_load.py --configs tiny --clients 3 --calls 10
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import subprocess

from common import ROOT, provenance

from depthcache_jax import serve

PROBE = ROOT / "depthcache_jax" / "serve" / "probe.py"


def run_probe(client: str, *args) -> dict:
    done = subprocess.run(
        [client, str(PROBE), *map(str, args)], capture_output=True, text=True, cwd=ROOT
    )
    if done.returncode:
        raise RuntimeError(f"probe {args} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout)


def percentiles(values) -> dict:
    import numpy as np

    values = np.asarray(values, float)
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))}


def start(config, compressor, args):
    policy = serve.ServedPolicy.from_checkpoint(
        serve.get_spec(config), args.checkpoint, compressor=compressor
    )
    warm = policy.warmup("all")
    return policy, warm, serve.PolicyServer(policy, "127.0.0.1", 0).start()


def measure_config(config, args, client) -> list[dict]:
    """All compressors of one config, their episodes interleaved over ``--rounds`` rounds (a
    shared, loaded CPU drifts; interleaving spreads the drift over every compressor)."""
    names = args.compressors.split(",")
    servers = {name: start(config, name, args) for name in names}
    episodes = {name: [] for name in names}
    loads = {}
    try:
        for _ in range(args.rounds):
            for name in names:
                port = servers[name][2].port
                episodes[name] += run_probe(
                    client, "episode", "--port", port, "--calls", args.calls
                )["calls"][1:]  # a connection's first call initialises its session: left out
        for name in names:
            port = servers[name][2].port
            loads[name] = run_probe(
                client, "load", "--port", port, "--clients", args.clients, "--calls", args.calls
            )
    finally:
        for _, _, server in servers.values():
            server.stop()
    rows = []
    for name in names:
        policy, warm, _ = servers[name]
        calls = episodes[name]
        tokens = [c["compression"]["image_tokens"] for c in calls]
        rows.append(
            {
                "config": config,
                "compressor": name,
                "weights": policy.source,
                "warmup_s": warm["seconds"],
                "image_tokens_full": policy.num_tokens,
                "buckets": list(policy.buckets),
                "episode": {
                    "calls": len(calls),
                    "round_trip_ms": percentiles([c["round_trip_ms"] for c in calls]),
                    "infer_ms": percentiles([c["server_timing"]["infer_ms"] for c in calls]),
                    "preprocess_ms": percentiles(
                        [c["compression"]["preprocess_ms"] for c in calls]
                    ),
                    "encode_ms": percentiles([c["compression"]["encode_ms"] for c in calls]),
                    "model_ms": percentiles([c["compression"]["model_ms"] for c in calls]),
                    "compress_ms": percentiles([c["compression"]["compress_ms"] for c in calls]),
                    "image_tokens_mean": sum(tokens) / len(tokens),
                    "buckets_used": sorted({c["compression"]["bucket"] for c in calls}),
                },
                "load": loads[name],
            }
        )
    return rows


def markdown(result: dict) -> str:
    meta = result["provenance"]
    lines = [
        f"# serve_load on {meta['device']}",
        "",
        f"- command: `{meta['command']}`",
        f"- git commit: `{meta['commit']}`",
        f"- device: {meta['device']}, jax {meta['jax']}, {result['cpus']} CPUs, load average "
        f"at the end {result['load_average']}",
        f"- date: {meta['date']}",
        "- client: the published openpi-client in its own venv (probe.py), loopback; "
        "observations 224² uint8 images + 112² float32 depth (LIBERO layout, static tabletop)",
        "",
        f"## One robot ({result['rounds']} connections × {result['calls']} sequential calls, "
        "compressors interleaved; each connection's first call left out)",
        "",
        "| config | compressor | tokens (mean of N) | buckets used | round trip p50 / p99 ms | "
        "server infer p50 | preprocess p50 | encode p50 | compressor p50 | model p50 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        e = row["episode"]
        lines.append(
            f"| {row['config']} | {row['compressor']} | {e['image_tokens_mean']:.1f} of "
            f"{row['image_tokens_full']} | {e['buckets_used']} | {e['round_trip_ms']['p50']:.1f} / "
            f"{e['round_trip_ms']['p99']:.1f} | {e['infer_ms']['p50']:.1f} | "
            f"{e['preprocess_ms']['p50']:.1f} | {e['encode_ms']['p50']:.1f} | "
            f"{e['compress_ms']['p50']:.2f} | "
            f"{e['model_ms']['p50']:.1f} |"
        )
    lines += [
        "",
        f"## {result['clients']} robots at once × {result['calls']} calls each "
        "(model calls serialised on one worker)",
        "",
        "| config | compressor | replies | errors | mixed replies | tokens (mean) | "
        "round trip p50 / p99 ms | calls/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        load = row["load"]
        lines.append(
            f"| {row['config']} | {row['compressor']} | {load['replies']} | {len(load['errors'])} "
            f"| {len(load['mismatches'])} | {load['image_tokens_mean']:.1f} | "
            f"{load['round_trip_ms_p50']:.1f} / "
            f"{load['round_trip_ms_p99']:.1f} | {load['throughput_calls_per_s']:.1f} |"
        )
    lines += [
        "",
        "Weights: "
        + "; ".join(sorted({f"{r['config']}: {r['weights']}" for r in result["rows"]}))
        + ". Latency does not depend on the weights' values; the token counts do (random weights "
        "attend and act at random, see README).",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", default="tiny,policy_small")
    parser.add_argument("--compressors", default="identity,depthcache")
    parser.add_argument("--checkpoint", default=None, help="one checkpoint for all configs")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--calls", type=int, default=25)
    parser.add_argument("--rounds", type=int, default=3, help="episodes per compressor")
    parser.add_argument("--client-python", default=str(ROOT / ".venv-client" / "bin" / "python"))
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args()
    if not pathlib.Path(args.client_python).is_file():
        raise SystemExit(f"no openpi-client environment at {args.client_python} (see .ci/run)")
    rows = []
    for config in args.configs.split(","):
        print(f"{config} ...", flush=True)
        rows += measure_config(config, args, args.client_python)
        for row in rows[-len(args.compressors.split(",")) :]:
            print(row["compressor"], json.dumps(row["episode"])[:300], flush=True)
    meta = provenance()
    result = {
        "provenance": meta,
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "clients": args.clients,
        "calls": args.calls,
        "rounds": args.rounds,
        "rows": rows,
    }
    device = re.sub(r"[^a-z0-9]+", "_", meta["device"].split(":")[0].lower())
    out = pathlib.Path(args.out)
    (out / f"serve_load_{device}.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / f"serve_load_{device}.md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
