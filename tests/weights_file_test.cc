// The weights file reader against corrupt, truncated and inconsistent files. Every case must
// be an error that names what is wrong, never a crash.
#include "model/weights_file.h"

#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <limits>
#include <random>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "model/model_config.h"
#include "model/policy.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::HasSubstr;

class WeightsFileTest : public ::testing::Test {
 protected:
  void SetUp() override {
    source_ = testing::FixtureDir("tiny") + "/model.bin";
    bytes_ = testing::ReadFile(source_);
    ASSERT_GT(bytes_.size(), 64u) << "fixture missing: " << source_;
  }

  std::string Write(const std::string& name, const std::string& bytes) {
    return dir_.Write(name, bytes);
  }

  absl::Status OpenStatus(const std::string& bytes) {
    return WeightsFile::Open(Write("case.bin", bytes)).status();
  }

  uint64_t U64(size_t offset) const {
    uint64_t v;
    std::memcpy(&v, bytes_.data() + offset, 8);
    return v;
  }

  std::string WithMetadata(const nlohmann::json& meta) const {
    return testing::WithWeightsMetadata(bytes_, meta);
  }
  nlohmann::json Metadata() const { return testing::WeightsMetadata(bytes_); }

  std::string source_;
  std::string bytes_;
  testing::TempDir dir_;
};

TEST_F(WeightsFileTest, OpensTheExportedFileAndParsesItsConfig) {
  absl::StatusOr<std::unique_ptr<WeightsFile>> file = WeightsFile::Open(source_);
  ASSERT_TRUE(file.ok()) << file.status();
  EXPECT_GT((*file)->tensors().size(), 100u);
  absl::StatusOr<ModelConfig> config = ParseModelConfig((*file)->metadata());
  ASSERT_TRUE(config.ok()) << config.status();
  EXPECT_EQ(config->layout.horizon, 16);
  EXPECT_EQ(config->layout.action_dim, 7);
  EXPECT_EQ(config->unet.global_cond_dim, config->layout.obs_dim());
  for (const TensorInfo& t : (*file)->tensors()) {
    EXPECT_EQ(reinterpret_cast<uintptr_t>((*file)->RawData(t)) % 64, 0u) << t.name;
  }
}

