#!/usr/bin/python3
"""Makes the small JPEG and PNG files of tests/data/decode/ and MANIFEST.txt, which
DecodeTest in tests/preprocess_test.cc decodes (README.md says what each file covers).

  /usr/bin/python3 tests/data/decode/make_decode_cases.py

Debian's python3 with python3-pil (Pillow 9.4, the decoder the encoder was trained with).

PNGs hold known pixels, the formulas below, which the test computes again; PIL's decoding of
each is checked here to be those pixels, but for 16-bit grayscale, which PIL clips to 255 where
the server keeps the high byte (as OpenCV did). JPEGs are lossy: MANIFEST.txt has the size and
the FNV-1a 64 hash of PIL's Image.open(f).convert("RGB") of each, and of the shipped photos.
"""
import os
import struct
import warnings
import zlib

from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
PHOTOS = os.path.join(HERE, "..", "photos")
W, H = 23, 17  # Odd, so no row or chroma block comes out even.


# --- Known pixels (tests/preprocess_test.cc has the same formulas) -----------------------------

def P(x, y, c):
    return (x * 29 + y * 67 + c * 101 + (x * x * y) % 53) % 256


def alpha(x, y):
    return (x * 53 + y * 31) % 256  # 0 at (0, 0): a transparent pixel keeps its colour.


def low(x, y, c):  # The low byte of a 16-bit sample, whose high byte is P.
    return (x * 13 + y * 7 + c * 5) % 256


PALETTE = [((i * 16 + 3) % 256, (255 - i * 16) % 256, (i * 97) % 256) for i in range(16)]


def index(x, y):
    return (x + 3 * y) % 16


def bit(x, y):
    return 255 if (x + 2 * y) % 3 == 0 else 0


def rgb_of(fn):
    return bytes(v for y in range(H) for x in range(W) for v in fn(x, y))


# --- A PNG writer for what PIL cannot write: 16 bits, Adam7 ------------------------------

ADAM7 = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
         (0, 1, 1, 2)]


def chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_png(path, color_type, bit_depth, samples, interlace=False):
    """samples(x, y) -> list of sample values of one pixel; filter 0 on every row."""
    fmt = ">H" if bit_depth == 16 else ">B"

    def row(y, xs):
        return b"\0" + b"".join(struct.pack(fmt, v) for x in xs for v in samples(x, y))

    if interlace:
        raw = b"".join(row(y, range(x0, W, dx)) for x0, y0, dx, dy in ADAM7
                       if x0 < W for y in range(y0, H, dy))
    else:
        raw = b"".join(row(y, range(W)) for y in range(H))
    ihdr = struct.pack(">IIBBBBB", W, H, bit_depth, color_type, 0, 0, 1 if interlace else 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9))
                + chunk(b"IEND", b""))


