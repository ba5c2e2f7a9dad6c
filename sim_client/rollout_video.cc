#include "sim_client/rollout_video.h"

#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone::sim {

absl::StatusOr<std::unique_ptr<RolloutVideo>> RolloutVideo::Create(OffscreenRenderer* renderer,
                                                                   const std::string& path,
                                                                   double control_hz,
                                                                   int frame_every) {
  if (frame_every < 1) return absl::InvalidArgumentError("video frame_every must be >= 1");
  auto video = std::unique_ptr<RolloutVideo>(new RolloutVideo());
  video->renderer_ = renderer;
  video->frame_every_ = frame_every;
  const double fps = control_hz / frame_every;
  if (!video->writer_.open(path, cv::VideoWriter::fourcc('m', 'p', '4', 'v'), fps,
                           cv::Size(renderer->width(), renderer->height()))) {
    return absl::InvalidArgumentError(
        absl::StrCat(path,
                     ": OpenCV cannot write an MP4 video there (check the directory and "
                     "that OpenCV has its FFmpeg backend)"));
  }
  return video;
}

absl::Status RolloutVideo::BeforeStep(PourEnv& env, const ArmPose&) {
  if (step_++ % frame_every_ != 0) return absl::OkStatus();
  DC_ASSIGN_OR_RETURN(Frame frame, renderer_->Render(env.data(), "newerview"));
  cv::Mat rgb(frame.height, frame.width, CV_8UC3, frame.rgb.data()), bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  writer_.write(bgr);
  ++frames_;
  return absl::OkStatus();
}

}  // namespace diffclone::sim
