"""An image's pixel size read from its header, before anything decodes it (standard library only).

A decoder allocates what the header claims: a few hundred bytes of JPEG can say 60,000 x 60,000
pixels (10.8 GB as BGR), and opencv would try, or raise a bare cv2.error. So a reader of untrusted
images compares the claim with what it expects first (`runtime.log_reader` against the bundle's
camera) and decodes only what passed.

    JPEG: SOI, then marker segments up to the first frame header (SOF0-SOF15 but DHT, JPG and DAC),
          whose payload is precision (1 byte), height (2), width (2), big-endian
    PNG:  the 8-byte signature, then the IHDR chunk: length 13, "IHDR", width (4), height (4)
"""

from __future__ import annotations

import struct
from typing import NamedTuple, NoReturn

from rtvla_edge.core.errors import FileFormatError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE = frozenset([0x01, *range(0xD0, 0xD8)])  # TEM and RST0-7 carry no length


class ImageHeader(NamedTuple):
    format: str  # "jpeg" | "png"
    width: int
    height: int


def read_image_header(data: bytes, *, label: str, error: type[FileFormatError]) -> ImageHeader:
    """The format and size `data` claims; refused when it is neither a JPEG nor a PNG or its header
    is malformed or claims an empty image."""
    def refuse(reason: str) -> NoReturn:
        raise error(f"{label} is not a readable JPEG image (nor PNG): {reason}")

    if data.startswith(JPEG_SOI):
        header = _jpeg(data, refuse)
    elif data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[8:16] != b"\x00\x00\x00\x0dIHDR":
            refuse("a PNG without its IHDR header chunk")
        header = ImageHeader("png", *struct.unpack(">II", data[16:24]))
    else:
        refuse(f"it starts with {data[:8]!r}" if data else "it is empty")
    if header.width < 1 or header.height < 1:
        refuse(f"its {header.format.upper()} header claims {header.width} x {header.height} pixels")
    return header


def _jpeg(data: bytes, refuse) -> ImageHeader:
    i = len(JPEG_SOI)
    while True:
        if i + 1 >= len(data) or data[i] != 0xFF:
            refuse(f"its JPEG markers end or break at byte {i:,}, before the frame header (SOF)")
        while i < len(data) and data[i] == 0xFF:  # fill bytes may pad any marker
            i += 1
        if i >= len(data):
            refuse("it ends in fill bytes, before the frame header (SOF)")
        marker = data[i]
        i += 1
        if marker in _STANDALONE:
            continue
        if marker in (0xD8, 0xD9, 0xDA):  # SOI again, EOI or the scan itself: no frame header came first
            refuse(f"JPEG marker 0xFF{marker:02X} at byte {i - 1:,} comes before the frame header (SOF)")
        if i + 2 > len(data):
            refuse(f"it ends inside the JPEG segment at byte {i - 2:,}")
        (length,) = struct.unpack(">H", data[i:i + 2])
        if length < 2 or i + length > len(data):
            refuse(f"the JPEG segment at byte {i - 2:,} claims {length} bytes, {len(data) - i:,} remain")
        if marker in _SOF:
            if length < 8:
                refuse(f"a JPEG frame header (SOF) of {length} bytes, expected at least 8")
            height, width = struct.unpack(">HH", data[i + 3:i + 7])
            return ImageHeader("jpeg", width, height)
        i += length
