// Headless offscreen rendering of a MuJoCo scene on the CPU (Mesa's llvmpipe) or a GPU, with
// no display: EGL on its device platform first (no environment variable needed; also right
// for NVIDIA headless), OSMesa as the fallback. MuJoCo 2.2 loads its GL functions from the
// context current when mjr_makeContext runs, so the context is made first.
//
// A renderer's GL context is current on the thread that created it: create, render and
// destroy it on one thread. A process renders with one backend (MuJoCo's GL loader keeps the
// first one's entry points): asking for the other later is FAILED_PRECONDITION.
#ifndef DIFFCLONE_SIM_CLIENT_RENDERER_H_
#define DIFFCLONE_SIM_CLIENT_RENDERER_H_

#include <mujoco/mujoco.h>

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace diffclone::sim {

enum class RenderBackend {
  kAuto,  // EGL, else OSMesa.
  kEgl,
  kOsmesa,
};

// An 8-bit RGB frame, rows top to bottom.
struct Frame {
  int width = 0;
  int height = 0;
  std::vector<uint8_t> rgb;  // height * width * 3.
};

class OffscreenRenderer {
 public:
  // `model` must outlive the renderer. width x height must fit the model's offscreen buffer
  // (<visual><global offwidth offheight>). Errors say which backends were tried and why.
  static absl::StatusOr<std::unique_ptr<OffscreenRenderer>> Create(
      const mjModel* model, int width, int height, RenderBackend backend = RenderBackend::kAuto);
  ~OffscreenRenderer();
  OffscreenRenderer(const OffscreenRenderer&) = delete;
  OffscreenRenderer& operator=(const OffscreenRenderer&) = delete;

  // The scene as `camera` (a camera name in the model) sees it in `data`.
  absl::StatusOr<Frame> Render(const mjData* data, const std::string& camera);

  const char* backend_name() const;
  int width() const { return width_; }
  int height() const { return height_; }

 private:
  struct Context;
  OffscreenRenderer() = default;

  const mjModel* model_ = nullptr;
  int width_ = 0, height_ = 0;
  std::unique_ptr<Context> context_;
  mjvScene scene_;
  mjvOption option_;
  mjrContext render_context_;
  bool scene_made_ = false;
};

}  // namespace diffclone::sim

#endif  // DIFFCLONE_SIM_CLIENT_RENDERER_H_
