#include "sim_client/renderer.h"

#include <dlfcn.h>

#include <EGL/egl.h>
#include <EGL/eglext.h>
#include <GL/osmesa.h>

#include <algorithm>
#include <atomic>
#include <cstring>

#include "absl/strings/str_cat.h"

namespace diffclone::sim {
namespace {

// The GL libraries are opened at run time (RTLD_GLOBAL, so MuJoCo's own loader finds their
// entry points): a machine with only one of them still renders, and a missing one is an
// error that names it rather than a failure to start.
void* Open(const char* a, const char* b) {
  void* lib = dlopen(a, RTLD_NOW | RTLD_GLOBAL);
  return lib != nullptr ? lib : dlopen(b, RTLD_NOW | RTLD_GLOBAL);
}

template <typename F>
F Symbol(void* lib, const char* name) {
  return reinterpret_cast<F>(dlsym(lib, name));
}

}  // namespace

struct OffscreenRenderer::Context {
  RenderBackend backend = RenderBackend::kAuto;
  // EGL.
  void* egl_lib = nullptr;
  EGLDisplay display = EGL_NO_DISPLAY;
  EGLContext egl_context = EGL_NO_CONTEXT;
  decltype(&eglTerminate) terminate = nullptr;
  decltype(&eglDestroyContext) destroy_context = nullptr;
  decltype(&eglMakeCurrent) make_current = nullptr;
  // OSMesa.
  void* osmesa_lib = nullptr;
  OSMesaContext osmesa = nullptr;
  decltype(&OSMesaDestroyContext) osmesa_destroy = nullptr;
  std::vector<uint8_t> osmesa_buffer;

  ~Context() {
    if (egl_context != EGL_NO_CONTEXT) {
      make_current(display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT);
      destroy_context(display, egl_context);
    }
    if (display != EGL_NO_DISPLAY) terminate(display);
    if (osmesa != nullptr) osmesa_destroy(osmesa);
    // The libraries stay loaded: MuJoCo keeps pointers into them.
  }

