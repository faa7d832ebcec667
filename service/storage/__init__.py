"""Persistence of studies and trials: one ``Storage`` interface, one SQL implementation.

``SQLStorage`` serves SQLite (embedded, one file) and PostgreSQL (several replicas) from the
same code, chosen by the database URL. ``migrations.upgrade_database`` creates and upgrades
the schema.
"""

from gmmbo.service.storage.base import FinishStatus, Storage
from gmmbo.service.storage.records import (
    ApiKeyRecord,
    AskedTrials,
    IdempotencyKey,
    StorageTotals,
    StudyRecord,
    StudySnapshot,
    StudyStates,
    Suggester,
    TrialRecord,
    TrialSource,
    TrialWrite,
)
from gmmbo.service.storage.sql import SQLStorage

__all__ = [
    "ApiKeyRecord",
    "AskedTrials",
    "FinishStatus",
    "IdempotencyKey",
    "SQLStorage",
    "Storage",
    "StorageTotals",
    "StudyRecord",
    "StudySnapshot",
    "StudyStates",
    "Suggester",
    "TrialRecord",
    "TrialSource",
    "TrialWrite",
]
