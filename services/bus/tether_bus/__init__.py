"""tether_bus: typed Zenoh messaging shared by every tether Python process."""

from tether_bus.config import (
    DEFAULT_ENDPOINT, TransportConfig, TransportConfigError, add_transport_args, open_session,
)
from tether_bus.errors import BusError, PayloadError, QueryTimeout, RemoteError
from tether_bus.typed import Bus, Publisher, ReplyError, decode_payload, encoding_of

__all__ = [
    "DEFAULT_ENDPOINT", "Bus", "BusError", "PayloadError", "Publisher", "QueryTimeout",
    "RemoteError", "ReplyError", "TransportConfig", "TransportConfigError", "add_transport_args",
    "decode_payload", "encoding_of", "open_session",
]
