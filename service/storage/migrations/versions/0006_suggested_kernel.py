"""Which fitted kernel suggested each GP trial: ``trials.suggested_kernel``.

An ``auto`` study changes kernel at its refits, and its final model says only which kernel
it ended with; to see which kernel produced which suggestion (issue 11: where ``auto`` lost
to a single kernel) the ask records the kernel of the model it used (``euclidean``,
``trajectory``, ...). A nullable column: Sobol and attached trials have none, and rows of
earlier revisions keep ``NULL`` (unknown).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("trials", sa.Column("suggested_kernel", sa.String(16), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:  # SQLite: DROP COLUMN via a rebuild
        batch.drop_column("suggested_kernel")
