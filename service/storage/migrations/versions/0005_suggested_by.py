"""What suggested each asked trial: ``trials.suggested_by`` (``sobol`` or ``gp``).

The dashboard colours every trial by where it came from. Until now only ``source`` (``ask``
or ``attach``) was stored, and an asked trial's Sobol-or-GP origin could only be guessed
from its number. A nullable column: rows of earlier revisions keep ``NULL`` (unknown), and
so do attached trials.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | Sequence[str] | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trials", sa.Column("suggested_by", sa.String(16), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:  # SQLite: DROP COLUMN via a rebuild
        batch.drop_column("suggested_by")
