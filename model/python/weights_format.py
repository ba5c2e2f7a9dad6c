"""Writer (and a checking reader) for the `.bin` weights file, docs/weights-format.md.

Layout: a 64-byte little-endian header, UTF-8 JSON metadata at offset 64, zero padding to a
64-aligned data offset, then the tensors, each at a 64-aligned offset from the data offset.
The reader here mirrors the checks of the C++ reader (model/weights_file.cc) so the Python tests
can round-trip files; the server never uses it.
"""
import collections
import json
import struct
import zlib

import numpy as np
import torch

MAGIC = b"DIFFCLON"
VERSION = 1
HEADER_SIZE = 64
ALIGN = 64
DTYPES = {"f32": 4, "f16": 2, "bf16": 2, "i8": 1}
# magic, version, header size, meta off, meta size, data off, data size, crc meta, crc data, 0
_HEADER = struct.Struct("<8sIIQQQQIII")
assert _HEADER.size == 60


class WeightsFormatError(ValueError):
    pass


# An "i8" tensor: int8 values q and one f32 scale per slice along `axis` (value = q * scale).
# write() stores q as NAME (dtype i8, with "scale" and "scale_axis" in its entry) and the
# scales as the f32 tensor NAME.scale.
Int8Tensor = collections.namedtuple("Int8Tensor", "q scale axis")


def quantize_int8(array, axis):
    """Symmetric per-slice int8 of a float array: scale = max |x| / 127 over each slice along
    `axis` (1 for an all-zero slice), q = round(x / scale) in [-127, 127]."""
    a = np.asarray(array, dtype=np.float32)
    others = tuple(d for d in range(a.ndim) if d != axis)
    peak = np.abs(a).max(axis=others) if others else np.abs(a)
    scale = np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)
    shape = [1] * a.ndim
    shape[axis] = -1
    q = np.clip(np.rint(a / scale.reshape(shape)), -127, 127).astype(np.int8)
    return Int8Tensor(q, scale, axis)


def dequantize_int8(t):
    shape = [1] * t.q.ndim
    shape[t.axis] = -1
    return t.q.astype(np.float32) * t.scale.reshape(shape)


def _align(n):
    return (n + ALIGN - 1) // ALIGN * ALIGN


def to_bf16_bits(a):
    """float32 -> bfloat16 bit patterns (uint16), round to nearest even, via torch's conversion."""
    t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    return t.to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)


