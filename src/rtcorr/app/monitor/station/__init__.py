"""``rtcorr station``: an unattended camera that captures, logs, uploads and sleeps.

A Raspberry Pi (or any computer) wakes, takes a few images, writes a health log, uploads
them to ``rtcorr server`` with tus and switches off, losing nothing when the link drops,
the power goes, the clock is wrong or the server is down for days:

* `config`: ``station.toml``, read and checked (`~config.load_config`);
* `outbox`: the content-addressed folder where every file is durable before any upload;
* `uploader`: resumable, idempotent, bounded tus uploads (httpx);
* `health`: battery, temperature, disk, clock, uptime: read or said unknown;
* `session`: the commands ``run``, ``sync``, ``push``, ``status`` (exit codes 0, 2, 3).

See ``docs/station.md``.
"""

from __future__ import annotations

from rtcorr.app.monitor.station.config import StationConfig, StationConfigError, load_config
from rtcorr.app.monitor.station.session import push, run, status, sync

__all__ = ["StationConfig", "StationConfigError", "load_config", "push", "run", "status", "sync"]
