"""The first schema: sites, stations, viewers, uploads, images, logs, jobs, results, alerts.

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _stamp(name: str, nullable: bool = False) -> sa.Column:
    return sa.Column(name, sa.DateTime, nullable=nullable)


def upgrade() -> None:
    """Create every table and index."""
    op.create_table(
        "sites",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(64), nullable=False, unique=True),
        sa.Column("config", sa.Text, nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("reference_image_id", sa.Integer, nullable=True),
        _stamp("created_at"),
    )
    for table in ("stations", "viewers"):
        site = [sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), nullable=False)]
        op.create_table(
            table,
            sa.Column("id", sa.Integer, primary_key=True),
            sa.Column("name", sa.String(64), nullable=False, unique=True),
            *(site if table == "stations" else []),
            sa.Column("token_hash", sa.String(64), nullable=False, unique=True),
            _stamp("created_at"),
        )
    op.create_table(
        "uploads",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), nullable=False),
        sa.Column("station_id", sa.Integer, sa.ForeignKey("stations.id"), nullable=False),
        sa.Column("length", sa.Integer, nullable=False),
        sa.Column("offset", sa.Integer, nullable=False),
        sa.Column("metadata", sa.JSON, nullable=False),
        _stamp("created_at"),
        sa.Column("completed", sa.Boolean, nullable=False),
    )
    op.create_table(
        "images",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), nullable=False),
        sa.Column("station_id", sa.Integer, sa.ForeignKey("stations.id"), nullable=True),
        sa.Column("sha256", sa.String(64), nullable=False),
        _stamp("captured_at"),
        _stamp("received_at"),
        sa.Column("filename", sa.String(255), nullable=False),
        sa.Column("width", sa.Integer, nullable=False),
        sa.Column("height", sa.Integer, nullable=False),
        sa.Column("flag", sa.Text, nullable=True),
        sa.UniqueConstraint("site_id", "sha256", name="uq_images_site_sha256"),
    )
    op.create_index("ix_images_site_captured", "images", ["site_id", "captured_at"])
    op.create_table(
        "logs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), nullable=False),
        sa.Column("station_id", sa.Integer, sa.ForeignKey("stations.id"), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        _stamp("captured_at"),
        _stamp("received_at"),
        sa.Column("document", sa.JSON, nullable=False),
        sa.Column("flag", sa.Text, nullable=True),
        sa.UniqueConstraint("site_id", "sha256", name="uq_logs_site_sha256"),
    )
    op.create_index("ix_logs_station_captured", "logs", ["station_id", "captured_at"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("image_id", sa.Integer, sa.ForeignKey("images.id"), nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer, nullable=False),
        sa.Column("worker", sa.String(128), nullable=True),
        _stamp("claimed_at", nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.UniqueConstraint("image_id", "version", name="uq_jobs_image_version"),
    )
    op.create_index("ix_jobs_state", "jobs", ["state", "id"])
    op.create_table(
        "results",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("image_id", sa.Integer, sa.ForeignKey("images.id"), nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("row", sa.JSON, nullable=False),
        _stamp("analysed_at"),
        sa.UniqueConstraint("image_id", "version", name="uq_results_image_version"),
    )
    op.create_table(
        "alert_states",
        sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), primary_key=True),
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("value", sa.Float, nullable=True),
        _stamp("captured_at", nullable=True),
        _stamp("changed_at"),
    )
    op.create_table(
        "alert_events",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("site_id", sa.Integer, sa.ForeignKey("sites.id"), nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("value", sa.Float, nullable=True),
        _stamp("captured_at", nullable=True),
        _stamp("created_at"),
        sa.Column("message", sa.Text, nullable=False),
    )
    op.create_table(
        "deliveries",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("event_id", sa.Integer, sa.ForeignKey("alert_events.id"), nullable=False),
        sa.Column("target", sa.Text, nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer, nullable=False),
        _stamp("next_try_at"),
        _stamp("delivered_at", nullable=True),
        sa.Column("last_error", sa.Text, nullable=True),
    )
    op.create_index("ix_deliveries_state", "deliveries", ["state", "next_try_at"])


def downgrade() -> None:
    """Drop them all."""
    for index, table in (
        ("ix_deliveries_state", "deliveries"),
        ("ix_jobs_state", "jobs"),
        ("ix_logs_station_captured", "logs"),
        ("ix_images_site_captured", "images"),
    ):
        op.drop_index(index, table_name=table)
    for table in (
        "deliveries",
        "alert_events",
        "alert_states",
        "results",
        "jobs",
        "logs",
        "images",
        "uploads",
        "viewers",
        "stations",
        "sites",
    ):
        op.drop_table(table)
