"""Worker health: one row per evaluation worker (heartbeats, restarts, how it last ended).

Written by each worker (``jumpstart-zoo worker``: registration, a heartbeat per poll or job
tick) and by ``serve --workers N``'s supervisor (spawned, died, restarting); read by
``GET /api/workers`` and the submissions pages.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

_STATES = ["starting", "idle", "busy", "restarting", "crashing", "stopped"]


def upgrade() -> None:
    """Create ``workers`` and its heartbeat index."""
    op.create_table(
        "workers",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("host", sa.String(255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=True),
        sa.Column("state", sa.Enum(*_STATES, name="worker_state", native_enum=False, length=16,
                                   create_constraint=True), nullable=False),
        sa.Column("start_method", sa.String(16), nullable=False),
        sa.Column("supervised", sa.Boolean(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("stale_s", sa.Float(), nullable=False),
        sa.Column("restarts", sa.Integer(), nullable=False),
        sa.Column("last_exit", sa.Text(), nullable=False),
        sa.Column("retry_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False,
                  server_default=sa.text("(CURRENT_TIMESTAMP)")),
    )
    op.create_index("ix_workers_heartbeat", "workers", ["heartbeat_at"])


def downgrade() -> None:
    """Drop ``workers``."""
    op.drop_index("ix_workers_heartbeat", table_name="workers")
    op.drop_table("workers")