def bf16_bits_to_f32(bits):
    return (np.asarray(bits, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)


def encode(array, dtype):
    """Bytes of `array` (any float array) stored as `dtype`; refuses values that overflow."""
    if dtype == "i8":
        if not isinstance(array, Int8Tensor) or array.q.dtype != np.int8:
            raise WeightsFormatError("an i8 tensor must be an Int8Tensor of int8 values")
        return memoryview(np.ascontiguousarray(array.q)).cast("B")
    a = np.ascontiguousarray(array, dtype=np.float32)
    if not np.all(np.isfinite(a)):
        raise WeightsFormatError("tensor has non-finite values")
    if dtype == "f32":
        out = a.astype("<f4", copy=False)
    elif dtype == "f16":
        with np.errstate(over="ignore"):  # reported below, with the tensor's name
            out = a.astype("<f2")
        if not np.all(np.isfinite(out)):
            raise WeightsFormatError("tensor overflows float16 (|x| > 65504)")
    elif dtype == "bf16":
        out = to_bf16_bits(a).astype("<u2")
        if not np.all(np.isfinite(bf16_bits_to_f32(out))):
            raise WeightsFormatError("tensor overflows bfloat16")
    else:
        raise WeightsFormatError(f"unknown dtype {dtype!r} (expected f32, f16, bf16 or i8)")
    # A byte view, not a copy: the full model is written without duplicating it in memory.
    return memoryview(np.ascontiguousarray(out)).cast("B")


def write(path, metadata, tensors):
    """Writes `path`. `metadata` is the JSON object without "tensors"; `tensors` is a list of
    (name, array, dtype), an "i8" one with an Int8Tensor as its array (its scales follow it as
    NAME.scale). The "tensors" table (offsets, nbytes) is added here."""
    expanded = []
    for name, array, dtype in tensors:
        expanded.append((name, array, dtype))
        if dtype == "i8" and isinstance(array, Int8Tensor):
            expanded.append((f"{name}.scale", array.scale, "f32"))
    tensors = expanded
    names = [name for name, _, _ in tensors]
    if len(set(names)) != len(names):
        dups = sorted({n for n in names if names.count(n) > 1})
        raise WeightsFormatError(f"duplicate tensor names: {dups}")
    blobs, table, offset = [], [], 0
    for name, array, dtype in tensors:
        try:
            blob = encode(array, dtype)
        except WeightsFormatError as e:
            raise WeightsFormatError(f"{name}: {e}") from None
        offset = _align(offset)
        shape = np.shape(array.q if dtype == "i8" else array)
        entry = {"name": name, "dtype": dtype, "shape": [int(s) for s in shape],
                 "offset": offset, "nbytes": len(blob)}
        if dtype == "i8":
            entry.update({"scale": f"{name}.scale", "scale_axis": int(array.axis)})
        table.append(entry)
        blobs.append((offset, blob))
        offset += len(blob)
    data_size = offset
    meta = dict(metadata)
    meta["tensors"] = table
    meta_bytes = json.dumps(meta, indent=1, allow_nan=False).encode("utf-8")
    data_offset = _align(HEADER_SIZE + len(meta_bytes))

    # The data region as chunks (alignment padding, tensor bytes): CRC'd and written in place
    # rather than copied into one buffer (the full model is ~475 MB).
    chunks, end = [], 0
    for off, blob in blobs:
        chunks += [b"\0" * (off - end), blob]
        end = off + len(blob)
    crc_data = 0
    for chunk in chunks:
        crc_data = zlib.crc32(chunk, crc_data)
    head = _HEADER.pack(MAGIC, VERSION, HEADER_SIZE, HEADER_SIZE, len(meta_bytes), data_offset,
                        data_size, zlib.crc32(meta_bytes), crc_data, 0)
    head += struct.pack("<I", zlib.crc32(head))
    with open(path, "wb") as f:
        f.write(head)
        f.write(meta_bytes)
        f.write(b"\0" * (data_offset - HEADER_SIZE - len(meta_bytes)))
        for chunk in chunks:
            f.write(chunk)
    return meta


def read(path, widen=True):
    """Reads and validates `path` -> (metadata, {name: array}). f16/bf16 are widened to float32
    (i8 dequantized with its scales) when `widen`, else returned as their raw uint16/float16
    arrays (i8 as Int8Tensor)."""
    with open(path, "rb") as f:
        buf = f.read()

    def fail(msg):
        raise WeightsFormatError(f"{path}: {msg}")

    if len(buf) < HEADER_SIZE:
        fail(f"file is {len(buf)} bytes, shorter than the {HEADER_SIZE}-byte header")
    (magic, version, hsize, moff, msize, doff, dsize, crc_m, crc_d, _reserved) = \
        _HEADER.unpack_from(buf)
    (crc_h,) = struct.unpack_from("<I", buf, 60)
    if magic != MAGIC:
        fail(f"bad magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        fail(f"unknown version {version}, expected {VERSION}")
    if crc_h != zlib.crc32(buf[:60]):
        fail("header checksum mismatch")
    if hsize != HEADER_SIZE or moff != HEADER_SIZE:
        fail(f"header size {hsize} / metadata offset {moff}, expected {HEADER_SIZE}")
    if doff % ALIGN or doff < moff + msize:
        fail(f"data offset {doff} misaligned or inside the metadata")
    if doff + dsize != len(buf):
        fail(f"file size {len(buf)}, header says {doff + dsize}")
    meta_bytes = buf[moff:moff + msize]
    if zlib.crc32(meta_bytes) != crc_m:
        fail("metadata checksum mismatch")
    data = buf[doff:doff + dsize]
    if zlib.crc32(data) != crc_d:
        fail("data checksum mismatch")
    meta = json.loads(meta_bytes.decode("utf-8"))

    out = {}
    for t in meta["tensors"]:
        name, dtype, shape, off, nbytes = (t["name"], t["dtype"], t["shape"], t["offset"],
                                           t["nbytes"])
        if name in out:
            fail(f"duplicate tensor {name}")
        if dtype not in DTYPES:
            fail(f"tensor {name}: unknown dtype {dtype!r}")
        if off % ALIGN:
            fail(f"tensor {name}: offset {off} not a multiple of {ALIGN}")
        if nbytes != int(np.prod(shape, dtype=np.int64)) * DTYPES[dtype]:
            fail(f"tensor {name}: nbytes {nbytes} disagrees with shape {shape} and {dtype}")
        if off + nbytes > dsize:
            fail(f"tensor {name}: outside the data region")
        raw = data[off:off + nbytes]
        if dtype == "f32":
            arr = np.frombuffer(raw, "<f4").astype(np.float32)
        elif dtype == "f16":
            arr = np.frombuffer(raw, "<f2")
            arr = arr.astype(np.float32) if widen else arr.copy()
        elif dtype == "i8":
            arr = np.frombuffer(raw, np.int8).copy()
        else:
            arr = np.frombuffer(raw, "<u2")
            arr = bf16_bits_to_f32(arr) if widen else arr.copy()
        out[name] = arr.reshape(shape)
    for t in meta["tensors"]:
        if t["dtype"] != "i8":
            continue
        name, scale, axis = t["name"], out.get(t.get("scale")), t.get("scale_axis")
        if (scale is None or not isinstance(axis, int) or not 0 <= axis < out[name].ndim
                or scale.shape != (out[name].shape[axis],) or not np.all(scale > 0)):
            fail(f"tensor {name}: its scale tensor {t.get('scale')!r} is missing or is not "
                 f"[shape[scale_axis]] positive values")
        q = Int8Tensor(out[name], scale, axis)
        out[name] = dequantize_int8(q) if widen else q
    return meta, out