  // A surfaceless OpenGL context on the first EGL device that initializes.
  absl::Status MakeEgl() {
    egl_lib = Open("libEGL.so.1", "libEGL.so");
    if (egl_lib == nullptr) return absl::UnavailableError("libEGL.so.1 not found");
    auto get_proc = Symbol<decltype(&eglGetProcAddress)>(egl_lib, "eglGetProcAddress");
    auto initialize = Symbol<decltype(&eglInitialize)>(egl_lib, "eglInitialize");
    auto choose_config = Symbol<decltype(&eglChooseConfig)>(egl_lib, "eglChooseConfig");
    auto bind_api = Symbol<decltype(&eglBindAPI)>(egl_lib, "eglBindAPI");
    auto create_context = Symbol<decltype(&eglCreateContext)>(egl_lib, "eglCreateContext");
    terminate = Symbol<decltype(&eglTerminate)>(egl_lib, "eglTerminate");
    destroy_context = Symbol<decltype(&eglDestroyContext)>(egl_lib, "eglDestroyContext");
    make_current = Symbol<decltype(&eglMakeCurrent)>(egl_lib, "eglMakeCurrent");
    if (!get_proc || !initialize || !choose_config || !bind_api || !create_context || !terminate ||
        !destroy_context || !make_current) {
      return absl::UnavailableError("libEGL lacks EGL 1.4 entry points");
    }
    auto query_devices =
        reinterpret_cast<PFNEGLQUERYDEVICESEXTPROC>(get_proc("eglQueryDevicesEXT"));
    auto platform_display =
        reinterpret_cast<PFNEGLGETPLATFORMDISPLAYEXTPROC>(get_proc("eglGetPlatformDisplayEXT"));
    if (!query_devices || !platform_display) {
      return absl::UnavailableError("EGL has no device platform (EGL_EXT_device_enumeration)");
    }
    EGLDeviceEXT devices[16];
    EGLint count = 0;
    if (!query_devices(16, devices, &count) || count == 0) {
      return absl::UnavailableError("EGL found no devices");
    }
    for (EGLint i = 0; i < count && display == EGL_NO_DISPLAY; ++i) {
      EGLDisplay d = platform_display(EGL_PLATFORM_DEVICE_EXT, devices[i], nullptr);
      EGLint major, minor;
      if (d != EGL_NO_DISPLAY && initialize(d, &major, &minor)) display = d;
    }
    if (display == EGL_NO_DISPLAY) return absl::UnavailableError("no EGL device initialized");
    const EGLint attributes[] = {EGL_RED_SIZE,
                                 8,
                                 EGL_GREEN_SIZE,
                                 8,
                                 EGL_BLUE_SIZE,
                                 8,
                                 EGL_ALPHA_SIZE,
                                 8,
                                 EGL_DEPTH_SIZE,
                                 24,
                                 EGL_STENCIL_SIZE,
                                 8,
                                 EGL_SURFACE_TYPE,
                                 EGL_PBUFFER_BIT,
                                 EGL_RENDERABLE_TYPE,
                                 EGL_OPENGL_BIT,
                                 EGL_NONE};
    EGLConfig config;
    EGLint configs = 0;
    if (!choose_config(display, attributes, &config, 1, &configs) || configs < 1) {
      return absl::UnavailableError("no EGL config with 8-bit RGBA, depth and OpenGL");
    }
    if (!bind_api(EGL_OPENGL_API)) return absl::UnavailableError("eglBindAPI(OpenGL) failed");
    egl_context = create_context(display, config, EGL_NO_CONTEXT, nullptr);
    if (egl_context == EGL_NO_CONTEXT) return absl::UnavailableError("eglCreateContext failed");
    if (!make_current(display, EGL_NO_SURFACE, EGL_NO_SURFACE, egl_context)) {
      return absl::UnavailableError("eglMakeCurrent (surfaceless) failed");
    }
    backend = RenderBackend::kEgl;
    return absl::OkStatus();
  }