TEST_F(WeightsFileTest, MissingFileNamesThePath) {
  absl::Status s = WeightsFile::Open(dir_ / "nope.bin").status();
  EXPECT_EQ(s.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(s.message(), HasSubstr("nope.bin"));
}

TEST_F(WeightsFileTest, EveryTruncationIsAnError) {
  const size_t data_offset = U64(32);
  for (size_t len : {size_t(0), size_t(7), size_t(63), size_t(64), size_t(100), data_offset - 1,
                     data_offset, data_offset + 1000, bytes_.size() / 2, bytes_.size() - 1}) {
    absl::Status s = OpenStatus(bytes_.substr(0, len));
    EXPECT_FALSE(s.ok()) << "length " << len;
    if (len >= 64) {
      EXPECT_THAT(s.message(), HasSubstr("truncated")) << len << ": " << s;
    }
  }
  absl::Status longer = OpenStatus(bytes_ + "x");
  EXPECT_THAT(longer.message(), HasSubstr("trailing bytes"));
}

TEST_F(WeightsFileTest, HeaderFieldsAreChecked) {
  std::string magic = bytes_;
  magic[0] = 'X';
  EXPECT_THAT(OpenStatus(magic).message(), HasSubstr("wrong magic"));
  std::string version = bytes_;
  version[8] = 2;
  EXPECT_THAT(OpenStatus(version).message(), HasSubstr("version 2"));
  std::string header = bytes_;
  header[20] ^= 1;
  EXPECT_THAT(OpenStatus(header).message(), HasSubstr("header checksum"));
}

TEST_F(WeightsFileTest, BitFlipsAnywhereAreCaught) {
  std::mt19937 rng(7);
  const uint64_t meta_offset = U64(16), data_offset = U64(32);
  for (int i = 0; i < 60; ++i) {
    std::string flipped = bytes_;
    const size_t at = std::uniform_int_distribution<size_t>(0, bytes_.size() - 1)(rng);
    flipped[at] ^= char(1 << (i % 8));
    absl::Status s = OpenStatus(flipped);
    ASSERT_FALSE(s.ok()) << "flip at " << at;
    if (at >= 64 + U64(24) && at < data_offset) {
      EXPECT_THAT(s.message(), HasSubstr("padding")) << at;
    } else if (at >= data_offset) {
      EXPECT_THAT(s.message(), HasSubstr("data checksum")) << at;
    } else if (at >= meta_offset) {
      EXPECT_THAT(s.message(), HasSubstr("metadata checksum")) << at;
    }
  }
}

TEST_F(WeightsFileTest, TensorTableIsChecked) {
  const nlohmann::json meta = Metadata();
  ASSERT_TRUE(WeightsFile::Open(Write("same.bin", WithMetadata(meta))).ok());

  nlohmann::json bad_dtype = meta;
  bad_dtype["tensors"][0]["dtype"] = "f64";
  EXPECT_THAT(OpenStatus(WithMetadata(bad_dtype)).message(), HasSubstr("unknown dtype 'f64'"));

  nlohmann::json bad_bytes = meta;
  bad_bytes["tensors"][1]["nbytes"] = 12;
  const std::string name1 = meta["tensors"][1]["name"];
  absl::Status s = OpenStatus(WithMetadata(bad_bytes));
  EXPECT_THAT(s.message(), HasSubstr(name1));
  EXPECT_THAT(s.message(), HasSubstr("nbytes 12"));

  nlohmann::json huge = meta;
  huge["tensors"][1]["shape"] = {int64_t{1} << 40, int64_t{1} << 40};
  EXPECT_THAT(OpenStatus(WithMetadata(huge)).message(), HasSubstr("is too large"));

  nlohmann::json outside = meta;
  outside["tensors"][2]["offset"] = U64(40) + 64 * 1024;
  EXPECT_THAT(OpenStatus(WithMetadata(outside)).message(), HasSubstr("outside the data region"));

  nlohmann::json misaligned = meta;
  misaligned["tensors"][2]["offset"] = meta["tensors"][2]["offset"].get<uint64_t>() + 4;
  EXPECT_THAT(OpenStatus(WithMetadata(misaligned)).message(), HasSubstr("not 64-byte aligned"));

  nlohmann::json duplicate = meta;
  duplicate["tensors"].push_back(meta["tensors"][0]);
  EXPECT_THAT(OpenStatus(WithMetadata(duplicate)).message(), HasSubstr("appears twice"));

  EXPECT_THAT(OpenStatus(WithMetadata(nlohmann::json::array())).message(),
              HasSubstr("not a JSON object"));
}

TEST_F(WeightsFileTest, GetChecksNamesAndShapes) {
  absl::StatusOr<std::unique_ptr<WeightsFile>> file = WeightsFile::Open(source_);
  ASSERT_TRUE(file.ok()) << file.status();
  const TensorInfo& first = (*file)->tensors().front();
  absl::StatusOr<TensorRef> ok = (*file)->Get(first.name, first.shape);
  ASSERT_TRUE(ok.ok()) << ok.status();
  Shape wrong = first.shape;
  wrong[0] += 1;
  absl::Status s = (*file)->Get(first.name, wrong).status();
  EXPECT_THAT(s.message(), HasSubstr(first.name));
  EXPECT_THAT(s.message(), HasSubstr("expected " + ShapeString(wrong)));
  EXPECT_THAT(s.message(), HasSubstr("has shape " + ShapeString(first.shape)));
  EXPECT_EQ((*file)->Get("unet.nope", {1}).status().code(), absl::StatusCode::kNotFound);
  absl::Status unused = (*file)->CheckAllUsed();
  EXPECT_THAT(unused.message(), HasSubstr("unexpected tensor"));
  EXPECT_THAT(std::string(unused.message()), ::testing::Not(HasSubstr(first.name + ",")));
}

TEST_F(WeightsFileTest, HalfPrecisionFilesWidenToTheSameValues) {
  absl::StatusOr<std::unique_ptr<WeightsFile>> f32 = WeightsFile::Open(source_);
  absl::StatusOr<std::unique_ptr<WeightsFile>> f16 =
      WeightsFile::Open(testing::FixtureDir("tiny") + "/model_f16.bin");
  absl::StatusOr<std::unique_ptr<WeightsFile>> bf16 =
      WeightsFile::Open(testing::FixtureDir("tiny") + "/model_bf16.bin");
  ASSERT_TRUE(f32.ok() && f16.ok() && bf16.ok());
  int checked = 0;
  for (const TensorInfo& t : (*f32)->tensors()) {
    const TensorInfo* h = (*f16)->Find(t.name);
    ASSERT_NE(h, nullptr) << t.name;
    if (h->dtype == DType::kF32) continue;
    ++checked;
    TensorRef a = *(*f32)->Get(t.name, t.shape);
    TensorRef b = *(*f16)->Get(t.name, t.shape);
    TensorRef c = *(*bf16)->Get(t.name, t.shape);
    for (int64_t i = 0; i < a.numel(); ++i) {
      ASSERT_NEAR(b.data[i], a.data[i], std::abs(a.data[i]) * 1e-3 + 1e-7)
          << t.name << "[" << i << "]";
      ASSERT_NEAR(c.data[i], a.data[i], std::abs(a.data[i]) * 8e-3 + 1e-30)
          << t.name << "[" << i << "]";
    }
  }
  EXPECT_GT(checked, 10);
}

// An int8 file: every i8 tensor dequantizes (q * its channel's scale) to within half a
// quantization step of the f32 file's value, and its scales are checked behind the checksums.
TEST_F(WeightsFileTest, Int8FilesDequantizeWithinHalfAStepAndCheckTheirScales) {
  const std::string int8_path = testing::FixtureDir("tiny") + "/model_int8.bin";
  absl::StatusOr<std::unique_ptr<WeightsFile>> f32 = WeightsFile::Open(source_);
  absl::StatusOr<std::unique_ptr<WeightsFile>> i8 = WeightsFile::Open(int8_path);
  ASSERT_TRUE(f32.ok() && i8.ok()) << i8.status();
  int checked = 0;
  for (const TensorInfo& t : (*i8)->tensors()) {
    if (t.dtype != DType::kI8) continue;
    ++checked;
    ASSERT_NE(t.scale, nullptr) << t.name;
    int64_t inner = 1;
    for (size_t d = t.scale_axis + 1; d < t.shape.size(); ++d) inner *= t.shape[d];
    TensorRef want = *(*f32)->Get(t.name, t.shape);
    TensorRef got = *(*i8)->Get(t.name, t.shape);
    const float* scales = (*i8)->Scales(t);
    for (int64_t i = 0; i < want.numel(); ++i) {
      const float scale = scales[(i / inner) % t.shape[t.scale_axis]];
      ASSERT_NEAR(got.data[i], want.data[i], 0.5001f * scale) << t.name << "[" << i << "]";
    }
  }
  EXPECT_GT(checked, 10);
  // The whole model builds from it (the scales count as used with their tensors).
  EXPECT_TRUE(Policy::Load(int8_path).ok());

  const std::string bytes = testing::ReadFile(int8_path);
  const nlohmann::json meta = testing::WeightsMetadata(bytes);
  // The first i8 U-Net tensor's entry: its axes differ in size, so a scale tensor along
  // another axis has the wrong shape (an encoder conv's [c, c, 3, 3] has two that fit).
  size_t conv = 0;
  while (meta["tensors"][conv]["dtype"] != "i8" ||
         meta["tensors"][conv]["name"].get<std::string>().rfind("unet.", 0) != 0) {
    ++conv;
  }
  const std::string name = meta["tensors"][conv]["name"];
  auto refusal = [&](const std::function<void(nlohmann::json&)>& edit) {
    nlohmann::json m = meta;
    edit(m);
    return std::string(WeightsFile::Open(Write("case.bin", testing::WithWeightsMetadata(bytes, m)))
                           .status()
                           .message());
  };
  auto entry_of = [&](const nlohmann::json& m, const std::string& tensor) {
    for (const nlohmann::json& e : m["tensors"]) {
      if (e["name"] == tensor) return e;
    }
    return nlohmann::json();
  };
  // Its scales replaced by another tensor: missing, the wrong shape, or values that are not
  // positive (the layer's bias, which has negative entries).
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv]["scale"] = "unet.nope"; }),
              ::testing::AllOf(HasSubstr(name), HasSubstr("'unet.nope' is missing")));
  const std::string bias = name.substr(0, name.size() - std::string("weight").size()) + "bias";
  ASSERT_FALSE(entry_of(meta, bias).is_null()) << bias;
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv]["scale"] = bias; }),
              ::testing::AllOf(HasSubstr(name), HasSubstr("must be positive")));
  EXPECT_THAT(refusal([&](nlohmann::json& m) {
                m["tensors"][conv]["scale"] = meta["tensors"][0]["name"];  // Another shape.
              }),
              ::testing::AllOf(HasSubstr(name), HasSubstr("expected f32")));
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv]["scale_axis"] = 9; }),
              ::testing::AllOf(HasSubstr(name), HasSubstr("'scale_axis' is not an axis")));
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv]["scale_axis"] = "0"; }),
              HasSubstr("'scale_axis' is not an axis"));
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv].erase("scale"); }),
              ::testing::AllOf(HasSubstr(name), HasSubstr("every i8 tensor has both")));
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][conv]["scale"] = name + ".scale"; }),
              ::testing::IsEmpty());  // The file as exported, for the sweep below.
  EXPECT_THAT(refusal([&](nlohmann::json& m) { m["tensors"][0]["scale"] = name + ".scale"; }),
              HasSubstr("belong to i8 tensors"));
  // Every JSON type and extreme in either field (as HostileWeightsFile does for the rest): an
  // error naming the tensor, never an exception or a crash, unless it is the exported value.
  for (const char* field : {"scale", "scale_axis"}) {
    for (const nlohmann::json& value :
         {nlohmann::json("x"), nlohmann::json(-1), nlohmann::json(0), nlohmann::json(1),
          nlohmann::json(std::numeric_limits<uint64_t>::max()), nlohmann::json(0.5),
          nlohmann::json(true), nlohmann::json(nullptr), nlohmann::json::array(),
          nlohmann::json::object({{"a", 1}})}) {
      if (meta["tensors"][conv][field] == value) continue;
      const std::string message =
          refusal([&](nlohmann::json& m) { m["tensors"][conv][field] = value; });
      EXPECT_THAT(message, HasSubstr(name)) << field << " = " << value.dump();
    }
  }
}

