"""What differs between the database engines the store runs on: connection set-up,
how a write transaction begins, and which errors mean "retry"."""

from __future__ import annotations

import sqlalchemy as sa

BUSY_TIMEOUT = 10.0
"""Seconds SQLite waits for a lock before a statement fails with ``database is locked``."""


def is_lock_error(e: Exception) -> bool:
    """SQLite's busy/locked errors; PostgreSQL's serialization failure, deadlock and lock timeout."""
    msg = str(getattr(e, "orig", e)).lower()
    return ("database is locked" in msg or "database table is locked" in msg or "database is busy" in msg
            or getattr(getattr(e, "orig", None), "pgcode", None) in ("40001", "40P01", "55P03"))



def sqlite_connect(dbapi_conn, _record, *, busy_ms: int) -> None:
    # gamps emits BEGIN itself (sqlite_begin): the driver's legacy mode would autocommit
    # DDL and SELECTs, so that neither schema creation nor read-then-write were atomic.
    dbapi_conn.isolation_level = None
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute(f"PRAGMA busy_timeout={busy_ms}")
    # With WAL (set once the file is known to be a gamps store, Store._use_wal) a commit
    # needs no fsync of the main file; a crash of the process never loses a committed
    # transaction. None of these pragmas writes to the file.
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def sqlite_begin(conn: sa.Connection) -> None:
    # A write transaction takes the write lock when it begins, waiting (busy_timeout) for
    # it: upgrading a read transaction to a write one fails at once under contention.
    conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("gamps_write") else "BEGIN")

