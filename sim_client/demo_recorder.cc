#include "sim_client/demo_recorder.h"

#include <filesystem>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "common/file.h"
#include "common/npy.h"
#include "common/status_macros.h"

namespace diffclone::sim {

namespace fs = std::filesystem;

absl::StatusOr<std::unique_ptr<DemoRecorder>> DemoRecorder::Create(
    OffscreenRenderer* renderer, const DemoRecorderOptions& options) {
  if (options.dir.empty()) return absl::InvalidArgumentError("--out: no directory given");
  if (options.frame_every < 1) return absl::InvalidArgumentError("frame_every must be >= 1");
  if (options.jpeg_quality < 1 || options.jpeg_quality > 100) {
    return absl::InvalidArgumentError("jpeg_quality must be in [1, 100]");
  }
  std::error_code error;
  fs::create_directories(options.dir, error);
  if (error) {
    return absl::InvalidArgumentError(
        absl::StrCat(options.dir, ": cannot create: ", error.message()));
  }
  auto recorder = std::unique_ptr<DemoRecorder>(new DemoRecorder());
  recorder->renderer_ = renderer;
  recorder->options_ = options;
  return recorder;
}

void DemoRecorder::BeginTrajectory(int index, uint64_t seed) {
  current_ = Entry{};
  current_.dir = absl::StrFormat("traj_%05d", index);
  current_.seed = seed;
  current_dir_ = (fs::path(options_.dir) / current_.dir).string();
  positions_.clear();
  targets_.clear();
  rewards_.clear();
  terminated_.clear();
  step_ = 0;
}

absl::Status DemoRecorder::BeforeStep(PourEnv& env, const ArmPose& targets) {
  if (step_ == 0) {
    current_.tank_position = env.tank_position();
    control_hz_ = env.options().control_hz;
    std::error_code error;
    fs::remove_all(current_dir_, error);
    fs::create_directories(fs::path(current_dir_) / "frames", error);
    if (error) {
      return absl::InternalError(absl::StrCat(current_dir_, ": cannot create: ", error.message()));
    }
  }
  for (double q : env.Observe().joint_positions) positions_.push_back(static_cast<float>(q));
  for (double q : targets) targets_.push_back(static_cast<float>(q));
  if (step_ % options_.frame_every == 0) {
    DC_ASSIGN_OR_RETURN(Frame frame, renderer_->Render(env.data(), options_.camera));
    cv::Mat rgb(frame.height, frame.width, CV_8UC3, frame.rgb.data()), bgr;
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
    std::vector<uchar> jpeg;
    cv::imencode(".jpg", bgr, jpeg, {cv::IMWRITE_JPEG_QUALITY, options_.jpeg_quality});
    const std::string path =
        (fs::path(current_dir_) / "frames" / absl::StrFormat("%06d.jpg", step_)).string();
    DC_RETURN_IF_ERROR(WriteWholeFile(
        path, absl::string_view(reinterpret_cast<const char*>(jpeg.data()), jpeg.size())));
    ++current_.frames;
  }
  return absl::OkStatus();
}

absl::Status DemoRecorder::AfterStep(const PourStep& step) {
  rewards_.push_back(static_cast<float>(step.reward));
  terminated_.push_back(step.done && step.reward >= 100 ? 1 : 0);
  ++step_;
  return absl::OkStatus();
}

absl::Status DemoRecorder::EndTrajectory(const EpisodeResult& result) {
  const int h = step_;
  current_.length = h;
  current_.final_reward = result.final_reward;
  const fs::path dir(current_dir_);
  for (auto [name, data] :
       {std::pair{"joint_positions.npy", &positions_}, std::pair{"joint_targets.npy", &targets_}}) {
    DC_RETURN_IF_ERROR(WriteNpy((dir / name).string(), data->data(), {h, kArmJoints}));
  }
  DC_RETURN_IF_ERROR(WriteNpy((dir / "rewards.npy").string(), rewards_.data(), {h}));
  DC_RETURN_IF_ERROR(WriteNpy((dir / "terminated.npy").string(), terminated_.data(), {h}));
  entries_.push_back(current_);
  return absl::OkStatus();
}

absl::Status DemoRecorder::Finish(uint64_t first_seed, const std::string& driver_name) {
  nlohmann::json trajectories = nlohmann::json::array();
  for (const Entry& e : entries_) {
    trajectories.push_back({{"dir", e.dir},
                            {"seed", e.seed},
                            {"length", e.length},
                            {"final_reward", e.final_reward},
                            {"tank_position", e.tank_position},
                            {"frames", e.frames}});
  }
  const nlohmann::json dataset = {
      {"format", "diffclone-sim-demonstrations"},
      {"version", 1},
      {"driver", driver_name},
      {"first_seed", first_seed},
      {"control_hz", control_hz_},
      {"joint_dim", kArmJoints},
      {"action_dim", kArmJoints},
      {"actions", "absolute joint targets (rad)"},
      {"camera", options_.camera},
      {"image_width", renderer_->width()},
      {"image_height", renderer_->height()},
      {"frame_every", options_.frame_every},
      {"trajectories", trajectories},
  };
  const std::string text = dataset.dump(2) + "\n";
  return WriteWholeFile((fs::path(options_.dir) / "dataset.json").string(), text);
}

}  // namespace diffclone::sim
