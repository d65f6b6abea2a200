"""The first schema: tokens, submissions, jobs (the queue), verified results, flags.

Revision ID: 0001
Revises:
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _now() -> sa.sql.elements.TextClause:
    return sa.text("(CURRENT_TIMESTAMP)")


def _state(name: str, values: list[str]) -> sa.Enum:
    return sa.Enum(*values, name=name, native_enum=False, length=16, create_constraint=True)


def upgrade() -> None:
    """Create the five tables and their indexes."""
    op.create_table(
        "tokens",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("token_sha256", sa.String(64), nullable=False, unique=True),
        sa.Column("is_maintainer", sa.Boolean(), nullable=False),
        sa.Column("rate_per_hour", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=_now()),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
    )
    op.create_table(
        "submissions",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("token_id", sa.Integer(), sa.ForeignKey("tokens.id", ondelete="SET NULL"), nullable=True),
        sa.Column("algorithm", sa.String(32), nullable=False),
        sa.Column("dataset", sa.String(100), nullable=False),
        sa.Column("title", sa.String(200), nullable=False),
        sa.Column("model_sha256", sa.String(64), nullable=False),
        sa.Column("model_size", sa.BigInteger(), nullable=False),
        sa.Column("config_sha256", sa.String(64), nullable=False),
        sa.Column("provenance_sha256", sa.String(64), nullable=False),
        sa.Column("claimed", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=_now()),
        sa.UniqueConstraint("model_sha256", "config_sha256", "provenance_sha256",
                            name="uq_submission_parts"),
    )
    op.create_index("ix_submissions_algorithm_dataset", "submissions", ["algorithm", "dataset"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("submission_id", sa.Integer(), sa.ForeignKey("submissions.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("protocol_id", sa.String(64), nullable=False),
        sa.Column("state", _state("job_state", ["PENDING", "RUNNING", "FINISHED", "FAILED"]),
                  nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("worker_id", sa.String(100), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=_now()),
        sa.Column("claimed_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
    )
    op.create_index("ix_jobs_state_created", "jobs", ["state", "created_at"])
    op.create_index("ix_jobs_state_heartbeat", "jobs", ["state", "heartbeat_at"])
    op.create_table(
        "verified_results",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("job_id", sa.Integer(), sa.ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True),
        sa.Column("submission_id", sa.Integer(),
                  sa.ForeignKey("submissions.id", ondelete="CASCADE"), nullable=True),
        sa.Column("policy_id", sa.String(200), nullable=True),
        sa.Column("algorithm", sa.String(32), nullable=False),
        sa.Column("dataset", sa.String(100), nullable=False),
        sa.Column("protocol_id", sa.String(64), nullable=False),
        sa.Column("tier", _state("result_tier", ["verified", "imported", "claimed"]), nullable=False),
        sa.Column("normalized_score", sa.Float(), nullable=True),
        sa.Column("return_mean", sa.Float(), nullable=True),
        sa.Column("return_std", sa.Float(), nullable=True),
        sa.Column("n_episodes", sa.Integer(), nullable=True),
        sa.Column("returns", sa.JSON(), nullable=True),
        sa.Column("model_sha256", sa.String(64), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=_now()),
    )
    op.create_index("ix_results_algorithm_dataset", "verified_results", ["algorithm", "dataset"])
    op.create_index("ix_results_policy_protocol", "verified_results", ["policy_id", "protocol_id"])
    op.create_table(
        "flags",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("result_id", sa.Integer(), sa.ForeignKey("verified_results.id", ondelete="CASCADE"),
                  nullable=False),
        sa.Column("token_id", sa.Integer(), sa.ForeignKey("tokens.id", ondelete="SET NULL"), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False, server_default=_now()),
        sa.Column("cleared_at", sa.DateTime(timezone=True), nullable=True),
    )
    op.create_index("ix_flags_result", "flags", ["result_id"])


def downgrade() -> None:
    """Drop the five tables."""
    for index, table in (("ix_flags_result", "flags"), ("ix_results_policy_protocol", "verified_results"),
                         ("ix_results_algorithm_dataset", "verified_results"),
                         ("ix_jobs_state_heartbeat", "jobs"), ("ix_jobs_state_created", "jobs"),
                         ("ix_submissions_algorithm_dataset", "submissions")):
        op.drop_index(index, table_name=table)
    for table in ("flags", "verified_results", "jobs", "submissions", "tokens"):
        op.drop_table(table)
