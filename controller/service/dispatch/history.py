"""History of the dispatch variables: asyncua's SQLite storage, pruned in batches.

asyncua's ``HistorySQLite`` deletes the values older than the retention
period on every insert, with a scan of the whole table each time (at a 2 s
cycle, a week of one variable is 300 000 rows). :class:`PrunedHistorySQLite`
keeps its table layout and reads, names the tables of string node ids
(``2_s_Pipeline.Flow``; asyncua's own names fail its injection check), (so ``HistoryRead`` works as asyncua
documents) but indexes ``SourceTimestamp``, prunes once per
``prune_interval_s``, and runs SQLite in WAL mode with ``synchronous=NORMAL``
so a commit per value costs no fsync.

Timestamps are wall-clock UTC (the SourceTimestamp the server writes each
cycle), whatever clock the controller runs on; only changes are stored
(asyncua's internal data-change subscription, trigger StatusValue).
"""

from __future__ import annotations

import logging
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

from asyncua import ua
from asyncua.common.sql_injection import validate_table_name
from asyncua.server.history_sql import HistorySQLite

__all__ = ["PrunedHistorySQLite"]

log = logging.getLogger(__name__)


class PrunedHistorySQLite(HistorySQLite):
    def __init__(self, path: Path, prune_interval_s: float = 300.0, max_history_data_response_size: int = 10000):
        path.parent.mkdir(parents=True, exist_ok=True)
        super().__init__(str(path), max_history_data_response_size=max_history_data_response_size)
        self.prune_interval_s = prune_interval_s
        self._last_prune: dict[ua.NodeId, float] = {}
        self.saved = 0

    def _get_table_name(self, node_id: ua.NodeId) -> str:
        # asyncua names the table after repr(Identifier), whose quotes its own check refuses for string ids.
        ident = node_id.Identifier
        if isinstance(ident, str):
            safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in ident)
            return f"{node_id.NamespaceIndex}_s_{safe}"
        return super()._get_table_name(node_id)

    async def init(self) -> None:
        await super().init()
        await self._db.execute("PRAGMA journal_mode=WAL")
        await self._db.execute("PRAGMA synchronous=NORMAL")

    async def new_historized_node(self, node_id: ua.NodeId, period: timedelta | None, count: int = 0) -> None:
        await super().new_historized_node(node_id, period, count)
        table = self._get_table_name(node_id)
        validate_table_name(table)
        await self._db.execute(f'CREATE INDEX IF NOT EXISTS "{table}_ts" ON "{table}" (SourceTimestamp)')
        await self._db.commit()
        self._last_prune[node_id] = 0.0

    async def save_node_value(self, node_id: ua.NodeId, datavalue: ua.DataValue) -> None:
        table = self._get_table_name(node_id)
        validate_table_name(table)
        await self._db.execute(
            f'INSERT INTO "{table}" VALUES (NULL, ?, ?, ?, ?, ?, ?)',
            (
                datavalue.ServerTimestamp,
                datavalue.SourceTimestamp,
                datavalue.StatusCode.value if datavalue.StatusCode is not None else 0,
                str(datavalue.Value.Value) if datavalue.Value is not None else "",
                datavalue.Value.VariantType.name if datavalue.Value is not None else "Null",
                self._binary(datavalue),
            ),
        )
        await self._db.commit()
        self.saved += 1
        now = time.monotonic()
        if now - self._last_prune.get(node_id, 0.0) >= self.prune_interval_s:
            self._last_prune[node_id] = now
            await self.prune(node_id)

    @staticmethod
    def _binary(dv: ua.DataValue) -> bytes:
        import sqlite3

        from asyncua.ua.ua_binary import variant_to_binary

        return sqlite3.Binary(variant_to_binary(dv.Value if dv.Value is not None else ua.Variant()))

    async def prune(self, node_id: ua.NodeId) -> None:
        period, count = self._datachanges_period[node_id]
        table = self._get_table_name(node_id)
        validate_table_name(table)
        if period:
            limit = datetime.now(UTC) - period
            await self._db.execute(f'DELETE FROM "{table}" WHERE SourceTimestamp < ?', (limit,))
        if count:
            await self._db.execute(
                f'DELETE FROM "{table}" WHERE _Id <= (SELECT _Id FROM "{table}" ORDER BY _Id DESC LIMIT 1 OFFSET ?)',
                (count,),
            )
        await self._db.commit()
