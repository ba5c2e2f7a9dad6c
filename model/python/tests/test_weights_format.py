"""The .bin writer against docs/weights-format.md, and its reader."""
import json
import os
import struct
import tempfile
import unittest
import zlib

import numpy as np

import weights_format as wf


def slurp(path):
    with open(path, "rb") as f:
        return f.read()


def spit(path, data):
    with open(path, "wb") as f:
        f.write(data)


def bf16_reference(a):
    """Round-to-nearest-even on the bit pattern, independently of torch."""
    u = np.asarray(a, np.float32).view(np.uint32).astype(np.uint64)
    return ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)


class RoundTripTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.TemporaryDirectory()
        self.path = os.path.join(self.dir.name, "m.bin")
        rng = np.random.default_rng(0)
        self.tensors = [("a.weight", rng.standard_normal((5, 3, 2)).astype(np.float32), "f16"),
                        ("a.bias", rng.standard_normal(5).astype(np.float32), "f32"),
                        ("b.weight", rng.standard_normal((7, 9)).astype(np.float32), "bf16"),
                        ("c", np.float32([1.5]), "f32")]
        self.meta = {"format": "diffclone-weights", "task": "pour", "name": "t"}

    def tearDown(self):
        self.dir.cleanup()

    def test_header_layout(self):
        wf.write(self.path, self.meta, self.tensors)
        buf = slurp(self.path)
        self.assertEqual(buf[:8], b"DIFFCLON")
        ver, hsize, moff, msize, doff, dsize, crc_m, crc_d, res, crc_h = struct.unpack_from("<IIQQQQIIII", buf, 8)
        self.assertEqual((ver, hsize, moff, res), (1, 64, 64, 0))
        self.assertEqual(doff % 64, 0)
        self.assertGreaterEqual(doff, 64 + msize)
        self.assertEqual(len(buf), doff + dsize)
        self.assertEqual(crc_h, zlib.crc32(buf[:60]))
        self.assertEqual(crc_m, zlib.crc32(buf[64:64 + msize]))
        self.assertEqual(crc_d, zlib.crc32(buf[doff:]))
        self.assertTrue(all(b == 0 for b in buf[64 + msize:doff]))
        meta = json.loads(buf[64:64 + msize].decode("utf-8"))
        for entry, (name, array, dtype) in zip(meta["tensors"], self.tensors):
            self.assertEqual(entry["name"], name)
            self.assertEqual(entry["dtype"], dtype)
            self.assertEqual(entry["shape"], list(array.shape))
            self.assertEqual(entry["offset"] % 64, 0)
            self.assertEqual(entry["nbytes"], array.size * wf.DTYPES[dtype])

    def test_round_trip(self):
        wf.write(self.path, self.meta, self.tensors)
        meta, t = wf.read(self.path)
        self.assertEqual(meta["task"], "pour")
        np.testing.assert_array_equal(t["a.bias"], self.tensors[1][1])
        np.testing.assert_array_equal(t["a.weight"], self.tensors[0][1].astype(np.float16).astype(np.float32))
        np.testing.assert_array_equal(t["c"], [1.5])
        _, raw = wf.read(self.path, widen=False)
        np.testing.assert_array_equal(raw["b.weight"], bf16_reference(self.tensors[2][1]))

    def test_bf16_rounds_to_nearest_even(self):
        # 1 + 2^-8 is a tie between 1 and 1 + 2^-7: even (1.0) wins; just above it rounds up.
        vals = np.float32([1.0 + 2 ** -8, 1.0 + 2 ** -8 + 2 ** -20, 1.0 + 3 * 2 ** -8, -2.5e-3, 3.3e38])
        bits = wf.to_bf16_bits(vals)
        np.testing.assert_array_equal(bits, bf16_reference(vals))
        self.assertEqual(wf.bf16_bits_to_f32(bits)[0], 1.0)
        self.assertEqual(wf.bf16_bits_to_f32(bits)[1], 1.0 + 2 ** -7)
        self.assertEqual(wf.bf16_bits_to_f32(bits)[2], 1.0 + 2 ** -6)  # tie, odd below: up

    def test_int8_round_trip(self):
        rng = np.random.default_rng(1)
        w = rng.standard_normal((4, 6, 3)).astype(np.float32)
        w[2] = 0  # An all-zero channel still gets a positive scale.
        for axis in (0, 1):
            q = wf.quantize_int8(w, axis)
            self.assertEqual(q.q.dtype, np.int8)
            self.assertEqual(q.scale.shape, (w.shape[axis],))
            self.assertTrue(np.all(q.scale > 0))
            self.assertEqual(int(np.abs(q.q).max()), 127)
            shape = [1, 1, 1]
            shape[axis] = -1
            # Within half a step of each channel's scale.
            self.assertTrue(np.all(np.abs(wf.dequantize_int8(q) - w)
                                   <= 0.5001 * q.scale.reshape(shape)))
            wf.write(self.path, self.meta, [("w", q, "i8"), ("b", np.ones(3, np.float32), "f32")])
            meta, t = wf.read(self.path)
            entry = meta["tensors"][0]
            self.assertEqual((entry["dtype"], entry["scale"], entry["scale_axis"]), ("i8", "w.scale", axis))
            self.assertEqual(entry["nbytes"], w.size)
            np.testing.assert_array_equal(t["w"], wf.dequantize_int8(q))
            np.testing.assert_array_equal(t["w.scale"], q.scale)
            _, raw = wf.read(self.path, widen=False)
            np.testing.assert_array_equal(raw["w"].q, q.q)
        with self.assertRaisesRegex(wf.WeightsFormatError, "Int8Tensor"):
            wf.write(self.path, {}, [("x", np.zeros(3, np.float32), "i8")])

    def test_corruption_is_detected(self):
        wf.write(self.path, self.meta, self.tensors)
        buf = bytearray(slurp(self.path))
        for pos, what in ((3, "magic"), (20, "header checksum"), (70, "metadata checksum"),
                          (len(buf) - 1, "data checksum")):
            bad = bytearray(buf)
            bad[pos] ^= 0x01
            spit(self.path, bad)
            with self.assertRaisesRegex(wf.WeightsFormatError, what):
                wf.read(self.path)
        spit(self.path, buf[:-1])
        with self.assertRaisesRegex(wf.WeightsFormatError, "file size"):
            wf.read(self.path)

    def test_writer_refuses(self):
        with self.assertRaisesRegex(wf.WeightsFormatError, "duplicate"):
            wf.write(self.path, {}, [("x", np.zeros(1), "f32"), ("x", np.zeros(1), "f32")])
        with self.assertRaisesRegex(wf.WeightsFormatError, "float16"):
            wf.write(self.path, {}, [("x", np.float32([1e5]), "f16")])
        with self.assertRaisesRegex(wf.WeightsFormatError, "non-finite"):
            wf.write(self.path, {}, [("x", np.float32([np.nan]), "f32")])
        with self.assertRaisesRegex(wf.WeightsFormatError, "dtype"):
            wf.write(self.path, {}, [("x", np.zeros(1), "f64")])


if __name__ == "__main__":
    unittest.main()
