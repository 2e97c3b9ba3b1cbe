"""The daemon's web server: the commissioning page, its JSON API and /metrics (aiohttp, the `device` extra)."""
