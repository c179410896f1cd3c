"""The monitoring server: ``rtcorr server serve|add-site|add-station|add-viewer|export``.

Stations upload images and logs with tus 1.0 (`rtcorr.app.monitor.server.uploads`); each
image is stored once, content-addressed by SHA-256 (`~rtcorr.app.monitor.server.store`),
and queued (`~rtcorr.app.monitor.server.queue`) to be measured against its site's
reference (`~rtcorr.app.monitor.server.analysis`); results, logs, alerts and their
deliveries live in one database (`~rtcorr.app.monitor.server.schema`): SQLite in the data
folder by default, PostgreSQL by URL. docs/monitoring.md shows the whole.
"""
