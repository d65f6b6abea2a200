"""Atomic hourly limits: the token row every storing transaction locks, and claimed-score uploads.

- ``tokens.last_used_at``: written first by each transaction that stores what a token sent, so
  the limit's count and the insert are serialized per token (row lock on PostgreSQL, the write
  lock on SQLite).
- ``claim_uploads``: one row per claimed-scores table that stored something, counted with the
  token's submissions against its hourly limit.
- indexes on ``(token_id, created_at)`` of both, which the limit's count reads.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Add ``tokens.last_used_at``, the ``claim_uploads`` table and the two indexes."""
    with op.batch_alter_table("tokens") as batch:
        batch.add_column(sa.Column("last_used_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index("ix_submissions_token_created", "submissions", ["token_id", "created_at"])
    op.create_table(
        "claim_uploads",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("token_id", sa.Integer(), sa.ForeignKey("tokens.id", ondelete="SET NULL"), nullable=True),
        sa.Column("rows", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False,
                  server_default=sa.text("(CURRENT_TIMESTAMP)")),
    )
    op.create_index("ix_claim_uploads_token_created", "claim_uploads", ["token_id", "created_at"])


def downgrade() -> None:
    """Drop them again."""
    op.drop_index("ix_claim_uploads_token_created", table_name="claim_uploads")
    op.drop_table("claim_uploads")
    op.drop_index("ix_submissions_token_created", table_name="submissions")
    with op.batch_alter_table("tokens") as batch:
        batch.drop_column("last_used_at")
