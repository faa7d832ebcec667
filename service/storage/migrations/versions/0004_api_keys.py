"""API keys attached to owners, so that a key can be rotated without orphaning studies.

Until 0003 a study's owner was the first 32 hex digits of its API key's SHA-256, and the keys
lived only in ``GMMBO_API_KEYS``. The ``api_keys`` table attaches keys (by digest) to owner
ids. No existing row changes: at start-up the service adds every key of ``GMMBO_API_KEYS``
it does not know yet with that same owner id, so studies created under a key stay
reachable with it, and with every key added to its owner since.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("owner", sa.String(128), nullable=False),
        sa.Column("digest", sa.String(64), nullable=False),
        sa.Column("label", sa.String(200), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_api_keys"),
        sa.UniqueConstraint("digest", name="uq_api_keys_digest"),
    )
    op.create_index("ix_api_keys_owner", "api_keys", ["owner"])


def downgrade() -> None:
    # Keys added with `gmmbo keys` are lost; those of GMMBO_API_KEYS work as before 0004.
    op.drop_index("ix_api_keys_owner", table_name="api_keys")
    op.drop_table("api_keys")
