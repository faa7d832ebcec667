"""Noisy rollouts (issue 14 part 4): ``trials.sems`` and ``trials.episodes``.

A tell may give a standard error per metric (``sems``) or several episodes' values of a
metric (``episodes``; ``values`` then holds their mean and ``sems`` its standard error).
Two nullable JSON columns: trials told without them, and rows of earlier revisions, keep
``NULL`` (no known noise: the GP learns it).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trials", sa.Column("sems", sa.JSON(), nullable=True))
    op.add_column("trials", sa.Column("episodes", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:  # SQLite: DROP COLUMN via a rebuild
        batch.drop_column("episodes")
        batch.drop_column("sems")
