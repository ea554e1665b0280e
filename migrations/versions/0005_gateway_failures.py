"""Failed gateway crossings: an agent's latest reason per gateway, cleared by the operator.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "gateway_failures",
        sa.Column("gateway_id", sa.Integer(), nullable=False),
        sa.Column("agent_id", sa.Integer(), nullable=False),
        sa.Column("reason", sa.String(200), nullable=False),
        sa.Column("count", sa.Integer(), nullable=False),
        sa.Column("first_at", sa.Float(), nullable=False),
        sa.Column("at", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["gateway_id"], ["gateways.id"], name=op.f("fk_gateway_failures_gateway_id_gateways")
        ),
        sa.ForeignKeyConstraint(
            ["agent_id"], ["agents.id"], name=op.f("fk_gateway_failures_agent_id_agents")
        ),
        sa.PrimaryKeyConstraint("gateway_id", "agent_id", name=op.f("pk_gateway_failures")),
    )


def downgrade() -> None:
    op.drop_table("gateway_failures")
