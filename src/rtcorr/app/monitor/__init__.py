"""Remote long-term monitoring (thesis 5.3, Fig. 5.6): the server and the station.

`rtcorr.app.monitor.server` receives the images and logs that stations upload (tus 1.0),
measures every image against its site's reference, keeps the history in a database and
raises alerts; ``rtcorr server`` is its command line and docs/monitoring.md its guide.
"""