// The image statistics divide and scale every pixel: a float must hold them, and std > 0.
TEST_F(WeightsFileTest, EncoderStatisticsAreBounded) {
  for (const auto& [key, values] : {std::pair{"std", std::vector<double>{0.2, 0.0, 0.2}},
                                    std::pair{"std", std::vector<double>{0.2, -0.1, 0.2}},
                                    std::pair{"mean", std::vector<double>{0.5, 1e308, 0.5}},
                                    std::pair{"std", std::vector<double>{0.2, 0.2}}}) {
    nlohmann::json meta = Metadata();
    meta["encoder"][key] = values;
    absl::StatusOr<ModelConfig> config = ParseModelConfig(meta);
    ASSERT_FALSE(config.ok()) << key;
    EXPECT_THAT(std::string(config.status().message()),
                HasSubstr(std::string("metadata field 'encoder.") + key +
                          "' must be a list of 3 numbers in " +
                          (std::string(key) == "std" ? "(0, 1e6]" : "[-1e6, 1e6]")));
  }
  EXPECT_TRUE(ParseModelConfig(Metadata()).ok());
}

// A weights file is data: whatever its metadata says, loading it ends in a model or an error
// status, never an exception, a crash or a sanitizer report. Every metadata field (a few
// elements of each list, and the first tensor entry's fields) is replaced in turn by a value
// of each JSON type and by extremes, or removed, behind valid checksums: what a hostile
// exporter could write. The configuration parser sees every case; the full loader (the
// tensor table, the networks built from the configuration) every case the parser accepts and
// every change to the reader's own fields.
TEST(HostileWeightsFile, EveryMetadataFieldFailsCleanly) {
  using nlohmann::json;
  const std::vector<json> hostile = {json("x"),
                                     json(-1),
                                     json(0),
                                     json(int64_t{1} << 62),
                                     json(std::numeric_limits<uint64_t>::max()),
                                     json(1e308),
                                     json(0.5),
                                     json(true),
                                     json(nullptr),
                                     json::array(),
                                     json::object({{"a", 1}})};
  const testing::TempDir dir;
  const std::string path = dir / "hostile.bin";
  int loads = 0, parsed = 0;
  for (const char* file : {"model_spatial.bin", "model_bc.bin", "model_vinn.bin"}) {
    const std::string bytes = testing::ReadFile(testing::FixtureDir("tiny") + "/" + file);
    ASSERT_GT(bytes.size(), 64u) << file;
    const json meta = testing::WeightsMetadata(bytes);
    // Every field's JSON pointer: objects' keys, the first two and the last element of lists.
    // Inside provenance, which nothing reads, only the section itself.
    std::vector<json::json_pointer> fields;
    std::function<void(const json&, const json::json_pointer&)> collect =
        [&](const json& v, const json::json_pointer& at) {
          if (at == json::json_pointer("/provenance")) return;
          if (v.is_object()) {
            for (const auto& [key, child] : v.items()) {
              fields.push_back(at / key);
              collect(child, at / key);
            }
          } else if (v.is_array()) {
            const bool tensors = at == json::json_pointer("/tensors");
            for (size_t i = 0; i < v.size(); ++i) {
              if (tensors ? i != 0 : (i >= 2 && i + 1 != v.size())) continue;
              fields.push_back(at / i);
              collect(v[i], at / i);
            }
          }
        };
    collect(meta, json::json_pointer());
    auto load = [&](const json& m, const std::string& what) {
      try {
        absl::StatusOr<ModelConfig> config = ParseModelConfig(m);
        const std::string top = what.substr(0, what.find('/', 1));
        if (!config.ok() && top != "/tensors" && top != "/format") return;
        parsed += config.ok();
        testing::WriteFile(path, testing::WithWeightsMetadata(bytes, m));
        ++loads;
        (void)Policy::Load(path, PolicyOptions{.num_threads = 1}).status();
      } catch (const std::exception& e) {
        ADD_FAILURE() << file << " " << what << ": " << e.what();
      }
    };
    for (const json::json_pointer& field : fields) {
      for (const json& value : hostile) {
        json m = meta;
        m[field] = value;
        load(m, field.to_string() + " = " + value.dump());
      }
      json m = meta;
      json& parent = m[field.parent_pointer()];
      if (parent.is_object()) {
        parent.erase(field.back());
      } else {
        parent.erase(std::stoul(field.back()));
      }
      load(m, field.to_string() + " removed");
    }
  }
  // Enough of the cases reach the loader for this to test it, not just the parser.
  EXPECT_GT(loads, 300) << loads;
  EXPECT_GT(parsed, 300) << parsed;
}

TEST(HalfConversion, KnownValues) {
  EXPECT_EQ(HalfToFloat(0x3c00), 1.0f);
  EXPECT_EQ(HalfToFloat(0xc000), -2.0f);
  EXPECT_EQ(HalfToFloat(0x7bff), 65504.0f);
  EXPECT_EQ(HalfToFloat(0x0001), std::ldexp(1.0f, -24));
  EXPECT_EQ(HalfToFloat(0x0200), std::ldexp(1.0f, -15));
  EXPECT_TRUE(std::isinf(HalfToFloat(0x7c00)));
  EXPECT_TRUE(std::isnan(HalfToFloat(0x7e00)));
  EXPECT_EQ(BFloat16ToFloat(0x3f80), 1.0f);
  EXPECT_EQ(BFloat16ToFloat(0xc0a0), -5.0f);
}

}  // namespace
}  // namespace diffclone
