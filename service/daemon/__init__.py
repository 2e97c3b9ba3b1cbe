"""The device daemon: start/stop order and one cycle (``app``), its configuration, persistent state,
the worker thread, systemd notify and logging."""
