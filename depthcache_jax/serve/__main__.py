"""``python -m depthcache_jax.serve``: the openpi policy server (see `depthcache_jax.serve.cli`)."""

import sys

from depthcache_jax.serve.cli import main

if __name__ == "__main__":
    sys.exit(main())
