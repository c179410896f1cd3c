"""Alembic's migrations of the monitoring server's database, applied at each start."""
