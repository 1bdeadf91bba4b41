"""sessions.client: the address that created a session, for the per-client session quota (issue 14).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-23
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("client", sa.String(64), nullable=True))
    op.create_index("ix_sessions_client", "sessions", ["client"])


def downgrade() -> None:
    op.drop_index("ix_sessions_client", "sessions")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("client")
