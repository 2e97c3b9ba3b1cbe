"""Image files for tests of what reads them: real, decodable files far larger decoded than on disk."""

from __future__ import annotations

import struct
import zlib


def png_of_zeros(path, width: int, height: int) -> None:
    """A real, decodable 8-bit grey PNG, compressed row by row (the test never holds the image)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z, rows, idat = zlib.compressobj(1), bytes((width + 1) * 100), []  # 100 rows per call, filter byte 0 each
    for _ in range(height // 100):
        idat.append(z.compress(rows))
    idat.append(z.compress(bytes((width + 1) * (height % 100))))
    idat.append(z.flush())
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"".join(idat)) + chunk(b"IEND", b""))
