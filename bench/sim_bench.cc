// sim_bench: the pouring simulation's speed: control steps per second (5 physics steps each,
// the arm moving and 12 particles in contact) and offscreen render time per frame. Prints
// figures, asserts nothing.
#include <chrono>
#include <cmath>
#include <cstdio>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "sim_client/pour_env.h"
#include "sim_client/renderer.h"

ABSL_FLAG(int, steps, 2000, "Control steps to time.");
ABSL_FLAG(int, frames, 200, "Frames to render.");
ABSL_FLAG(int, width, 320, "Frame width.");
ABSL_FLAG(int, height, 240, "Frame height.");
ABSL_FLAG(std::string, backend, "auto", "auto, egl or osmesa.");

using Clock = std::chrono::steady_clock;

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("Times the pouring simulation: sim_bench [--steps N] [--frames N]");
  absl::ParseCommandLine(argc, argv);
  auto env = diffclone::sim::PourEnv::Create();
  if (!env.ok()) {
    std::fprintf(stderr, "sim_bench: %s\n", std::string(env.status().message()).c_str());
    return 1;
  }
  const auto start = (*env)->Reset(0);
  const int steps = absl::GetFlag(FLAGS_steps);
  Clock::time_point t0 = Clock::now();
  for (int t = 0; t < steps; ++t) {
    auto q = start.joint_positions;
    for (int j = 0; j < diffclone::sim::kArmJoints; ++j) q[j] += 0.1 * std::sin(0.01 * t + j);
    if ((*env)->done()) (*env)->Reset(t);
    (void)(*env)->Step(q);
  }
  const double step_s = std::chrono::duration<double>(Clock::now() - t0).count();
  std::printf("control steps/s: %.0f (%.0f physics steps/s)\n", steps / step_s, 5 * steps / step_s);

  const std::string name = absl::GetFlag(FLAGS_backend);
  const auto backend = name == "egl"      ? diffclone::sim::RenderBackend::kEgl
                       : name == "osmesa" ? diffclone::sim::RenderBackend::kOsmesa
                                          : diffclone::sim::RenderBackend::kAuto;
  auto renderer = diffclone::sim::OffscreenRenderer::Create(
      (*env)->model(), absl::GetFlag(FLAGS_width), absl::GetFlag(FLAGS_height), backend);
  if (!renderer.ok()) {
    std::fprintf(stderr, "sim_bench: %s\n", std::string(renderer.status().message()).c_str());
    return 1;
  }
  (void)(*renderer)->Render((*env)->data(), "newerview");  // Warm-up.
  const int frames = absl::GetFlag(FLAGS_frames);
  t0 = Clock::now();
  for (int i = 0; i < frames; ++i) (void)(*renderer)->Render((*env)->data(), "newerview");
  const double render_ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  std::printf("render %dx%d (%s): %.2f ms/frame\n", (*renderer)->width(), (*renderer)->height(),
              (*renderer)->backend_name(), render_ms / frames);
  return 0;
}
