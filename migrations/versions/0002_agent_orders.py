"""Agent orders: the operator's latest job for an agent (mode, goal place, version).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("agents") as batch:
        batch.add_column(sa.Column("order_mode", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("order_goal", sa.Integer(), nullable=True))
        batch.add_column(
            sa.Column("order_version", sa.Integer(), nullable=False, server_default="0")
        )


def downgrade() -> None:
    with op.batch_alter_table("agents") as batch:
        batch.drop_column("order_version")
        batch.drop_column("order_goal")
        batch.drop_column("order_mode")
