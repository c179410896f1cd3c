"""The pieces users run: the command line, and later the sessions, the web UI and servers."""
