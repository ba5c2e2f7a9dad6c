// The one .npy reader and writer (common/npy.h): what the parity tests and diffclone_infer read
// (float32, int64), what the dataset reader needs (the dtypes NumPy writes, named in errors;
// Fortran order) and what the recorder writes.
#include "common/npy.h"

#include <cstdint>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::ElementsAre;
using ::testing::HasSubstr;

class NpyTest : public ::testing::Test {
 protected:
  std::string Path(const std::string& name) const { return dir_ / name; }

  testing::TempDir dir_;
};

template <typename... T>
std::string Raw(T... values) {
  std::string s;
  ((s.append(reinterpret_cast<const char*>(&values), sizeof(values))), ...);
  return s;
}

// The header as NumPy writes it: magic, version 1.0, a dict padded so the data is 64-aligned.
TEST_F(NpyTest, TheWriterFollowsNumPysFormat) {
  const std::vector<float> values = {1, 2, 3, 4, 5, 6};
  ASSERT_TRUE(WriteNpy(Path("a.npy"), values.data(), {2, 3}).ok());
  const std::string bytes = testing::ReadFile(Path("a.npy"));
  ASSERT_GT(bytes.size(), 10u);
  EXPECT_EQ(bytes.substr(0, 8), std::string("\x93NUMPY\x01\x00", 8));
  const size_t header = uint8_t(bytes[8]) | uint8_t(bytes[9]) << 8;
  EXPECT_EQ((10 + header) % 64, 0u);
  EXPECT_THAT(bytes.substr(10, header),
              HasSubstr("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"));
  EXPECT_EQ(bytes.size(), 10 + header + 6 * sizeof(float));

  const std::vector<uint8_t> flags = {0, 1, 1};
  ASSERT_TRUE(WriteNpy(Path("b.npy"), flags.data(), {3}).ok());
  EXPECT_THAT(testing::ReadFile(Path("b.npy")),
              HasSubstr("'descr': '|u1', 'fortran_order': False, 'shape': (3,), }"));
  ASSERT_TRUE(WriteNpy(Path("c.npy"), values.data(), {}).ok());
  EXPECT_THAT(testing::ReadFile(Path("c.npy")), HasSubstr("'shape': (), }"));

  // The data must fill the shape; a missing folder is named.
  EXPECT_THAT(WriteNpy(Path("d.npy"), "<f4", Raw(1.0f), {2}).message(),
              HasSubstr("cannot write 4 bytes as float32 [2]"));
  EXPECT_EQ(WriteNpy(Path("no/such/dir.npy"), values.data(), {6}).code(),
            absl::StatusCode::kNotFound);
}

TEST_F(NpyTest, Float32AndInt64RoundTripIntoTheirVectors) {
  const std::vector<float> values = {1.5f, -2, 3.25f, 0, 1e-30f, 7};
  ASSERT_TRUE(WriteNpy(Path("f.npy"), values.data(), {3, 2}).ok());
  absl::StatusOr<NpyArray> f = ReadNpy(Path("f.npy"));
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_EQ(f->dtype, kNpyFloat32);
  EXPECT_THAT(f->shape, ElementsAre(3, 2));
  EXPECT_EQ(f->f32, values);
  EXPECT_TRUE(f->i64.empty());
  EXPECT_EQ(f->Describe(), "float32 [3, 2]");

  ASSERT_TRUE(WriteNpy(Path("i.npy"), "<i8", Raw(int64_t{-1} << 40, int64_t{999}), {2}).ok());
  absl::StatusOr<NpyArray> i = ReadNpy(Path("i.npy"));
  ASSERT_TRUE(i.ok()) << i.status();
  EXPECT_EQ(i->dtype, kNpyInt64);
  EXPECT_THAT(i->i64, ElementsAre(-(int64_t{1} << 40), 999));
  EXPECT_TRUE(i->f32.empty());

  // Other dtypes keep their raw elements, named by their NumPy names.
  ASSERT_TRUE(WriteNpy(Path("d.npy"), "<f8", Raw(0.5, 2.0), {2}).ok());
  absl::StatusOr<NpyArray> d = ReadNpy(Path("d.npy"));
  ASSERT_TRUE(d.ok()) << d.status();
  EXPECT_EQ(d->Describe(), "float64 [2]");
  EXPECT_TRUE(d->f32.empty());
  EXPECT_EQ(d->bytes, Raw(0.5, 2.0));
}

