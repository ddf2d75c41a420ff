"""``python -m depthcache_jax``: the main job (see `depthcache_jax.cli`)."""

import sys

from depthcache_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
