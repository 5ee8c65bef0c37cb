"""Status records from the core -> ``diagnostic_msgs/DiagnosticArray`` (built by hand).

``diagnostic_updater`` is not available as a wheel, so this module does what its
``DiagnosticStatusWrapper.mergeSummary`` does: the level is the worst contributor, the messages
of the non-OK contributors are joined by ``'; '`` and every value becomes one ``KeyValue``
(keys carry their unit, e.g. ``energy_used_kwh``).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Protocol

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

HARDWARE_ID = 'busenergy_ros'


class StatusLike(Protocol):
    """What :meth:`LiveEstimator.status` returns (``core.live.StatusRecord``)."""

    @property
    def level(self) -> int: ...

    @property
    def message(self) -> str: ...

    @property
    def values(self) -> Mapping[str, str]: ...


def _level_byte(level: int) -> bytes:
    return bytes([max(0, min(3, int(level)))])


def merge_records(records: Iterable[StatusLike]) -> tuple[int, str, dict[str, str]]:
    """Merge several records: worst level, non-OK messages joined by '; ', values united.

    Returns:
        ``(level, message, values)``; message is ``'OK'`` when nothing is wrong.
    """
    level = 0
    messages: list[str] = []
    values: dict[str, str] = {}
    for record in records:
        rec_level = int(record.level)
        level = max(level, rec_level)
        if rec_level > 0 and record.message:
            messages.extend(part for part in record.message.split('; ')
                            if part and part not in messages)
        values.update({str(k): str(v) for k, v in record.values.items()})
    message = '; '.join(messages) if messages else 'OK'
    return level, message, values


def status_to_msg(record: StatusLike | Iterable[StatusLike], task: str,
                  hardware_id: str = HARDWARE_ID, node_name: str = 'estimator') -> Any:
    """One ``DiagnosticStatus`` named ``'<node_name>: <task>'`` from one or several records."""
    records: list[StatusLike] = list(record) if isinstance(record, Iterable) else [record]
    level, message, values = merge_records(records)
    if len(records) == 1 and level == 0 and records[0].message:
        message = records[0].message
    return DiagnosticStatus(level=_level_byte(level), name=f'{node_name}: {task}',
                            message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def make_array(statuses: Iterable[Any], stamp: Any) -> Any:
    """A ``DiagnosticArray`` with ``header.stamp = stamp`` holding ``statuses``."""
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = list(statuses)
    return array
