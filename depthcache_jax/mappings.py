"""The process's memory mappings, and giving back XLA:CPU's compiled code before they run out.

XLA:CPU maps each compiled executable's code and constants into the process. A long process that
compiles hundreds of programs (a test worker; a sweep that compiles every point) approaches the
kernel's cap on mappings per process (``vm.max_map_count``, 65530 by default). There the next
compile's ``mmap`` fails and XLA segfaults or aborts, with no Python error. Measured on this
project's suite: one worker reached 65 200 mappings and aborted in a compile
(docs/development.md, "Mappings").

`release_if_near_limit` clears JAX's caches once the process is past a share of the cap: the
executables and their mappings go, and later calls compile again. Where ``/proc`` does not say
(not Linux), it does nothing.
"""

from __future__ import annotations

import gc

MAPS = "/proc/self/maps"
LIMIT = "/proc/sys/vm/max_map_count"


def count() -> tuple[int, int] | None:
    """``(mappings of this process, the kernel's cap)``, or None where ``/proc`` does not tell."""
    try:
        with open(LIMIT) as limit, open(MAPS) as maps:
            return maps.read().count("\n"), int(limit.read())
    except (OSError, ValueError):
        return None


def release_if_near_limit(fraction: float = 0.5) -> bool:
    """Clears JAX's caches (and collects) when the process holds more than ``fraction`` of the
    cap's mappings. Returns whether it did. Compiled functions keep working; they compile again."""
    seen = count()
    if seen is None or seen[0] <= fraction * seen[1]:
        return False
    import jax

    jax.clear_caches()
    gc.collect()
    return True
