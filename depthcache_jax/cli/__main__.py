"""``python -m depthcache_jax.cli``: the main job, as ``python -m depthcache_jax``."""

import sys

from depthcache_jax.cli import main

if __name__ == "__main__":
    sys.exit(main())
