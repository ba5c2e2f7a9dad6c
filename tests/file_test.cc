// Whole-file reads and writes (common/file.h) and ReadSmallFile (common/small_file.h), which
// shares their read loop but words its errors for flags.
#include "common/file.h"

#include <unistd.h>

#include <filesystem>
#include <string>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include "common/small_file.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

class FileTest : public ::testing::Test {
 protected:
  std::string Path(const std::string& name) const { return temp_ / name; }

  testing::TempDir temp_;
  const std::string& dir_ = temp_.path();
};

TEST_F(FileTest, WritesAndReadsBytesWhole) {
  std::string bytes(200000, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 7);
  ASSERT_TRUE(WriteWholeFile(Path("a.bin"), bytes).ok());
  EXPECT_EQ(ReadWholeFile(Path("a.bin")).value_or(""), bytes);
  ASSERT_TRUE(WriteWholeFile(Path("a.bin"), "short").ok());  // Truncates.
  EXPECT_EQ(ReadWholeFile(Path("a.bin")).value_or(""), "short");
  ASSERT_TRUE(WriteWholeFile(Path("empty"), "").ok());
  EXPECT_EQ(ReadWholeFile(Path("empty")).value_or("x"), "");
}

TEST_F(FileTest, ErrorsNameTheFileAndTheReason) {
  absl::StatusOr<std::string> missing = ReadWholeFile(Path("missing"));
  EXPECT_EQ(missing.status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(missing.status().message(),
            Path("missing") + ": cannot read: No such file or directory");
  absl::StatusOr<std::string> directory = ReadWholeFile(dir_);
  EXPECT_EQ(directory.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(directory.status().message(), dir_ + ": cannot read: Is a directory");
  absl::Status write = WriteWholeFile(Path("no/such/file"), "x");
  EXPECT_EQ(write.code(), absl::StatusCode::kNotFound);
  EXPECT_THAT(write.message(), HasSubstr(Path("no/such/file") + ": cannot write: No such file"));
  if (::geteuid() != 0) {  // root reads anything.
    ASSERT_TRUE(WriteWholeFile(Path("locked"), "x").ok());
    fs::permissions(Path("locked"), fs::perms::none);
    EXPECT_EQ(ReadWholeFile(Path("locked")).status().code(), absl::StatusCode::kPermissionDenied);
  }
}

TEST_F(FileTest, ReadFileUpToStopsAtTheLimit) {
  ASSERT_TRUE(WriteWholeFile(Path("ten"), "0123456789").ok());
  std::string out;
  EXPECT_FALSE(ReadFileUpTo(Path("ten"), 10, &out).has_value());
  EXPECT_EQ(out, "0123456789");
  std::optional<ReadFileFailure> failure = ReadFileUpTo(Path("ten"), 9, &out);
  ASSERT_TRUE(failure.has_value());
  EXPECT_EQ(failure->stage, ReadFileFailure::Stage::kTooLarge);
  EXPECT_EQ(failure->size, 10);  // Known from fstat, before reading.
  // /dev/zero has no size: the limit is found while reading.
  failure = ReadFileUpTo("/dev/zero", 1 << 20, &out);
  ASSERT_TRUE(failure.has_value());
  EXPECT_EQ(failure->stage, ReadFileFailure::Stage::kTooLarge);
  EXPECT_EQ(failure->size, -1);
}

TEST_F(FileTest, SmallFileErrorsAreWordedForFlags) {
  ASSERT_TRUE(WriteWholeFile(Path("ten"), "0123456789").ok());
  EXPECT_EQ(ReadSmallFile("token_file (--t)", Path("ten"), "token file", 10).value_or(""),
            "0123456789");
  auto error = [&](const std::string& path, size_t max) {
    return std::string(
        ReadSmallFile("token_file (--t)", path, "token file", max).status().message());
  };
  EXPECT_EQ(error(Path("missing"), 10), "token_file (--t) '" + Path("missing") + "': no such file");
  EXPECT_EQ(error(dir_, 10), "token_file (--t) '" + dir_ + "': is a directory, not a token file");
  EXPECT_EQ(error(Path("ten"), 9),
            "token_file (--t) '" + Path("ten") + "': is 10 bytes: not a token file");
  EXPECT_EQ(error("/dev/zero", 100), "token_file (--t) '/dev/zero': too large for a token file");
}

}  // namespace
}  // namespace diffclone
