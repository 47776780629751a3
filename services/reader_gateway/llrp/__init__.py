"""Sans-I/O LLRP 1.0.1 codec: bytes in, messages out; messages in, bytes out. No sockets here.

Both directions (what a client sends and what a reader sends), TV and TLV parameters, custom
parameters and messages, and the Impinj extensions. Unknown TLV parameters are kept raw and
skipped by their length, so a reader newer than this table does not break the stream; an
unknown TV parameter cannot be skipped (TV has no length) and is a decode error. Every decode
failure raises ``LLRPError`` and nothing else.

Numbers are from ../shared/notes/llrp.md and the LLRP 1.0.1 parameter table. The codec is split
by job: ``framing`` (header, frame buffer, the error), ``parameters``, ``messages`` and
``reports`` (the tag-report hot path); this package is their public face.
"""

from rfidnav.services.reader_gateway.llrp.framing import (
    HEADER,
    IMPINJ,
    MAX_MESSAGE_BYTES,
    VERSION,
    FrameBuffer,
    LLRPError,
)
from rfidnav.services.reader_gateway.llrp.messages import (
    ROSPEC_EVENTS,
    Message,
    Msg,
    accessspec,
    add_accessspec,
    add_rospec,
    attempt_rospec,
    capabilities_response,
    connection_event,
    decode_message,
    encode_message,
    get_reader_capabilities,
    hop_table_hz,
    impinj_enable_extensions,
    power_table_dbm,
    response,
    rospec,
    set_reader_config,
    simple,
    status,
    status_of,
)
from rfidnav.services.reader_gateway.llrp.parameters import (
    TV,
    Impinj,
    P,
    Param,
    decode_params,
    encode_param,
    iter_params,
)
from rfidnav.services.reader_gateway.llrp.reports import (
    TagReport,
    encode_tag_report,
    parse_tag_reports,
    ro_access_report,
)

__all__ = [
    "HEADER",
    "IMPINJ",
    "MAX_MESSAGE_BYTES",
    "ROSPEC_EVENTS",
    "TV",
    "VERSION",
    "FrameBuffer",
    "Impinj",
    "LLRPError",
    "Message",
    "Msg",
    "P",
    "Param",
    "TagReport",
    "accessspec",
    "add_accessspec",
    "add_rospec",
    "attempt_rospec",
    "capabilities_response",
    "connection_event",
    "decode_message",
    "decode_params",
    "encode_message",
    "encode_param",
    "encode_tag_report",
    "get_reader_capabilities",
    "hop_table_hz",
    "impinj_enable_extensions",
    "iter_params",
    "parse_tag_reports",
    "power_table_dbm",
    "response",
    "ro_access_report",
    "rospec",
    "set_reader_config",
    "simple",
    "status",
    "status_of",
]