  absl::Status MakeOsmesa(int width, int height) {
    osmesa_lib = Open("libOSMesa.so.8", "libOSMesa.so.6");
    if (osmesa_lib == nullptr) osmesa_lib = Open("libOSMesa.so", "libOSMesa.so.6");
    if (osmesa_lib == nullptr) return absl::UnavailableError("libOSMesa not found");
    auto create = Symbol<decltype(&OSMesaCreateContextExt)>(osmesa_lib, "OSMesaCreateContextExt");
    auto make = Symbol<decltype(&OSMesaMakeCurrent)>(osmesa_lib, "OSMesaMakeCurrent");
    osmesa_destroy = Symbol<decltype(&OSMesaDestroyContext)>(osmesa_lib, "OSMesaDestroyContext");
    if (!create || !make || !osmesa_destroy) {
      return absl::UnavailableError("libOSMesa lacks its entry points");
    }
    osmesa = create(OSMESA_RGBA, 24, 8, 0, nullptr);
    if (osmesa == nullptr) return absl::UnavailableError("OSMesaCreateContextExt failed");
    osmesa_buffer.resize(size_t(width) * height * 4);
    if (!make(osmesa, osmesa_buffer.data(), GL_UNSIGNED_BYTE, width, height)) {
      return absl::UnavailableError("OSMesaMakeCurrent failed");
    }
    backend = RenderBackend::kOsmesa;
    return absl::OkStatus();
  }
};

absl::StatusOr<std::unique_ptr<OffscreenRenderer>> OffscreenRenderer::Create(
    const mjModel* model, int width, int height, RenderBackend backend) {
  if (width < 1 || height < 1 || width > model->vis.global.offwidth ||
      height > model->vis.global.offheight) {
    return absl::InvalidArgumentError(absl::StrCat(
        "render size ", width, "x", height, " must be within the model's offscreen buffer ",
        model->vis.global.offwidth, "x", model->vis.global.offheight));
  }
  // MuJoCo's GL loader keeps the entry points of the first backend a process renders with;
  // another backend's context would then fail inside MuJoCo (a fatal error).
  static std::atomic<int> process_backend{int(RenderBackend::kAuto)};
  const int bound = process_backend.load();
  if (bound != int(RenderBackend::kAuto)) {
    if (backend == RenderBackend::kAuto) backend = RenderBackend(bound);
    if (backend != RenderBackend(bound)) {
      return absl::FailedPreconditionError(
          "this process already renders with another GL backend; MuJoCo binds one per process");
    }
  }
  auto r = std::unique_ptr<OffscreenRenderer>(new OffscreenRenderer());
  r->model_ = model;
  r->width_ = width;
  r->height_ = height;
  r->context_ = std::make_unique<Context>();
  std::string tried;
  absl::Status status = absl::UnavailableError("no backend tried");
  if (backend != RenderBackend::kOsmesa) {
    status = r->context_->MakeEgl();
    if (!status.ok()) tried = absl::StrCat("EGL: ", status.message());
  }
  if (!status.ok() && backend != RenderBackend::kEgl) {
    r->context_ = std::make_unique<Context>();  // Drop a half-made EGL context.
    status = r->context_->MakeOsmesa(width, height);
    if (!status.ok())
      absl::StrAppend(&tried, tried.empty() ? "" : "; ", "OSMesa: ", status.message());
  }
  if (!status.ok()) {
    return absl::UnavailableError(absl::StrCat("no offscreen GL context (", tried, ")"));
  }
  process_backend = int(r->context_->backend);
  mjv_defaultScene(&r->scene_);
  mjv_defaultOption(&r->option_);
  mjr_defaultContext(&r->render_context_);
  mjv_makeScene(model, &r->scene_, 2000);
  mjr_makeContext(model, &r->render_context_, mjFONTSCALE_100);
  r->scene_made_ = true;
  mjr_setBuffer(mjFB_OFFSCREEN, &r->render_context_);
  if (r->render_context_.currentBuffer != mjFB_OFFSCREEN) {
    return absl::UnavailableError("the GL context has no offscreen framebuffer");
  }
  return r;
}

OffscreenRenderer::~OffscreenRenderer() {
  if (scene_made_) {
    mjr_freeContext(&render_context_);
    mjv_freeScene(&scene_);
  }
}

absl::StatusOr<Frame> OffscreenRenderer::Render(const mjData* data, const std::string& camera) {
  const int id = mj_name2id(model_, mjOBJ_CAMERA, camera.c_str());
  if (id < 0) return absl::NotFoundError(absl::StrCat("no camera named '", camera, "'"));
  mjvCamera cam;
  mjv_defaultCamera(&cam);
  cam.type = mjCAMERA_FIXED;
  cam.fixedcamid = id;
  // mjv_updateScene reads data but takes it non-const.
  mjv_updateScene(model_, const_cast<mjData*>(data), &option_, nullptr, &cam, mjCAT_ALL, &scene_);
  const mjrRect viewport = {0, 0, width_, height_};
  mjr_render(viewport, &scene_, &render_context_);
  Frame frame;
  frame.width = width_;
  frame.height = height_;
  std::vector<uint8_t> flipped(size_t(width_) * height_ * 3);
  mjr_readPixels(flipped.data(), nullptr, viewport, &render_context_);
  // GL's rows run bottom to top.
  frame.rgb.resize(flipped.size());
  const size_t row = size_t(width_) * 3;
  for (int y = 0; y < height_; ++y) {
    std::memcpy(frame.rgb.data() + y * row, flipped.data() + (height_ - 1 - y) * row, row);
  }
  return frame;
}

const char* OffscreenRenderer::backend_name() const {
  return context_->backend == RenderBackend::kEgl ? "egl" : "osmesa";
}

}  // namespace diffclone::sim
