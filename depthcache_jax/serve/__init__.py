"""Serve an openpi pi0.5 checkpoint with DepthCache to unchanged openpi clients.

``depthcache-jax serve --config pi05_libero --checkpoint <dir>`` speaks openpi's websocket protocol
(`server`), reads openpi's observation layouts and preprocessing (`observation`), normalises with
the checkpoint's norm stats and runs the compressor and the bucketed model per connection
(`policy`). In Python::

    from depthcache_jax import serve
    policy = serve.ServedPolicy.from_checkpoint(serve.get_spec("tiny"), None)   # random weights
    policy.warmup()
    server = serve.PolicyServer(policy, port=0).start()      # background thread; server.port
    session = policy.new_session()                           # or call a policy directly
    reply = policy.infer(session, policy.example_observation())
"""

from depthcache_jax.serve.observation import ObservationError, parse_observation
from depthcache_jax.serve.policy import (
    ServedPolicy,
    Session,
    make_compressor,
    make_tokenizer,
    resolve_norm_stats,
)
from depthcache_jax.serve.server import PolicyServer
from depthcache_jax.serve.specs import PolicySpec, get_spec, names

__all__ = [
    "ObservationError",
    "PolicyServer",
    "PolicySpec",
    "ServedPolicy",
    "Session",
    "get_spec",
    "make_compressor",
    "make_tokenizer",
    "names",
    "parse_observation",
    "resolve_norm_stats",
]
