// Films a rollout: renders every `frame_every`-th control step (100 Hz / 4 = 25 fps by default)
// into an MP4 through OpenCV's video writer (FFmpeg, MPEG-4 Part 2).
#ifndef DIFFCLONE_SIM_CLIENT_ROLLOUT_VIDEO_H_
#define DIFFCLONE_SIM_CLIENT_ROLLOUT_VIDEO_H_

#include <memory>
#include <string>

#include <opencv2/videoio.hpp>

#include "sim_client/episode.h"
#include "sim_client/renderer.h"

namespace diffclone::sim {

class RolloutVideo : public EpisodeObserver {
 public:
  // Opens `path` for frames of the renderer's size; INVALID_ARGUMENT naming the file when
  // OpenCV cannot write it.
  static absl::StatusOr<std::unique_ptr<RolloutVideo>> Create(OffscreenRenderer* renderer,
                                                              const std::string& path,
                                                              double control_hz,
                                                              int frame_every = 4);
  absl::Status BeforeStep(PourEnv& env, const ArmPose& targets) override;
  absl::Status AfterStep(const PourStep&) override { return absl::OkStatus(); }
  int frames() const { return frames_; }
  void Close() { writer_.release(); }

 private:
  RolloutVideo() = default;
  OffscreenRenderer* renderer_ = nullptr;
  cv::VideoWriter writer_;
  int frame_every_ = 4, step_ = 0, frames_ = 0;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_ROLLOUT_VIDEO_H_
