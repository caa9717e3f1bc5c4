"""MAVLink frames out of one UDP datagram (both transports read their socket themselves)."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink


def parse_datagram(mav, data: bytes) -> list | None:
    """The frames of one UDP datagram; None if some of it was unusable (then counted as bad).

    A datagram never continues in the next one, so an incomplete frame left at its end (junk
    that looked like a header) is dropped instead of swallowing the next datagram's frames.
    """
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:  # robust_parsing makes this rare; never let it escape the receive loop
        msgs = None
    if mav.buf_len() > 0:
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        if msgs is not None:
            msgs.append(mavlink.MAVLink_bad_data(b"", "incomplete frame at the end of a datagram"))
    return msgs
