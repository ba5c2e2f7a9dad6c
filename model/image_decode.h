// JPEG and PNG decoding into 8-bit RGB with libjpeg-turbo and libpng, giving the pixels PIL 9.4
// gives for Image.open(f).convert("RGB") (what the encoder was trained on) and OpenCV 4.6's
// imdecode(IMREAD_COLOR | IMREAD_IGNORE_ORIENTATION) gave before:
//
// - JPEG: libjpeg's defaults, as PIL uses them (ISLOW DCT, fancy upsampling); EXIF orientation
//   ignored; grayscale expanded to three equal channels; CMYK and YCCK converted as PIL does
//   (Adobe's inverted CMYK, then PIL's cmyk2rgb). Any libjpeg warning is an error: data that
//   ends before the image does ("truncated"; libjpeg alone would pad the rest with gray), and
//   damage libjpeg would paper over ("corrupt": a bad Huffman code, extraneous bytes, a lost
//   sync), which PIL and OpenCV decode into a partly garbage image.
// - PNG: grayscale (any depth) and palettes expanded to RGB, alpha and tRNS dropped, not
//   composited; 16-bit samples reduced to their high byte (libpng's strip_16, as OpenCV did;
//   PIL clips 16-bit grayscale instead, which no camera sends); interlaced images
//   de-interlaced. The whole file must be there, up to IEND, and any libpng warning but one
//   about an ancillary chunk (which the RGB does not use: a colour profile, text) is an error.
//
// Untrusted bytes: every libjpeg and libpng error returns here as a status (their handlers
// longjmp back; none can exit or abort the process), and a progressive JPEG may have at most
// kMaxJpegScans scans, so a hostile one cannot make the decoder loop over the image for long.
// The caller (DecodeImage, model/preprocess.h) has read the header with ProbeImage and checked
// the size against its limits; these decoders refuse data whose own header disagrees with it.
#ifndef DIFFCLONE_MODEL_IMAGE_DECODE_H_
#define DIFFCLONE_MODEL_IMAGE_DECODE_H_

#include <string_view>

#include "absl/status/statusor.h"
#include "model/preprocess.h"

namespace diffclone {

// libjpeg-turbo's recommended limit (TJPARAM_SCANLIMIT); encoders write about 10.
inline constexpr int kMaxJpegScans = 500;

// Decode the JPEG or PNG `encoded_bytes` whose header ProbeImage read as `header`.
absl::StatusOr<RgbImage> DecodeJpeg(std::string_view encoded_bytes, const ImageHeader& header);
absl::StatusOr<RgbImage> DecodePng(std::string_view encoded_bytes, const ImageHeader& header);

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_IMAGE_DECODE_H_
