"""AUTOSAR E2E Profile 2, as a thin layer over cantools' implementation.

Layout used by every vvdyno message (see the comments in dbc/vvdyno.dbc):

* byte 0: CRC-8 'AUTOSAR' (polynomial 0x2F, init 0xFF, final XOR 0xFF, not reflected),
  computed over bytes 1..n-1 followed by one data-ID byte;
* byte 1, bits 0..3: sequence counter 0..15, +1 per transmitted frame;
* data ID = DataIDList[counter], a 16-entry list per message.

The CRC itself is ``cantools.autosar.end_to_end.compute_profile2_crc`` (on crccheck).
cantools takes the data ID either from a Message with ARXML ``autosar.e2e`` properties or
as a plain int; DBC files carry no such properties, so we select the data ID from the
list by the counter here and hand cantools the int.
"""

from __future__ import annotations

from collections.abc import Sequence

from cantools.autosar.end_to_end import compute_profile2_crc

__all__ = [
    "PROFILE2_POLY",
    "DATA_ID_ATTRIBUTE",
    "compute_crc",
    "parse_data_id_list",
    "data_ids_from_message",
]

PROFILE2_POLY = 0x2F
#: DBC message attribute holding the 16 data IDs, e.g. "0x10,0x11,...,0x1F"
DATA_ID_ATTRIBUTE = "VVE2EDataIDList"


def compute_crc(payload: bytes | bytearray, data_ids: Sequence[int]) -> int:
    """CRC byte of a Profile 2 frame (byte 0 of ``payload`` is ignored)."""
    crc = compute_profile2_crc(payload, data_ids[payload[1] & 0x0F])
    if crc is None:  # fewer than 2 bytes
        raise ValueError("Profile 2 needs at least 2 payload bytes")
    return crc


def parse_data_id_list(text: str) -> tuple[int, ...]:
    """Parse "0x10,0x11,..." (16 entries, decimal or 0x-hex) into a tuple of ints."""
    parts = [p.strip() for p in text.replace(";", ",").split(",") if p.strip()]
    ids = tuple(int(p, 0) for p in parts)
    if len(ids) != 16 or not all(0 <= i <= 255 for i in ids):
        raise ValueError(f"a Profile 2 DataIDList has 16 entries 0..255, got {text!r}")
    return ids


def data_ids_from_message(message) -> tuple[int, ...] | None:
    """The DataIDList a cantools Message carries in its DBC attribute, or None."""
    dbc = getattr(message, "dbc", None)
    attrs = getattr(dbc, "attributes", None) or {}
    attr = attrs.get(DATA_ID_ATTRIBUTE)
    if attr is None or not str(attr.value).strip():
        return None
    return parse_data_id_list(str(attr.value))
