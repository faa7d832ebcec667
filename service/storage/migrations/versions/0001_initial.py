"""Studies and trials.

Revision ID: 0001
Revises:
Create Date: 2025-01-01
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("owner", sa.String(128), nullable=True),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("next_trial_number", sa.Integer(), nullable=False),
        sa.Column("model_state", sa.JSON(), nullable=True),
        sa.Column("model_state_version", sa.Integer(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_studies"),
    )
    op.create_index("ix_studies_owner", "studies", ["owner"])
    op.create_table(
        "trials",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("study_id", sa.String(32), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("worker_id", sa.String(128), nullable=True),
        sa.Column("policy", sa.JSON(), nullable=False),
        sa.Column("values", sa.JSON(), nullable=True),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_trials"),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name="fk_trials_study_id_studies",
            ondelete="CASCADE",
        ),
        sa.UniqueConstraint("study_id", "number", name="uq_trials_study_id_number"),
        sa.CheckConstraint("status IN ('pending', 'completed', 'failed')", name="ck_trials_status"),
        sa.CheckConstraint("source IN ('ask', 'attach')", name="ck_trials_source"),
    )
    op.create_index(
        "ix_trials_study_id_status_worker_id", "trials", ["study_id", "status", "worker_id"]
    )


def downgrade() -> None:
    op.drop_index("ix_trials_study_id_status_worker_id", table_name="trials")
    op.drop_table("trials")
    op.drop_index("ix_studies_owner", table_name="studies")
    op.drop_table("studies")
