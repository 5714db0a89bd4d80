"""Apply the Alembic migrations in ``migrations/`` (at start and by
``dispatcher db upgrade``)."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import Connection, create_engine

import migrations

__all__ = ["alembic_config", "reclaim", "upgrade"]


def alembic_config(url: str) -> Config:
    """An Alembic config for ``url`` whose scripts are the installed package's."""
    cfg = Config()
    cfg.set_main_option("script_location", str(Path(migrations.__file__).parent))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    """Bring the database at ``url`` to ``revision``. An SQLite file is also put in
    incremental auto-vacuum mode (once: a file made before that is rebuilt by one
    ``VACUUM``), so :func:`reclaim` can give pruned pages back to the disk."""
    if url.startswith("postgresql"):
        _upgrade_locked(url, revision)
        return
    command.upgrade(alembic_config(url), revision)
    if url.startswith("sqlite") and ":memory:" not in url:
        engine = create_engine(url)
        try:
            with engine.connect() as conn:
                conn = conn.execution_options(isolation_level="AUTOCOMMIT")
                if conn.exec_driver_sql("PRAGMA auto_vacuum").scalar() != _INCREMENTAL:
                    conn.exec_driver_sql(f"PRAGMA auto_vacuum = {_INCREMENTAL}")
                    conn.exec_driver_sql("VACUUM")
        finally:
            engine.dispose()


_MIGRATE_LOCK = 0x64697370_00000001  # "disp" . 1: instances upgrading at once


def _upgrade_locked(url: str, revision: str) -> None:
    """Upgrade under a PostgreSQL advisory lock: two instances starting together
    would otherwise both create the same tables."""
    from app.db import create_engine_for

    engine = create_engine_for(url)
    try:
        with engine.connect() as conn:
            conn.exec_driver_sql(f"SELECT pg_advisory_lock({_MIGRATE_LOCK})")
            conn.commit()
            try:
                cfg = alembic_config(url)
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, revision)
                conn.commit()
            finally:
                conn.exec_driver_sql(f"SELECT pg_advisory_unlock({_MIGRATE_LOCK})")
                conn.commit()
    finally:
        engine.dispose()


_INCREMENTAL = 2  # SQLite's auto_vacuum = INCREMENTAL


def reclaim(conn: Connection) -> None:
    """Return an SQLite file's free pages to the disk (after rows were deleted);
    nothing on other databases, whose own vacuum does this."""
    if conn.dialect.name == "sqlite":
        conn.exec_driver_sql("PRAGMA incremental_vacuum")
