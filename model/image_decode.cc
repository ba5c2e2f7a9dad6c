#include "model/image_decode.h"

#include <csetjmp>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <vector>

// jpeglib.h wants size_t and FILE declared before it (<cstddef>, <cstdio>), and jerror.h (its
// message codes) comes after it.
#include <jpeglib.h>

#include <jerror.h>
#include <png.h>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

// Both libraries report errors through callbacks that must not return; these longjmp back to
// a setjmp in RunJpeg or RunPng. Those two functions and the callbacks hold no local object
// with a destructor (a longjmp over one is undefined), and everything they change lives in
// the job structure of the caller, which outlives the jump.

namespace diffclone {
namespace {

// ---------------------------------------------------------------------------------------------
// JPEG.

enum class JpegProblem {
  kNone,
  kCorrupt,
  kTruncated,
  kUnsupported,
  kTooManyScans,
  kMismatch,  // libjpeg reads another size than ProbeImage did.
  kInternal,  // libjpeg does not deliver what it was asked for.
};

struct JpegError {
  jpeg_error_mgr mgr;  // First: libjpeg hands the callbacks a pointer to it.
  std::jmp_buf jump;
  JpegProblem problem = JpegProblem::kNone;
  char message[JMSG_LENGTH_MAX] = {};
};

struct JpegJob {
  jpeg_decompress_struct cinfo;
  JpegError error;
  jpeg_progress_mgr progress;
  std::string_view bytes;
  ImageHeader header;
  RgbImage* image = nullptr;
  std::vector<uint8_t>* cmyk_row = nullptr;
  int decoded_width = 0;  // kMismatch: what libjpeg read.
  int decoded_height = 0;
};

[[noreturn]] void JpegFail(j_common_ptr cinfo, JpegProblem problem) {
  auto* error = reinterpret_cast<JpegError*>(cinfo->err);
  error->problem = problem;
  (*cinfo->err->format_message)(cinfo, error->message);
  std::longjmp(error->jump, 1);
}

// Replaces libjpeg's default, which prints the message and calls exit().
[[noreturn]] void JpegErrorExit(j_common_ptr cinfo) {
  switch (cinfo->err->msg_code) {
    case JERR_SOF_UNSUPPORTED:
    case JERR_BAD_PRECISION:
    case JERR_CONVERSION_NOTIMPL:
    case JERR_NOT_COMPILED:
    case JERR_ARITH_NOTIMPL:
    case JERR_NOTIMPL:
      JpegFail(cinfo, JpegProblem::kUnsupported);
    default:
      JpegFail(cinfo, JpegProblem::kCorrupt);
  }
}

// Warnings (level -1) and trace messages, which libjpeg's default prints to stderr. Every
// warning is an error here, as under TurboJPEG's TJFLAG_STOPONWARNING: libjpeg warns of damage
// it then papers over (data that ends early padded with gray, a bad Huffman code or a lost
// sync decoded as garbage), and a robot must not be driven from the half image that results.
// Two warnings are about metadata the decoded RGB never uses, and are ignored: an unknown JFIF
// revision and a damaged ICC profile marker.
void JpegEmitMessage(j_common_ptr cinfo, int msg_level) {
  if (msg_level >= 0) return;
  const int code = cinfo->err->msg_code;
  if (code == JWRN_JFIF_MAJOR || code == JWRN_BOGUS_ICC) return;
  JpegFail(cinfo, code == JWRN_JPEG_EOF ? JpegProblem::kTruncated : JpegProblem::kCorrupt);
}

// Called between the scans of a multi-scan (progressive) JPEG, as djpeg's -maxscans does.
void JpegProgress(j_common_ptr cinfo) {
  if (!cinfo->is_decompressor) return;
  if (reinterpret_cast<j_decompress_ptr>(cinfo)->input_scan_number <= kMaxJpegScans) return;
  auto* error = reinterpret_cast<JpegError*>(cinfo->err);
  error->problem = JpegProblem::kTooManyScans;
  std::longjmp(error->jump, 1);
}

// PIL reads a CMYK JPEG as Adobe's inverted CMYK (rawmode "CMYK;I") and converts it with
// cmyk2rgb: nk = 255 - k, out = nk - nk * c / 255 (rounded as its MULDIV255). With the stored
// (inverted) samples C = 255 - c and K = 255 - k: nk = K, out = K - K * (255 - C) / 255.
int MulDiv255(int a, int b) {
  const int t = a * b + 128;
  return ((t >> 8) + t) >> 8;
}

void CmykToRgb(const uint8_t* in, uint8_t* out, int width) {
  for (int x = 0; x < width; ++x, in += 4, out += 3) {
    const int nk = in[3];
    for (int c = 0; c < 3; ++c) out[c] = static_cast<uint8_t>(nk - MulDiv255(255 - in[c], nk));
  }
}

// True when decoded; false with job->error saying why.
bool RunJpeg(JpegJob* job) {
  j_decompress_ptr cinfo = &job->cinfo;
  if (setjmp(job->error.jump) != 0) return false;
  jpeg_create_decompress(cinfo);
  cinfo->progress = &job->progress;
  jpeg_mem_src(cinfo, reinterpret_cast<const unsigned char*>(job->bytes.data()),
               static_cast<unsigned long>(job->bytes.size()));
  jpeg_read_header(cinfo, TRUE);  // Tables only, without an image: an error.
  if (cinfo->image_width != static_cast<JDIMENSION>(job->header.width) ||
      cinfo->image_height != static_cast<JDIMENSION>(job->header.height)) {
    job->error.problem = JpegProblem::kMismatch;
    job->decoded_width = static_cast<int>(cinfo->image_width);
    job->decoded_height = static_cast<int>(cinfo->image_height);
    return false;
  }
  // libjpeg converts YCCK to CMYK itself; grayscale and YCbCr it converts to RGB.
  const bool cmyk = cinfo->jpeg_color_space == JCS_CMYK || cinfo->jpeg_color_space == JCS_YCCK;
  cinfo->out_color_space = cmyk ? JCS_CMYK : JCS_RGB;
  // libjpeg's defaults, said out loud: what PIL decodes with.
  cinfo->dct_method = JDCT_ISLOW;
  cinfo->do_fancy_upsampling = TRUE;
  jpeg_start_decompress(cinfo);
  const int width = static_cast<int>(cinfo->output_width);
  const int height = static_cast<int>(cinfo->output_height);
  if (width != job->header.width || height != job->header.height ||
      cinfo->output_components != (cmyk ? 4 : 3)) {
    job->error.problem = JpegProblem::kInternal;
    std::snprintf(job->error.message, sizeof(job->error.message),
                  "libjpeg outputs %dx%d with %d components", width, height,
                  cinfo->output_components);
    return false;
  }
  RgbImage* image = job->image;
  image->width = width;
  image->height = height;
  image->data.resize(static_cast<size_t>(width) * height * 3);
  if (cmyk) job->cmyk_row->resize(static_cast<size_t>(width) * 4);
  while (cinfo->output_scanline < cinfo->output_height) {
    uint8_t* out = image->data.data() + static_cast<size_t>(cinfo->output_scanline) * width * 3;
    JSAMPROW row = cmyk ? job->cmyk_row->data() : out;
    if (jpeg_read_scanlines(cinfo, &row, 1) != 1) {  // Only a suspending source returns 0.
      job->error.problem = JpegProblem::kInternal;
      std::snprintf(job->error.message, sizeof(job->error.message),
                    "libjpeg returned no row at row %u", cinfo->output_scanline);
      return false;
    }
    if (cmyk) CmykToRgb(row, out, width);
  }
  jpeg_finish_decompress(cinfo);  // Reads up to EOI: a file cut after the scan is refused too.
  return true;
}

// ---------------------------------------------------------------------------------------------
// PNG.

enum class PngProblem {
  kNone,
  kCorrupt,
  kTruncated,
  kMismatch,  // libpng reads another size than ProbeImage did.
  kInternal,  // The transformations do not give 3 8-bit channels.
};

struct PngJob {
  png_structp png = nullptr;
  png_infop info = nullptr;
  std::string_view bytes;
  size_t offset = 0;
  ImageHeader header;
  RgbImage* image = nullptr;
  std::vector<png_bytep>* rows = nullptr;
  PngProblem problem = PngProblem::kNone;
  char message[256] = {};
  uint32_t decoded_width = 0;  // kMismatch: what libpng read.
  uint32_t decoded_height = 0;
};

// Replaces libpng's default, which prints the message before its longjmp (or abort()).
[[noreturn]] void PngError(png_structp png, png_const_charp message) {
  auto* job = static_cast<PngJob*>(png_get_error_ptr(png));
  if (job->problem == PngProblem::kNone) job->problem = PngProblem::kCorrupt;
  std::snprintf(job->message, sizeof(job->message), "%s", message);
  png_longjmp(png, 1);
}

// libpng goes on after a warning; its default prints them. A warning about an ancillary chunk
// ("iCCP: known incorrect sRGB profile", a text chunk's bad CRC: libpng prefixes the chunk's
// name, which starts with a lowercase letter) concerns data the decoded RGB never uses, and is
// ignored. Any other (too much image data, a benign error in a critical chunk) means the
// pixels may not be the camera's: an error.
void PngWarning(png_structp png, png_const_charp message) {
  const bool ancillary =
      std::strlen(message) > 5 && message[4] == ':' && message[0] >= 'a' && message[0] <= 'z';
  if (!ancillary) PngError(png, message);
}

void PngRead(png_structp png, png_bytep out, size_t length) {
  auto* job = static_cast<PngJob*>(png_get_io_ptr(png));
  if (length > job->bytes.size() - job->offset) {
    job->problem = PngProblem::kTruncated;
    png_error(png, "the data ends before IEND");
  }
  std::memcpy(out, job->bytes.data() + job->offset, length);
  job->offset += length;
}

// True when decoded; false with job->problem saying why.
bool RunPng(PngJob* job) {
  png_structp png = job->png;
  png_infop info = job->info;
  if (setjmp(png_jmpbuf(png)) != 0) return false;
  png_set_read_fn(png, job, PngRead);
  png_read_info(png, info);
  png_uint_32 width = 0;
  png_uint_32 height = 0;
  int bit_depth = 0;
  int color_type = 0;
  png_get_IHDR(png, info, &width, &height, &bit_depth, &color_type, nullptr, nullptr, nullptr);
  if (width != static_cast<png_uint_32>(job->header.width) ||
      height != static_cast<png_uint_32>(job->header.height)) {
    job->problem = PngProblem::kMismatch;
    job->decoded_width = width;
    job->decoded_height = height;
    return false;
  }
  // OpenCV 4.6's transformations for IMREAD_COLOR, but RGB where it asked for BGR.
  if (bit_depth == 16) png_set_strip_16(png);
  png_set_strip_alpha(png);
  if (color_type == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  if ((color_type & PNG_COLOR_MASK_COLOR) == 0) {
    if (bit_depth < 8) png_set_expand_gray_1_2_4_to_8(png);
    png_set_gray_to_rgb(png);
  }
  png_set_interlace_handling(png);
  png_read_update_info(png, info);
  if (png_get_channels(png, info) != 3 || png_get_bit_depth(png, info) != 8 ||
      png_get_rowbytes(png, info) != size_t{width} * 3) {
    job->problem = PngProblem::kInternal;
    std::snprintf(job->message, sizeof(job->message),
                  "libpng outputs %d channels of %d bits from color type %d, bit depth %d",
                  png_get_channels(png, info), png_get_bit_depth(png, info), color_type, bit_depth);
    return false;
  }
  RgbImage* image = job->image;
  image->width = static_cast<int>(width);
  image->height = static_cast<int>(height);
  image->data.resize(size_t{width} * height * 3);
  job->rows->resize(height);
  for (png_uint_32 y = 0; y < height; ++y) {
    (*job->rows)[y] = image->data.data() + size_t{y} * width * 3;
  }
  png_read_image(png, job->rows->data());
  png_read_end(png, nullptr);
  return true;
}

}  // namespace

absl::StatusOr<RgbImage> DecodeJpeg(std::string_view encoded_bytes, const ImageHeader& header) {
  RgbImage image;
  std::vector<uint8_t> cmyk_row;
  JpegJob job;
  std::memset(&job.cinfo, 0, sizeof(job.cinfo));
  job.cinfo.err = jpeg_std_error(&job.error.mgr);
  job.error.mgr.error_exit = JpegErrorExit;
  job.error.mgr.emit_message = JpegEmitMessage;
  job.progress = {};
  job.progress.progress_monitor = JpegProgress;
  job.bytes = encoded_bytes;
  job.header = header;
  job.image = &image;
  job.cmyk_row = &cmyk_row;
  const bool ok = RunJpeg(&job);
  jpeg_destroy_decompress(&job.cinfo);  // Also after a failed jpeg_create_decompress.
  if (ok) return image;
  const size_t n = encoded_bytes.size();
  switch (job.error.problem) {
    case JpegProblem::kTruncated:
      return absl::InvalidArgumentError(
          absl::StrCat("JPEG data truncated (", n, " bytes): the data ends before the image does"));
    case JpegProblem::kUnsupported:
      return absl::InvalidArgumentError(
          absl::StrCat("unsupported JPEG image (", n, " bytes): ", job.error.message));
    case JpegProblem::kTooManyScans:
      return absl::InvalidArgumentError(absl::StrCat("unsupported JPEG image (", n,
                                                     " bytes): more than ", kMaxJpegScans,
                                                     " progressive scans"));
    case JpegProblem::kMismatch:
      return absl::InvalidArgumentError(absl::StrCat(
          "corrupt JPEG image (", n, " bytes): libjpeg reads its size as ", job.decoded_width, "x",
          job.decoded_height, ", ProbeImage (its first frame header) as ", header.width, "x",
          header.height));
    case JpegProblem::kInternal:
      return absl::InternalError(
          absl::StrCat("decoding a JPEG image (", n, " bytes): ", job.error.message));
    case JpegProblem::kCorrupt:
    case JpegProblem::kNone:
      break;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("corrupt JPEG image (", n, " bytes): ", job.error.message));
}

absl::StatusOr<RgbImage> DecodePng(std::string_view encoded_bytes, const ImageHeader& header) {
  RgbImage image;
  std::vector<png_bytep> rows;
  PngJob job;
  job.bytes = encoded_bytes;
  job.header = header;
  job.image = &image;
  job.rows = &rows;
  job.png = png_create_read_struct(PNG_LIBPNG_VER_STRING, &job, PngError, PngWarning);
  if (job.png != nullptr) job.info = png_create_info_struct(job.png);
  if (job.info == nullptr) {
    png_destroy_read_struct(&job.png, nullptr, nullptr);
    return absl::ResourceExhaustedError("libpng cannot allocate its decoder");
  }
  const bool ok = RunPng(&job);
  png_destroy_read_struct(&job.png, &job.info, nullptr);
  if (ok) return image;
  const size_t n = encoded_bytes.size();
  switch (job.problem) {
    case PngProblem::kTruncated:
      return absl::InvalidArgumentError(
          absl::StrCat("PNG data truncated (", n, " bytes): the data ends before IEND"));
    case PngProblem::kMismatch:
      return absl::InvalidArgumentError(absl::StrCat(
          "corrupt PNG image (", n, " bytes): libpng reads its size as ", job.decoded_width, "x",
          job.decoded_height, ", ProbeImage as ", header.width, "x", header.height));
    case PngProblem::kInternal:
      return absl::InternalError(
          absl::StrCat("decoding a PNG image (", n, " bytes): ", job.message));
    case PngProblem::kCorrupt:
    case PngProblem::kNone:
      break;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("corrupt PNG image (", n, " bytes): ", job.message));
}

}  // namespace diffclone
