"""Idempotency keys point at their trial instead of storing an HTTP response.

A finished trial never changes, so (key, request fingerprint, trial id) answers a retry:
the route renders the trial again. ``trial_id`` is read from the stored response body (its
``id``), so keys stored by 0002 keep answering their retries, with the same body, and a
reused key with another request is still refused (the fingerprint stays).

Downgrading drops the stored keys (0002 would need the responses, which are not kept): a
retry sent across a downgrade within the key retention is treated as a new request.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: The trial id inside a 0002 response body (``TrialPublic`` as JSON), per dialect.
_TRIAL_ID_OF_BODY = {
    "postgresql": "response_body ->> 'id'",
    "sqlite": "json_extract(response_body, '$.id')",
}


def upgrade() -> None:
    op.add_column("idempotency_keys", sa.Column("trial_id", sa.String(32), nullable=True))
    trial_id = _TRIAL_ID_OF_BODY[op.get_bind().dialect.name]
    op.execute(f"UPDATE idempotency_keys SET trial_id = {trial_id}")
    # A key whose trial is gone could answer nothing (trials only go with their study, which
    # takes its keys along, so there should be none).
    op.execute(
        "DELETE FROM idempotency_keys "
        "WHERE trial_id IS NULL OR trial_id NOT IN (SELECT id FROM trials)"
    )
    with op.batch_alter_table("idempotency_keys") as batch:  # SQLite: a table rebuild
        batch.alter_column("trial_id", existing_type=sa.String(32), nullable=False)
        batch.drop_column("response_status")
        batch.drop_column("response_body")
        batch.create_foreign_key(
            "fk_idempotency_keys_trial_id_trials",
            "trials",
            ["trial_id"],
            ["id"],
            ondelete="CASCADE",
        )
    op.create_index("ix_idempotency_keys_trial_id", "idempotency_keys", ["trial_id"])


def downgrade() -> None:
    op.drop_index("ix_idempotency_keys_trial_id", table_name="idempotency_keys")
    op.execute("DELETE FROM idempotency_keys")
    with op.batch_alter_table("idempotency_keys") as batch:
        batch.drop_constraint("fk_idempotency_keys_trial_id_trials", type_="foreignkey")
        batch.drop_column("trial_id")
        batch.add_column(sa.Column("response_status", sa.Integer(), nullable=False))
        batch.add_column(sa.Column("response_body", sa.JSON(), nullable=False))
