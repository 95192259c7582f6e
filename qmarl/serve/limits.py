"""What one policy server process takes from the network (:func:`qmarl.serve.serve`)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Limits"]


@dataclass(frozen=True)
class Limits:
    """What one server process takes from the network."""

    max_body_bytes: int = 1 << 20
    """Largest request body, counted as it arrives (413 past it)."""
    max_header_bytes: int = 64 << 10
    """Largest request line and headers together (431 past them)."""
    header_timeout: float = 10.0
    """Seconds to send a request's headers (from opening, or from the previous answer), and
    again its body; past either the connection is closed (a 408 if the request had begun)."""
    max_connections: int = 4096
    """Open connections of this process; one beyond is closed as it is accepted."""
    max_client_connections: int = 1024
    """Open connections of this process from one client address; one beyond is closed."""
    shutdown_timeout: float = 5.0
    """Seconds answers in progress get to finish after SIGTERM before their connections close."""
