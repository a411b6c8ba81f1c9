"""subjects, sessions and trials

Revision ID: 0001
Revises:
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "subjects",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("height_m", sa.Float(), nullable=True),
        sa.Column("mass_kg", sa.Float(), nullable=True),
        sa.Column("side", sa.String(8), nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        sa.Column("created_utc", sa.String(40), nullable=False),
    )
    op.create_table(
        "sessions",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("subject_id", sa.String(64), sa.ForeignKey("subjects.id"), nullable=False),
        sa.Column("date", sa.String(10), nullable=False),
        sa.Column("site", sa.String(80), nullable=False),
        sa.Column("device", sa.String(80), nullable=False),
        sa.Column("operator", sa.String(80), nullable=False),
        sa.UniqueConstraint("subject_id", "date", "site", "device", "operator",
                            name="uq_session_visit"),
    )
    op.create_index("ix_sessions_subject_id", "sessions", ["subject_id"])
    op.create_table(
        "trials",
        sa.Column("id", sa.String(120), primary_key=True),
        sa.Column("session_id", sa.Integer(), sa.ForeignKey("sessions.id"), nullable=False),
        sa.Column("subject_id", sa.String(64), sa.ForeignKey("subjects.id"), nullable=False),
        sa.Column("controllers", sa.JSON(), nullable=False),
        sa.Column("params_hash", sa.JSON(), nullable=False),
        sa.Column("knee_controller", sa.String(80), nullable=False),
        sa.Column("terrain", sa.String(200), nullable=False),
        sa.Column("site", sa.String(80), nullable=False),
        sa.Column("hal_mode", sa.String(16), nullable=False),
        sa.Column("start_utc", sa.String(40), nullable=False),
        sa.Column("stop_utc", sa.String(40), nullable=True),
        sa.Column("stop_reason", sa.Text(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("steps", sa.Integer(), nullable=True),
        sa.Column("knee_rmse_stance", sa.Float(), nullable=True),
        sa.Column("knee_rmse_swing", sa.Float(), nullable=True),
        sa.Column("cycles_scored", sa.Integer(), nullable=True),
        sa.Column("falls", sa.Integer(), nullable=True),
        sa.Column("event_count", sa.Integer(), nullable=True),
        sa.Column("events", sa.JSON(), nullable=False),
        sa.Column("ticks", sa.Integer(), nullable=True),
        sa.Column("record_path", sa.Text(), nullable=False),
        sa.Column("config_hash", sa.String(64), nullable=False),
        sa.Column("recorder_host", sa.String(255), nullable=False),
        sa.Column("recorder_pid", sa.Integer(), nullable=True),
        sa.Column("study_id", sa.String(120), nullable=False),
        sa.Column("study_block", sa.Integer(), nullable=True),
        sa.Column("study_code", sa.String(16), nullable=False),
        sa.Column("blinded", sa.Boolean(), nullable=False),
    )
    for column in ("session_id", "subject_id", "knee_controller", "status", "study_id"):
        op.create_index(f"ix_trials_{column}", "trials", [column])


def downgrade() -> None:
    op.drop_table("trials")
    op.drop_index("ix_sessions_subject_id", "sessions")
    op.drop_table("sessions")
    op.drop_table("subjects")
