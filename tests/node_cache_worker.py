"""A worker process of the node-cache test: lightweight to import (it is spawned, not forked)."""

from __future__ import annotations

import os


def fetch_all(url: str, env: dict, folder: str, keys: list[str], limit_bytes: int, out) -> None:
    """Prefetch and fetch `keys` through a node cache in `folder`; report this process's downloads."""
    os.environ.update(env)
    from cache_schema.node_cache import NodeCache
    from cache_schema.storage import open_storage

    cache = NodeCache(open_storage(url), folder, limit_bytes=limit_bytes, depth=2)
    cache.prefetch(keys)
    for key in keys:
        cache.fetch(key)
    out.put(cache.downloads)
    cache.close()
