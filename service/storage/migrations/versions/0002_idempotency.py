"""Trial leases (why a trial failed) and Idempotency-Key responses.

* ``trials.failure_reason``: ``"reported"`` or ``"lease_expired"`` for failed trials;
  the failed trials already stored were all told, so they get ``"reported"``.
* an index on ``trials (status, heartbeat_at)`` for the sweep that expires stale trials.
* the ``idempotency_keys`` table.

Revision ID: 0002
Revises: 0001
Create Date: 2025-01-02
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # ADD COLUMN of a nullable column needs no table rebuild, on SQLite either.
    op.add_column("trials", sa.Column("failure_reason", sa.String(16), nullable=True))
    op.execute("UPDATE trials SET failure_reason = 'reported' WHERE status = 'failed'")
    op.create_index("ix_trials_status_heartbeat_at", "trials", ["status", "heartbeat_at"])
    op.create_table(
        "idempotency_keys",
        sa.Column("study_id", sa.String(32), nullable=False),
        sa.Column("owner", sa.String(128), nullable=False),
        sa.Column("key", sa.String(255), nullable=False),
        sa.Column("route", sa.String(16), nullable=False),
        sa.Column("fingerprint", sa.String(64), nullable=False),
        sa.Column("response_status", sa.Integer(), nullable=False),
        sa.Column("response_body", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("study_id", "owner", "key", name="pk_idempotency_keys"),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name="fk_idempotency_keys_study_id_studies",
            ondelete="CASCADE",
        ),
    )
    op.create_index("ix_idempotency_keys_created_at", "idempotency_keys", ["created_at"])


def downgrade() -> None:
    op.drop_index("ix_idempotency_keys_created_at", table_name="idempotency_keys")
    op.drop_table("idempotency_keys")
    op.drop_index("ix_trials_status_heartbeat_at", table_name="trials")
    with op.batch_alter_table("trials") as batch:  # SQLite: DROP COLUMN via a rebuild
        batch.drop_column("failure_reason")
