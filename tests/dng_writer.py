"""A minimal DNG writer for tests: raxel reads DNG (through rawpy / LibRaw) but never writes it.

Uncompressed, little-endian, one IFD holding a 16-bit RGGB mosaic with the tags LibRaw needs
(TIFF/EP CFA tags, DNGVersion, BlackLevel, WhiteLevel, ColorMatrix1).
"""

import struct

import numpy as np

_FORMATS = {1: "B", 2: "s", 3: "H", 4: "I", 10: "ii"}


def write_dng(path, mosaic: np.ndarray, black: int, white: int) -> None:
    """Write ``mosaic`` (H, W) uint16 raw values as a DNG with the given black and white levels."""
    h, w = mosaic.shape
    data = np.ascontiguousarray(mosaic, dtype="<u2").tobytes()
    tags = {
        254: (4, [0]), 256: (4, [w]), 257: (4, [h]), 258: (3, [16]), 259: (3, [1]), 262: (3, [32803]),
        271: (2, "raxel"), 272: (2, "test sensor"), 273: (4, [0]), 277: (3, [1]), 278: (4, [h]),
        279: (4, [len(data)]), 284: (3, [1]), 33421: (3, [2, 2]), 33422: (1, [0, 1, 1, 2]),
        50706: (1, [1, 4, 0, 0]), 50708: (2, "raxel test sensor"), 50714: (3, [black]), 50717: (3, [white]),
        50721: (10, [(1, 1), (0, 1), (0, 1), (0, 1), (1, 1), (0, 1), (0, 1), (0, 1), (1, 1)]), 50778: (3, [21]),
    }
    encoded = {}
    for tag, (typ, values) in tags.items():
        if typ == 2:
            raw = values.encode() + b"\0"
        elif typ == 10:
            raw = b"".join(struct.pack("<ii", *v) for v in values)
        else:
            raw = struct.pack("<" + _FORMATS[typ] * len(values), *values)
        encoded[tag] = (typ, len(raw) if typ == 2 else len(values), raw)
    start = 8 + 2 + 12 * len(encoded) + 4
    extra, entries = b"", []
    for tag in sorted(encoded):
        typ, count, raw = encoded[tag]
        if len(raw) > 4:
            value = struct.pack("<I", start + len(extra))
            extra += raw + b"\0" * (len(raw) % 2)
        else:
            value = raw.ljust(4, b"\0")
        entries.append([tag, typ, count, value])
    for entry in entries:
        if entry[0] == 273:  # StripOffsets: the pixel data follows the out-of-line values
            entry[3] = struct.pack("<I", start + len(extra))
    ifd = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHI", t, ty, c) + v for t, ty, c, v in entries)
    with open(path, "wb") as f:
        f.write(b"II*\0" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0) + extra + data)