TEST_F(NpyTest, ParsesHeadersNumPyWrites) {
  std::string header = "{'descr': '<i4', 'fortran_order': False, 'shape': (3,), }";
  header.append((64 - (10 + header.size() + 1) % 64) % 64, ' ');
  header += '\n';
  std::string file("\x93NUMPY\x01\x00", 8);
  file += static_cast<char>(header.size());
  file += '\0';
  file += header;
  file += Raw(int32_t{1}, int32_t{-2}, int32_t{3});
  absl::StatusOr<NpyArray> npy = ParseNpy(file, "x.npy");
  ASSERT_TRUE(npy.ok()) << npy.status();
  EXPECT_EQ(npy->dtype.Name(), "int32");
  EXPECT_THAT(npy->shape, ElementsAre(3));
  EXPECT_EQ(npy->bytes, Raw(int32_t{1}, int32_t{-2}, int32_t{3}));
  // Like np.load, bytes after the array are ignored.
  EXPECT_TRUE(ParseNpy(file + "tail", "x.npy").ok());

  // Version 2.0: a 4-byte header length.
  std::string v2("\x93NUMPY\x02\x00", 8);
  v2 += Raw(static_cast<uint32_t>(header.size()));
  v2 += header;
  v2 += Raw(int32_t{1}, int32_t{-2}, int32_t{3});
  EXPECT_TRUE(ParseNpy(v2, "v2.npy").ok());

  const std::vector<std::pair<std::pair<std::string, std::string>, std::string>> edits = {
      {{"'<i4'", "'<c8'"}, "x.npy: cannot read: unsupported dtype '<c8'"},
      {{"'shape'", "'shapf'"}, "unexpected header key"},
      {{"'<i4'", "'|O8'"}, "allow_pickle=False"},
      {{"False", "Maybe"}, "'fortran_order' is not True or False"},
      {{"(3,)", "(-3,)"}, "'shape' is not a tuple of non-negative integers"},
      {{"(3,)", "(4,)"}, "truncated data: int32 [4] needs more than the 12 bytes"},
  };
  for (const auto& [edit, error] : edits) {
    std::string bad = file;
    bad.replace(bad.find(edit.first), edit.first.size(), edit.second);
    EXPECT_THAT(ParseNpy(bad, "x.npy").status().message(), HasSubstr(error)) << error;
  }
  EXPECT_THAT(ParseNpy("not an npy file", "x.npy").status().message(),
              HasSubstr("x.npy: cannot read: not a .npy file (no \\x93NUMPY magic)"));
  for (size_t n : {0, 5, 9, 40}) {
    EXPECT_THAT(ParseNpy(file.substr(0, n), "x.npy").status().message(),
                HasSubstr("x.npy: cannot read"))
        << n;
  }
  EXPECT_THAT(ParseNpy(std::string("\x93NUMPY\x04\x00\x00\x00", 10), "x.npy").status().message(),
              HasSubstr("format version 4 is not supported"));
  absl::StatusOr<NpyArray> missing = ReadNpy(Path("missing.npy"));
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(missing.status().message(), HasSubstr(Path("missing.npy") + ": cannot read"));
}

TEST(NpyDTypeTest, ParsesTypeStringsAsNumPyNamesThem) {
  for (const auto& [text, name] :
       std::vector<std::pair<std::string, std::string>>{{"f4", "float32"},
                                                        {"=f8", "float64"},
                                                        {"<f2", "float16"},
                                                        {"b1", "bool"},
                                                        {"|u1", "uint8"},
                                                        {"<i2", "int16"},
                                                        {">f4", ">f4"},
                                                        {"<U5", "<U5"}}) {
    absl::StatusOr<NpyDType> dtype = ParseNpyDType(text);
    ASSERT_TRUE(dtype.ok()) << text << ": " << dtype.status();
    EXPECT_EQ(dtype->Name(), name) << text;
  }
  EXPECT_EQ(ParseNpyDType("U5")->itemsize, 20);
  EXPECT_EQ(*ParseNpyDType("f4"), kNpyFloat32);
  for (const char* bad : {"", "<", "f3", "c8", "M8", "V16", "S5", "i 4", "f+4", "O"}) {
    EXPECT_FALSE(ParseNpyDType(bad).ok()) << bad;
  }
}

TEST_F(NpyTest, FortranOrderIsReadInRowMajorOrder) {
  // A [2, 3, 2] array whose element (i, j, k) is 100 i + 10 j + k, stored column-major.
  std::vector<float> column_major;
  for (int k = 0; k < 2; ++k) {
    for (int j = 0; j < 3; ++j) {
      for (int i = 0; i < 2; ++i) column_major.push_back(100 * i + 10 * j + k);
    }
  }
  const std::string data(reinterpret_cast<const char*>(column_major.data()),
                         column_major.size() * sizeof(float));
  ASSERT_TRUE(WriteNpy(Path("f.npy"), "<f4", data, {2, 3, 2}, /*fortran_order=*/true).ok());
  EXPECT_THAT(testing::ReadFile(Path("f.npy")), HasSubstr("'fortran_order': True"));
  absl::StatusOr<NpyArray> npy = ReadNpy(Path("f.npy"));
  ASSERT_TRUE(npy.ok()) << npy.status();
  EXPECT_THAT(npy->f32, ElementsAre(0, 1, 10, 11, 20, 21, 100, 101, 110, 111, 120, 121));
  // The same for raw elements and for empty arrays.
  ASSERT_TRUE(
      WriteNpy(Path("u.npy"), "|u1", std::string("\x00\x02\x01\x03", 4), {2, 2}, true).ok());
  EXPECT_EQ(ReadNpy(Path("u.npy"))->bytes, std::string("\x00\x01\x02\x03", 4));
  ASSERT_TRUE(WriteNpy(Path("e.npy"), "<f4", "", {0, 4}, true).ok());
  EXPECT_TRUE(ReadNpy(Path("e.npy"))->f32.empty());
}

}  // namespace
}  // namespace diffclone