def make_pngs():
    rgb = rgb_of(lambda x, y: [P(x, y, c) for c in range(3)])
    gray = rgb_of(lambda x, y: [P(x, y, 0)] * 3)
    cases = {}  # name -> the RGB PIL must decode it to (None: not checked against PIL)

    def pil(name, im, expected, **save):
        im.save(os.path.join(HERE, name), **save)
        cases[name] = expected

    im = Image.frombytes("RGB", (W, H), rgb)
    pil("rgb.png", im, rgb)
    pil("rgb_trns.png", im, rgb, transparency=(P(0, 0, 0), P(0, 0, 1), P(0, 0, 2)))
    pil("gray.png", Image.frombytes("L", (W, H), gray[::3]), gray)
    bits = bytes(bit(x, y) for y in range(H) for x in range(W))
    pil("gray1.png", Image.frombytes("L", (W, H), bits).convert("1"), bytes(v for v in bits
                                                                          for _ in range(3)))
    la = bytes(v for y in range(H) for x in range(W) for v in (P(x, y, 0), alpha(x, y)))
    pil("gray_alpha.png", Image.frombytes("LA", (W, H), la), gray)
    rgba = bytes(v for y in range(H) for x in range(W)
                 for v in [P(x, y, c) for c in range(3)] + [alpha(x, y)])
    pil("rgba.png", Image.frombytes("RGBA", (W, H), rgba), rgb)
    pal = rgb_of(lambda x, y: PALETTE[index(x, y)])
    p = Image.frombytes("P", (W, H), bytes(index(x, y) for y in range(H) for x in range(W)))
    p.putpalette([v for entry in PALETTE for v in entry])
    pil("palette.png", p, pal, bits=8)
    pil("palette4_trns.png", p, pal, bits=4, transparency=bytes(i * 17 for i in range(16)))

    write_png(os.path.join(HERE, "rgb_interlaced.png"), 2, 8,
              lambda x, y: [P(x, y, c) for c in range(3)], interlace=True)
    cases["rgb_interlaced.png"] = rgb
    write_png(os.path.join(HERE, "gray16.png"), 0, 16, lambda x, y: [P(x, y, 0) * 256 + low(x, y, 0)])
    cases["gray16.png"] = None  # PIL: mode I, which convert("RGB") clips to 255.
    write_png(os.path.join(HERE, "rgb16.png"), 2, 16,
              lambda x, y: [P(x, y, c) * 256 + low(x, y, c) for c in range(3)])
    cases["rgb16.png"] = rgb  # PIL's RGB;16B keeps the high byte too.
    write_png(os.path.join(HERE, "rgba16_interlaced.png"), 6, 16,
              lambda x, y: [P(x, y, c) * 256 + low(x, y, c) for c in range(3)]
              + [alpha(x, y) * 257], interlace=True)
    cases["rgba16_interlaced.png"] = rgb

    for name, expected in cases.items():
        with Image.open(os.path.join(HERE, name)) as im:
            assert im.size == (W, H), name
            if expected is not None:
                assert im.convert("RGB").tobytes() == expected, name
    return sorted(cases)


# --- JPEGs: PIL's decoding is the reference ----------------------------------------------------

def make_jpegs():
    src = Image.open(os.path.join(PHOTOS, "chelsea.jpg")).convert("RGB")
    im = src.crop((150, 40, 150 + 135, 40 + 93)).resize((45, 31), Image.LANCZOS)
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 CW to display. Ignored, as PIL's Image.open.
    cases = {
        "rgb420.jpg": (im, dict(quality=90)),
        "rgb422.jpg": (im, dict(quality=90, subsampling=1)),
        "rgb444.jpg": (im, dict(quality=90, subsampling=0)),
        "progressive.jpg": (im, dict(quality=90, progressive=True)),
        "gray.jpg": (im.convert("L"), dict(quality=90)),
        "cmyk.jpg": (im.convert("CMYK"), dict(quality=90)),
        "exif_orientation6.jpg": (im, dict(quality=90, exif=exif.tobytes())),
    }
    for name, (image, save) in cases.items():
        image.save(os.path.join(HERE, name), **save)
    return sorted(cases)


def fnv1a64(data):
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def main():
    # PIL's advice on converting a palette with tRNS to RGBA: not what the server does.
    warnings.filterwarnings("ignore", message="Palette images with Transparency")
    pngs = make_pngs()
    jpegs = make_jpegs()
    lines = ["# name width height fnv1a64(PIL's Image.open(f).convert('RGB').tobytes()), made by",
             "# make_decode_cases.py; ../photos/ are the shipped photos."]
    photos = ["../photos/" + n for n in sorted(os.listdir(PHOTOS)) if n.endswith(".jpg")]
    for name in jpegs + photos:
        with Image.open(os.path.join(HERE, name)) as im:
            data = im.convert("RGB").tobytes()
            lines.append(f"{name} {im.size[0]} {im.size[1]} {fnv1a64(data):016x}")
    with open(os.path.join(HERE, "MANIFEST.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"{len(pngs)} PNGs, {len(jpegs)} JPEGs, {len(photos)} photos in MANIFEST.txt")


if __name__ == "__main__":
    main()
