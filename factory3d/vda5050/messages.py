"""VDA 5050 (version 2.1) messages: topics, headers, builders and schema validation.

Every message is a JSON object on the topic
``<interfaceName>/<majorVersion>/<manufacturer>/<serialNumber>/<subtopic>`` of an MQTT broker.
The builders here make the five kinds this toolkit sends (``connection``, ``factsheet`` and
``state`` from a vehicle, ``order`` and ``instantActions`` from the master control);
:func:`validate` checks any of them against the official JSON schemas vendored in
``schemas/`` (VDA 5050 2.1.0, MIT licence, see ``schemas/README.md``).
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from functools import cache
from pathlib import Path

__all__ = [
    "INTERFACE",
    "MAJOR",
    "MESSAGE_KINDS",
    "VERSION",
    "MessageError",
    "Topic",
    "connection",
    "decode",
    "encode",
    "error",
    "instant_actions",
    "parse_topic",
    "topic",
    "twin_timestamp",
    "validate",
]

VERSION = "2.1.0"
MAJOR = "v2"
INTERFACE = "uagv"  # the interface name the specification's examples use
MANUFACTURER = "qmarl-factory"
MESSAGE_KINDS = ("connection", "factsheet", "state", "order", "instantActions", "visualization")
SCHEMAS = Path(__file__).resolve().parent / "schemas"
_EPOCH = datetime(2026, 1, 1, tzinfo=UTC)  # the twin's clock starts here (no wall clock)


class MessageError(ValueError):
    """A message that is not valid JSON or not valid VDA 5050: ``error_type`` is the VDA 5050
    ``errorType`` a vehicle reports for it, ``references`` its ``errorReferences``."""

    def __init__(self, text: str, error_type: str = "validationError", references=()):
        super().__init__(text)
        self.error_type = error_type
        self.references = list(references)


@cache
def _validator(kind: str):
    from jsonschema import Draft202012Validator

    schema = json.loads((SCHEMAS / f"{kind}.schema").read_text())
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema, format_checker=Draft202012Validator.FORMAT_CHECKER)


def validate(kind: str, message: dict) -> dict:
    """``message`` if it is a valid VDA 5050 ``kind`` message; else :class:`MessageError`
    naming the first offending element."""
    if kind not in MESSAGE_KINDS:
        raise MessageError(f"unknown VDA 5050 message kind {kind!r}")
    if not isinstance(message, dict):
        raise MessageError(f"{kind}: a message is a JSON object, got {type(message).__name__}")
    err = next(iter(sorted(_validator(kind).iter_errors(message), key=lambda e: e.path)), None)
    if err is not None:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise MessageError(
            f"{kind}: {where}: {err.message[:160]}",
            references=[{"referenceKey": "topic", "referenceValue": kind}],
        )
    return message


def encode(message: dict) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


def decode(kind: str, payload: bytes | str, check: bool = True) -> dict:
    """The validated message of an MQTT payload (:class:`MessageError` if it is not);
    ``check=False`` trusts the sender (only a JSON object is required)."""
    try:
        message = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MessageError(f"{kind}: not JSON ({str(exc)[:80]})") from None
    if not check:
        if not isinstance(message, dict):
            raise MessageError(f"{kind}: a message is a JSON object")
        return message
    return validate(kind, message)


class Topic(tuple):
    """``(interface, major, manufacturer, serial, subtopic)`` of a VDA 5050 topic."""

    __slots__ = ()

    @property
    def serial(self) -> str:
        return self[3]

    @property
    def kind(self) -> str:
        return self[4]


def topic(serial: str, kind: str, manufacturer: str = MANUFACTURER, interface=INTERFACE) -> str:
    return f"{interface}/{MAJOR}/{manufacturer}/{serial}/{kind}"


def parse_topic(name: str) -> Topic | None:
    """The parts of a VDA 5050 topic, or None for any other topic."""
    parts = name.split("/")
    if len(parts) != 5 or parts[1] != MAJOR or parts[4] not in MESSAGE_KINDS:
        return None
    return Topic(parts)


def twin_timestamp(seconds: float) -> str:
    """ISO 8601 (``YYYY-MM-DDTHH:mm:ss.ffZ``) of ``seconds`` on the twin's clock: messages
    carry simulated time, so the same seed gives the same messages."""
    t = _EPOCH + timedelta(seconds=seconds)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 10000:02d}Z"


def header(header_id: int, serial: str, seconds: float, manufacturer=MANUFACTURER) -> dict:
    return {
        "headerId": int(header_id),
        "timestamp": twin_timestamp(seconds),
        "version": VERSION,
        "manufacturer": manufacturer,
        "serialNumber": serial,
    }


def connection(head: dict, state: str) -> dict:
    """``connection``: ONLINE, OFFLINE (orderly) or CONNECTIONBROKEN (the last will)."""
    return validate("connection", head | {"connectionState": state})


def error(error_type: str, text: str, level: str = "WARNING", references=()) -> dict:
    """One entry of ``state.errors``."""
    return {
        "errorType": error_type,
        "errorLevel": level,
        "errorDescription": text[:200],
        "errorReferences": list(references),
    }


def instant_actions(head: dict, actions: list[tuple[str, str, dict]]) -> dict:
    """``instantActions`` of ``(actionId, actionType, parameters)``."""
    return validate(
        "instantActions",
        head
        | {
            "actions": [
                {
                    "actionId": aid,
                    "actionType": kind,
                    "blockingType": "HARD",
                    "actionParameters": [{"key": k, "value": v} for k, v in params.items()],
                }
                for aid, kind, params in actions
            ]
        },
    )
