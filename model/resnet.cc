#include "model/resnet.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <map>
#include <mutex>
#include <unordered_map>
#include <utility>

#include "absl/strings/str_cat.h"

#ifdef DIFFCLONE_HAVE_DNNL
#include <omp.h>

#include "common/status_macros.h"
#include "oneapi/dnnl/dnnl.hpp"
#endif

namespace diffclone {
namespace {

constexpr char kPrefix[] = "encoder.";
// An int8 encoder's ranges and weight scales, bounded so that the int8 plan never divides by
// zero or a subnormal (1 / input scale, bias / (input scale * weight scale)).
constexpr float kMinOutputMax = 1e-12f, kMaxOutputMax = 1e12f, kMinInt8Scale = 1e-20f;

struct ArchSpec {
  const char* name;
  bool bottleneck;
  int blocks[4];
};
constexpr ArchSpec kArchs[] = {
    {"resnet18", false, {2, 2, 2, 2}},
    {"resnet34", false, {3, 4, 6, 3}},
    {"resnet50", true, {3, 4, 6, 3}},
};

int ConvOutSize(int in, int k, int stride, int pad) { return (in + 2 * pad - k) / stride + 1; }

float* Ensure(std::vector<float>& v, size_t n) {
  if (v.size() < n) v.resize(n);
  return v.data();
}

// Runs fn(i) for i in [0, n) through `parallel` when it has more than one thread and there is
// more than one task, else inline.
void RunTasks(const ParallelFor* parallel, int n, const std::function<void(int)>& fn) {
  if (parallel != nullptr && parallel->run && parallel->num_threads > 1 && n > 1) {
    parallel->run(n, fn);
  } else {
    for (int i = 0; i < n; ++i) fn(i);
  }
}

int NumThreads(const ParallelFor* parallel) {
  return parallel != nullptr && parallel->run ? std::max(1, parallel->num_threads) : 1;
}

}  // namespace

#ifdef DIFFCLONE_HAVE_DNNL
// ---------------------------------------------------------------------------------------------
// oneDNN backend.
//
// A Plan is the network for one (batch, height, width, threads): a list of primitives reading
// and writing "slots" of the Workspace's buffer. Plans are immutable once built, so concurrent
// Forward calls share them; each call brings its own buffers, scratchpad (user mode) and stream.

namespace {
using dnnl::memory;
using Tag = memory::format_tag;
using Dt = memory::data_type;

// Activation slots: the current activation, the two bottleneck temporaries, the downsample
// output (the residual), and a temporary for layout changes (and the final plain output).
enum Slot { kIn = 0, kX, kT1, kT2, kD, kR, kNumSlots };
constexpr size_t kAlign = 64;  // oneDNN's kernels want cache-line aligned buffers.

size_t AlignUp(size_t n) { return (n + kAlign - 1) / kAlign * kAlign; }

// `md` with another element type of the same size (a u8 output over an s8 residual).
memory::desc WithType(const memory::desc& md, Dt type) {
  memory::desc out = md;
  out.data.data_type = memory::convert_to_c(type);
  return out;
}

// One int8 convolution's scales (value = code * scale): its input's, its output's (of type
// out_dt) and, for a block's last one, the residual's (of type res_dt) it sums in.
struct Int8Step {
  float in = 1.0f, out = 1.0f;
  Dt out_dt = Dt::u8;
  float res = 1.0f;
  Dt res_dt = Dt::u8;
};
}  // namespace

struct ResNetEncoder::Dnnl {
  struct Step {
    dnnl::primitive prim;
    int src = kIn, dst = kX;
    memory::desc src_md, dst_md, scratch_md;
    memory weights, bias;  // Convolutions only.
  };
  struct Plan {
    std::vector<Step> steps;
    size_t offset[kNumSlots] = {};  // Byte offsets into the Workspace buffer (kIn: unused).
    size_t scratch_offset = 0, bytes = 0;
    int out_slot = kR, out_c = 0, out_h = 0, out_w = 0;  // Final plain [B][C][H][W] f32.
  };

  dnnl::engine engine{dnnl::engine::kind::cpu, 0};
  Dt dt = Dt::f32;  // Of every layer, or (int8 mode) of the stem.
  bool int8 = false;

  // Guards plans and reordered. Held while a plan is built (first use of a shape: JIT
  // compilation, tens of ms), which the other callers then share.
  std::mutex mu;
  // By (batch, height, width, threads); null when oneDNN cannot run that shape. One entry per
  // shape ever seen: a server sees its crop size at a handful of batch sizes.
  std::map<std::array<int, 4>, std::shared_ptr<const Plan>> plans;
  // Per conv (by its address), the weights and bias reordered into each layout a primitive
  // asked for: built once, shared by every plan that uses that layout.
  std::map<const void*, std::vector<memory>> reordered;
  // int8 mode: per conv (by its address), its bias in the int32 sums' units, bias / (input
  // scale * weight scale): oneDNN adds the bias before the output scale.
  std::map<const void*, std::vector<float>> int8_bias;

  // `user` in the layout `md`, reordered once and cached.
  memory Reordered(memory user, const memory::desc& md) {
    if (user.get_desc() == md) return user;
    std::vector<memory>& cache = reordered[user.get_data_handle()];
    for (const memory& m : cache) {
      if (m.get_desc() == md) return m;
    }
    memory m(md, engine);
    dnnl::stream s(engine);
    dnnl::reorder(user, m).execute(s, user, m);
    s.wait();
    cache.push_back(m);
    return m;
  }

  std::shared_ptr<const Plan> Build(const ResNetEncoder& enc, int batch, int height, int width);
};

std::shared_ptr<const ResNetEncoder::Dnnl::Plan> ResNetEncoder::Dnnl::Build(
    const ResNetEncoder& enc, int batch, int height, int width) {
  auto plan = std::make_shared<Plan>();
  size_t slot_bytes[kNumSlots] = {};
  size_t scratch_bytes = 0;
  const memory::dim b = batch;

  auto add = [&](dnnl::primitive prim, int src, const memory::desc& src_md, int dst,
                 const memory::desc& dst_md, const memory::desc& scratch_md) -> Step& {
    Step st;
    st.prim = std::move(prim);
    st.src = src;
    st.dst = dst;
    st.src_md = src_md;
    st.dst_md = dst_md;
    st.scratch_md = scratch_md;
    slot_bytes[dst] = std::max(slot_bytes[dst], dst_md.get_size());
    scratch_bytes = std::max(scratch_bytes, scratch_md.get_size());
    plan->steps.push_back(std::move(st));
    return plan->steps.back();
  };
  // Reorders (slot, md) into (dst, want), values times `scale` (quantizing to or from int8:
  // rounded and saturated to want's type).
  auto reorder_to = [&](int slot, const memory::desc& md, int dst, const memory::desc& want,
                        float scale) {
    dnnl::primitive_attr attr;
    attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
    if (scale != 1.0f) attr.set_output_scales(0, {scale});
    dnnl::reorder::primitive_desc pd(engine, md, engine, want, attr);
    add(dnnl::reorder(pd), slot, md, dst, want, pd.scratchpad_desc());
  };
  // Brings (slot, md) into layout `want`, through kR when it differs.
  auto ensure = [&](int& slot, memory::desc& md, const memory::desc& want, float scale = 1.0f) {
    if (md == want && scale == 1.0f) return;
    reorder_to(slot, md, kR, want, scale);
    slot = kR;
    md = want;
  };

  // out = act(conv(src) + bias [+ out]). dst_md: the residual's layout when summing, else
  // chosen by oneDNN. With `q` (int8 mode) src is u8 of scale q->in (value = code * scale),
  // out of type q->out_dt and scale q->out, the residual in its own type and scale. Returns
  // the output layout.
  auto conv = [&](const Conv& c, int src, memory::desc src_md, int dst,
                  const memory::desc* residual_md, bool relu,
                  const Int8Step* q = nullptr) -> memory::desc {
    const memory::dims in = src_md.dims();
    const memory::dim oh = ConvOutSize(static_cast<int>(in[2]), c.k, c.stride, c.pad);
    const memory::dim ow = ConvOutSize(static_cast<int>(in[3]), c.k, c.stride, c.pad);
    const Dt src_dt = q != nullptr ? Dt::u8 : dt;
    const Dt w_dt = q != nullptr ? Dt::s8 : dt;
    const Dt dst_dt = q != nullptr ? q->out_dt : dt;
    const memory::desc w_user({c.cout, c.cin, c.k, c.k}, q != nullptr ? Dt::s8 : Dt::f32,
                              Tag::oihw);
    const memory::desc b_md({c.cout}, Dt::f32, Tag::x);
    dnnl::post_ops po;
    dnnl::primitive_attr attr;
    const float* bias = c.bias;
    if (q != nullptr) {
      // dst = out_scale[oc] * (sum + bias') + res_scale / out * residual, in the output's code.
      // (The scales are the same in every plan, so the bias is made once: a plan running on
      // another thread may be reading it.)
      std::vector<float> out_scale(c.cout);
      std::vector<float>& qbias = int8_bias[&c];
      const bool make_bias = qbias.empty();
      qbias.resize(c.cout);
      for (int o = 0; o < c.cout; ++o) {
        const float unit = q->in * c.weight_scale[o];  // Of one int32 sum step.
        out_scale[o] = unit / q->out;
        if (make_bias) qbias[o] = c.bias[o] / unit;
      }
      bias = qbias.data();
      attr.set_output_scales(1 << 1, out_scale);  // Per output channel (dimension 1).
      if (residual_md != nullptr) po.append_sum(q->res / q->out, q->res_dt);
    } else if (residual_md != nullptr) {
      po.append_sum(1.0f);
    }
    if (relu) po.append_eltwise(1.0f, dnnl::algorithm::eltwise_relu, 0.0f, 0.0f);
    attr.set_post_ops(po);
    attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
    const memory::desc dst_md = residual_md != nullptr
                                    ? WithType(*residual_md, dst_dt)
                                    : memory::desc({b, c.cout, oh, ow}, dst_dt, Tag::any);
    const memory::dims strides{c.stride, c.stride}, pad{c.pad, c.pad};
    // Winograd for 3x3 stride-1 (a quarter of ResNet-50's time saved at the same ~1e-5 error
    // against PyTorch as direct); oneDNN has it for f32 on AVX-512 only, else direct.
    auto make = [&](const memory::desc& s) {
      auto pd_for = [&](dnnl::algorithm alg) {
        dnnl::convolution_forward::desc d(dnnl::prop_kind::forward_inference, alg, s,
                                          memory::desc({c.cout, c.cin, c.k, c.k}, w_dt, Tag::any),
                                          b_md, dst_md, strides, pad, pad);
        return dnnl::convolution_forward::primitive_desc(d, attr, engine);
      };
      if (c.k == 3 && c.stride == 1 && q == nullptr && dt == Dt::f32) {
        try {
          return pd_for(dnnl::algorithm::convolution_winograd);
        } catch (const dnnl::error&) {
        }
      }
      return pd_for(dnnl::algorithm::convolution_direct);
    };
    // The layout the activation already has, unless only a slow (reference or im2col-GEMM)
    // implementation takes it: then the one oneDNN prefers, reordered to.
    dnnl::convolution_forward::primitive_desc pd;
    bool have = false;
    if (src_md.data_type() == src_dt) {
      try {
        pd = make(src_md);
        const std::string impl = pd.impl_info_str();
        have = impl.find("ref") == std::string::npos && impl.find("gemm") == std::string::npos;
      } catch (const dnnl::error&) {
      }
    }
    if (!have) {
      pd = make(memory::desc(in, src_dt, Tag::any));
      ensure(src, src_md, pd.src_desc());
    }
    Step& st =
        add(dnnl::convolution_forward(pd), src, src_md, dst, pd.dst_desc(), pd.scratchpad_desc());
    void* w = q != nullptr ? static_cast<void*>(const_cast<int8_t*>(c.qweight))
                           : static_cast<void*>(const_cast<float*>(c.weight));
    st.weights = Reordered(memory(w_user, engine, w), pd.weights_desc());
    st.bias = Reordered(memory(b_md, engine, const_cast<float*>(bias)), pd.bias_desc());
    return pd.dst_desc();
  };
  // int8 mode: the scale of a u8 activation (ReLU'd: [0, max]) and of an s8 one ([-max, max]).
  auto u8_scale = [](const Conv& c) { return c.out_max / 255.0f; };
  auto s8_scale = [](const Conv& c) { return c.out_max / 127.0f; };

  try {
    int x = kX, d = kD;
    memory::desc md({b, 3, height, width}, Dt::f32, Tag::nchw);
    md = conv(enc.stem_, kIn, md, kT1, nullptr, true);
    int pool_src = kT1;
    float x_scale = 1.0f;  // int8 mode: the current activation's scale.
    if (int8) {            // The stem's output to u8 (max pooling commutes with it).
      x_scale = u8_scale(enc.stem_);
      const memory::desc q(md.dims(), Dt::u8, Tag::nhwc);
      reorder_to(kT1, md, kT2, q, 1.0f / x_scale);
      md = q;
      pool_src = kT2;
    }
    {  // Max pool 3x3/2, padding 1 (oneDNN never picks a padded element, as PyTorch).
      const memory::dims in = md.dims();
      const memory::dim oh = ConvOutSize(static_cast<int>(in[2]), 3, 2, 1);
      const memory::dim ow = ConvOutSize(static_cast<int>(in[3]), 3, 2, 1);
      dnnl::pooling_forward::desc pdesc(dnnl::prop_kind::forward_inference,
                                        dnnl::algorithm::pooling_max, md,
                                        memory::desc({b, in[1], oh, ow}, md.data_type(), Tag::any),
                                        {2, 2}, {3, 3}, {1, 1}, {1, 1});
      dnnl::primitive_attr attr;
      attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
      dnnl::pooling_forward::primitive_desc pd(pdesc, attr, engine);
      add(dnnl::pooling_forward(pd), pool_src, md, x, pd.dst_desc(), pd.scratchpad_desc());
      md = pd.dst_desc();
    }
    for (const Block& blk : enc.blocks_) {
      memory::desc res_md = md;
      int res = x;
      // int8 mode: each conv's input and output scales; the residual's.
      Int8Step q1{x_scale, u8_scale(blk.conv1)}, q2{q1.out, u8_scale(blk.conv2)};
      Int8Step q3{q2.out, u8_scale(blk.conv3)};
      Int8Step& last = enc.bottleneck_ ? q3 : q2;
      last.res = x_scale;
      if (blk.has_downsample) {
        const Int8Step qd{x_scale, s8_scale(blk.downsample), Dt::s8};
        res_md = conv(blk.downsample, x, md, d, nullptr, false, int8 ? &qd : nullptr);
        res = d;
        last.res = qd.out;
        last.res_dt = Dt::s8;
      }
      const memory::desc m1 = conv(blk.conv1, x, md, kT1, nullptr, true, int8 ? &q1 : nullptr);
      if (enc.bottleneck_) {
        const memory::desc m2 = conv(blk.conv2, kT1, m1, kT2, nullptr, true, int8 ? &q2 : nullptr);
        md = conv(blk.conv3, kT2, m2, res, &res_md, true, int8 ? &q3 : nullptr);
      } else {
        md = conv(blk.conv2, kT1, m1, res, &res_md, true, int8 ? &q2 : nullptr);
      }
      if (int8) x_scale = last.out;
      if (blk.has_downsample) std::swap(x, d);
    }
    // The last activation as plain f32 [B][C][H][W] for the average pool or spatial softmax.
    const memory::dims out = md.dims();
    int src = x;
    ensure(src, md, memory::desc(out, Dt::f32, Tag::nchw), x_scale);
    plan->out_slot = src;
    plan->out_c = static_cast<int>(out[1]);
    plan->out_h = static_cast<int>(out[2]);
    plan->out_w = static_cast<int>(out[3]);
  } catch (const dnnl::error&) {
    return nullptr;  // The Eigen path runs this shape.
  }
  size_t off = 0;
  for (int s = kX; s < kNumSlots; ++s) {
    plan->offset[s] = off;
    off += AlignUp(slot_bytes[s]);
  }
  plan->scratch_offset = off;
  plan->bytes = off + AlignUp(scratch_bytes);
  return plan;
}

ResNetEncoder::ResNetEncoder() : dnnl_(std::make_unique<Dnnl>()) {}

bool ResNetEncoder::ForwardDnnl(const float* images, int batch, int height, int width,
                                Workspace& ws, int threads, FeatureMap* out) const {
  // oneDNN's OpenMP threads for this call. The count is a per-thread setting, so concurrent
  // callers do not disturb each other; each gets its own OpenMP team.
  struct OmpThreads {
    int saved = omp_get_max_threads();
    explicit OmpThreads(int n) { omp_set_num_threads(n); }
    ~OmpThreads() { omp_set_num_threads(saved); }
  } omp_threads(threads);

  std::shared_ptr<const Dnnl::Plan> plan;
  {
    std::lock_guard<std::mutex> lock(dnnl_->mu);
    // Kernels split their work for the thread count they were built with.
    const std::array<int, 4> key{batch, height, width, threads};
    auto it = dnnl_->plans.find(key);
    if (it == dnnl_->plans.end()) {
      it = dnnl_->plans.emplace(key, dnnl_->Build(*this, batch, height, width)).first;
    }
    plan = it->second;
  }
  if (plan == nullptr) return false;

  std::vector<float>& buf = ws.dnnl;
  if (buf.size() * sizeof(float) < plan->bytes + kAlign) {
    buf.resize((plan->bytes + kAlign) / sizeof(float) + 1);
  }
  char* base = reinterpret_cast<char*>(AlignUp(reinterpret_cast<uintptr_t>(buf.data())));
  auto slot = [&](int s) -> void* {
    return s == kIn ? static_cast<void*>(const_cast<float*>(images)) : base + plan->offset[s];
  };
  dnnl::stream stream(dnnl_->engine);
  for (const Dnnl::Step& st : plan->steps) {
    std::unordered_map<int, memory> args{
        {DNNL_ARG_SRC, memory(st.src_md, dnnl_->engine, slot(st.src))},
        {DNNL_ARG_DST, memory(st.dst_md, dnnl_->engine, slot(st.dst))}};
    if (st.weights) {
      args.emplace(DNNL_ARG_WEIGHTS, st.weights);
      args.emplace(DNNL_ARG_BIAS, st.bias);
    }
    if (st.scratch_md.get_size() > 0) {
      args.emplace(DNNL_ARG_SCRATCHPAD,
                   memory(st.scratch_md, dnnl_->engine, base + plan->scratch_offset));
    }
    st.prim.execute(stream, args);
  }
  stream.wait();

  // Plain [B][C][H][W].
  out->data = static_cast<const float*>(slot(plan->out_slot));
  out->c = plan->out_c;
  out->b = batch;
  out->h = plan->out_h;
  out->w = plan->out_w;
  out->cstride = static_cast<size_t>(plan->out_h) * plan->out_w;
  out->bstride = out->cstride * plan->out_c;
  return true;
}

#else  // No oneDNN.

struct ResNetEncoder::Dnnl {};
ResNetEncoder::ResNetEncoder() = default;
bool ResNetEncoder::ForwardDnnl(const float*, int, int, int, Workspace&, int, FeatureMap*) const {
  return false;
}

#endif  // DIFFCLONE_HAVE_DNNL

bool ResNetEncoder::HasBf16Mode() {
#ifdef DIFFCLONE_HAVE_DNNL
  return true;
#else
  return false;
#endif
}

bool ResNetEncoder::IsInt8File(const WeightsFile& weights) {
  // The stem may be any type; a layer's convolution says it.
  for (const TensorInfo& t : weights.tensors()) {
    if (t.dtype == DType::kI8 && t.name.rfind("encoder.layer", 0) == 0) return true;
  }
  return false;
}

ResNetEncoder::~ResNetEncoder() = default;

size_t ResNetEncoder::Workspace::bytes() const {
  size_t n = x.capacity() + t1.capacity() + t2.capacity() + d.capacity() + pooled.capacity() +
             hidden.capacity() + logits.capacity() + col.capacity() + dnnl.capacity();
  return n * sizeof(float);
}

absl::StatusOr<std::unique_ptr<ResNetEncoder>> ResNetEncoder::Load(const WeightsFile& weights,
                                                                   const EncoderConfig& config,
                                                                   const Options& options) {
  const ArchSpec* spec = nullptr;
  for (const ArchSpec& a : kArchs) {
    if (config.arch == a.name) spec = &a;
  }
  if (spec == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(weights.path(), ": unsupported encoder arch \"",
                                                   config.arch,
                                                   "\" (expected resnet18, resnet34 or resnet50)"));
  }
  if (config.head != "none" && config.head != "deltas_mlp" && config.head != "spatial_softmax") {
    return absl::InvalidArgumentError(
        absl::StrCat(weights.path(), ": unknown encoder head \"", config.head,
                     "\" (expected none, deltas_mlp or spatial_softmax)"));
  }
  // 1024 is ParseModelConfig's bound: the largest layer4 conv then has 8192 * 8192 * 9 weights.
  const int w = config.width;
  if (w < 1 || w > 1024) {
    return absl::InvalidArgumentError(
        absl::StrCat(weights.path(), ": encoder.width = ", w, " is outside [1, 1024]"));
  }
  std::unique_ptr<ResNetEncoder> enc(new ResNetEncoder());
  enc->arch_ = config.arch;
  enc->width_ = w;
  enc->head_ = config.head;
  enc->bottleneck_ = spec->bottleneck;
  const int expansion = spec->bottleneck ? 4 : 1;
  enc->feature_dim_ = 8 * w * expansion;
  const bool int8_file = IsInt8File(weights);
  if (options.int8 && !HasInt8Mode()) {
    return absl::FailedPreconditionError(
        "the encoder's int8 mode needs a build with oneDNN (libdnnl-dev)");
  }
  if (options.int8 && !int8_file) {
    return absl::FailedPreconditionError(
        absl::StrCat(weights.path(),
                     ": the encoder's int8 mode needs an int8 encoder (export.py --dtype int8 "
                     "--calibration IMAGES); this file's convolutions are not int8"));
  }
  enc->int8_ = options.int8;
#ifdef DIFFCLONE_HAVE_DNNL
  enc->dnnl_->dt = options.bf16 ? dnnl::memory::data_type::bf16 : dnnl::memory::data_type::f32;
  enc->dnnl_->int8 = options.int8;
#endif

  auto load_conv = [&](const std::string& name, int cin, int cout, int k, int stride,
                       int pad) -> absl::StatusOr<Conv> {
    const std::string full = kPrefix + name;
    DC_ASSIGN_OR_RETURN(TensorRef w, weights.Get(full + ".weight", {cout, cin, k, k}));
    DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(full + ".bias", {cout}));
    Conv c;
    c.cin = cin;
    c.cout = cout;
    c.k = k;
    c.stride = stride;
    c.pad = pad;
    c.weight = w.data;
    c.bias = b.data;
    if (!int8_file) return c;
    // An int8 file: every conv but the stem int8, every one with its calibrated range.
    const TensorInfo* info = weights.Find(full + ".weight");
    if (info->dtype == DType::kI8) {
      // One scale per output channel: the reader only knows the scales fit their axis (a
      // [c, c, 3, 3] kernel has two that do).
      if (info->scale_axis != 0) {
        return absl::InvalidArgumentError(absl::StrCat(
            weights.path(), ": ", full, ".weight has its int8 scales along axis ", info->scale_axis,
            "; an encoder convolution's are along axis 0 (output channels)"));
      }
      c.qweight = reinterpret_cast<const int8_t*>(weights.RawData(*info));
      c.weight_scale = weights.Scales(*info);
      for (int o = 0; o < cout; ++o) {
        if (!(c.weight_scale[o] >= kMinInt8Scale)) {
          return absl::InvalidArgumentError(absl::StrCat(
              weights.path(), ": ", full, ".weight.scale[", o, "] is ", c.weight_scale[o],
              ": below ", kMinInt8Scale, ", the int8 sums' unit would not be a normal float"));
        }
      }
    } else if (name != "conv1") {
      return absl::InvalidArgumentError(
          absl::StrCat(weights.path(), ": ", full, ".weight is ", DTypeName(info->dtype),
                       " but the encoder's other convolutions are i8: an int8 encoder stores every "
                       "convolution but the stem in int8"));
    }
    const std::string max_name = full + ".output_max";
    if (!weights.Contains(max_name)) {
      return absl::InvalidArgumentError(
          absl::StrCat(weights.path(), ": ", max_name,
                       " is missing: an int8 encoder needs every convolution's calibrated output "
                       "range (export.py --calibration)"));
    }
    DC_ASSIGN_OR_RETURN(TensorRef m, weights.Get(max_name, {1}));
    c.out_max = m.data[0];
    if (!(c.out_max >= kMinOutputMax && c.out_max <= kMaxOutputMax)) {
      return absl::InvalidArgumentError(
          absl::StrCat(weights.path(), ": ", max_name, " is ", c.out_max,
                       ": a calibrated range must be finite and within [", kMinOutputMax, ", ",
                       kMaxOutputMax, "]"));
    }
    return c;
  };

  absl::StatusOr<Conv> stem = load_conv("conv1", 3, w, 7, 2, 3);
  if (!stem.ok()) {
    return absl::Status(stem.status().code(),
                        absl::StrCat(stem.status().message(), " (encoder.width = ", w, ")"));
  }
  enc->stem_ = *stem;

  int inplanes = w;
  for (int layer = 0; layer < 4; ++layer) {
    const int planes = w << layer;
    for (int i = 0; i < spec->blocks[layer]; ++i) {
      const int stride = (i == 0 && layer > 0) ? 2 : 1;
      const std::string name = absl::StrCat("layer", layer + 1, ".", i, ".");
      Block block;
      if (spec->bottleneck) {
        DC_ASSIGN_OR_RETURN(block.conv1, load_conv(name + "conv1", inplanes, planes, 1, 1, 0));
        DC_ASSIGN_OR_RETURN(block.conv2, load_conv(name + "conv2", planes, planes, 3, stride, 1));
        DC_ASSIGN_OR_RETURN(block.conv3,
                            load_conv(name + "conv3", planes, planes * expansion, 1, 1, 0));
      } else {  // block.conv3 stays the default Conv.
        DC_ASSIGN_OR_RETURN(block.conv1, load_conv(name + "conv1", inplanes, planes, 3, stride, 1));
        DC_ASSIGN_OR_RETURN(block.conv2, load_conv(name + "conv2", planes, planes, 3, 1, 1));
      }
      if (stride != 1 || inplanes != planes * expansion) {
        DC_ASSIGN_OR_RETURN(
            Conv ds, load_conv(name + "downsample", inplanes, planes * expansion, 1, stride, 0));
        block.has_downsample = true;
        block.downsample = ds;
      }
      enc->blocks_.push_back(block);
      inplanes = planes * expansion;
    }
  }

  if (config.head == "deltas_mlp") {
    const int d = config.output_dim;
    if (d <= 0) {
      return absl::InvalidArgumentError(
          absl::StrCat(weights.path(), ": encoder.output_dim must be positive, got ", d));
    }
    auto load_linear = [&](const std::string& name, int in, int out) -> absl::StatusOr<Linear> {
      const std::string full = kPrefix + name;
      DC_ASSIGN_OR_RETURN(TensorRef w, weights.Get(full + ".weight", {out, in}));
      DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(full + ".bias", {out}));
      Linear l;
      l.in = in;
      l.out = out;
      l.weight = w.data;
      l.bias = b.data;
      return l;
    };
    DC_ASSIGN_OR_RETURN(Linear fc0, load_linear("fc.0", enc->feature_dim_, d));
    DC_ASSIGN_OR_RETURN(Linear fc2, load_linear("fc.2", d, d));
    enc->has_head_ = true;
    enc->fc0_ = fc0;
    enc->fc2_ = fc2;
    enc->output_dim_ = d;
  } else if (config.head == "spatial_softmax") {
    const int d = config.output_dim;
    if (d < 2 || d % 2 != 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          weights.path(), ": encoder.output_dim must be 2 * keypoints (even, >= 2) for the ",
          "spatial_softmax head, got ", d));
    }
    const int k = d / 2;
    const std::string name = absl::StrCat(kPrefix, "spatial_softmax.keypoints");
    DC_ASSIGN_OR_RETURN(TensorRef kw, weights.Get(name + ".weight", {k, enc->feature_dim_, 1, 1}));
    DC_ASSIGN_OR_RETURN(TensorRef kb, weights.Get(name + ".bias", {k}));
    enc->spatial_softmax_ = true;
    enc->keypoints_ = Linear{enc->feature_dim_, k, kw.data, kb.data};
    enc->output_dim_ = d;
  } else {
    if (config.output_dim != enc->feature_dim_) {
      return absl::InvalidArgumentError(absl::StrCat(weights.path(), ": encoder.output_dim is ",
                                                     config.output_dim, " but ", config.arch,
                                                     " without a head gives ", enc->feature_dim_));
    }
    enc->output_dim_ = enc->feature_dim_;
  }
  DC_RETURN_IF_ERROR(weights.CheckAllUsed(kPrefix));
  return enc;
}

double ResNetEncoder::MacsPerImage(int height, int width) const {
  double macs = 0;
  auto conv = [&](const Conv& c, int& h, int& w) {
    h = ConvOutSize(h, c.k, c.stride, c.pad);
    w = ConvOutSize(w, c.k, c.stride, c.pad);
    macs += double(c.cout) * c.cin * c.k * c.k * h * w;
  };
  int h = height, w = width;
  conv(stem_, h, w);
  h = ConvOutSize(h, 3, 2, 1);
  w = ConvOutSize(w, 3, 2, 1);
  for (const Block& b : blocks_) {
    int h1 = h, w1 = w;
    if (b.has_downsample) {
      int hd = h, wd = w;
      conv(b.downsample, hd, wd);
    }
    conv(b.conv1, h1, w1);
    conv(b.conv2, h1, w1);
    if (bottleneck_) conv(b.conv3, h1, w1);
    h = h1;
    w = w1;
  }
  if (has_head_) macs += double(fc0_.in) * fc0_.out + double(fc2_.in) * fc2_.out;
  if (spatial_softmax_) macs += double(keypoints_.in) * keypoints_.out * h * w;
  return macs;
}

ResNetEncoder::Act ResNetEncoder::RunConv(const Conv& conv, const float* in, const Act& g,
                                          size_t in_cstride, size_t in_bstride, float* out,
                                          bool residual_in_out, bool relu, Workspace& ws,
                                          const ParallelFor* parallel) const {
  const int k = conv.k, s = conv.stride, p = conv.pad;
  Act o;
  o.c = conv.cout;
  o.b = g.b;
  o.h = ConvOutSize(g.h, k, s, p);
  o.w = ConvOutSize(g.w, k, s, p);
  const int64_t n = int64_t{o.b} * o.h * o.w;
  const int64_t kk = int64_t{conv.cin} * k * k;
  const int threads = NumThreads(parallel);

  // The GEMM's right-hand side [kk, n]: the input itself for 1x1 stride-1 convolutions, else
  // the im2col matrix.
  const bool direct = k == 1 && s == 1 && p == 0 && in_cstride == static_cast<size_t>(n) &&
                      in_bstride == static_cast<size_t>(g.h) * g.w;
  float* col = direct ? nullptr : Ensure(ws.col, static_cast<size_t>(kk * n));
  const float* rhs = direct ? in : col;

  // Rows [r0, r1), columns [n0, n1) of the im2col matrix. Row r is (c, kh, kw); column
  // (b * Ho + oh) * Wo + ow reads input pixel (oh * s - p + kh, ow * s - p + kw), 0 outside.
  auto im2col = [&](int64_t r0, int64_t r1, int64_t n0, int64_t n1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int c = static_cast<int>(r / (k * k));
      const int kh = static_cast<int>(r / k % k);
      const int kw = static_cast<int>(r % k);
      // Output columns whose input column is inside [0, w).
      const int ow_lo = p - kw <= 0 ? 0 : (p - kw + s - 1) / s;
      const int t_hi = g.w - 1 + p - kw;
      const int ow_hi1 = t_hi < 0 ? 0 : std::min(o.w, t_hi / s + 1);  // One past the last.
      float* row = col + r * n;
      for (int64_t j = n0; j < n1;) {
        const int64_t q = j / o.w;  // b * Ho + oh
        const int b = static_cast<int>(q / o.h);
        const int oh = static_cast<int>(q % o.h);
        const int a = static_cast<int>(j - q * o.w);
        const int e = static_cast<int>(std::min<int64_t>(o.w, n1 - q * o.w));
        float* dst = row + q * o.w;
        const int ih = oh * s - p + kh;
        const int lo = std::max(a, ow_lo), hi = std::min(e, ow_hi1);
        if (ih < 0 || ih >= g.h || lo >= hi) {
          std::fill(dst + a, dst + e, 0.0f);
        } else {
          const float* src =
              in + c * in_cstride + b * in_bstride + static_cast<size_t>(ih) * g.w - p + kw;
          std::fill(dst + a, dst + lo, 0.0f);
          if (s == 1) {
            std::memcpy(dst + lo, src + lo, sizeof(float) * (hi - lo));
          } else {
            for (int ow = lo; ow < hi; ++ow) dst[ow] = src[ow * s];
          }
          std::fill(dst + hi, dst + e, 0.0f);
        }
        j = q * o.w + e;
      }
    }
  };

  // out[c0:c1, n0:n1] = act(bias + [residual] + W[c0:c1, :] * rhs[:, n0:n1]).
  auto gemm = [&](int c0, int c1, int64_t n0, int64_t n1) {
    const int64_t nc = n1 - n0;
    for (int c = c0; c < c1; ++c) {
      float* row = out + static_cast<size_t>(c) * n + n0;
      const float b = conv.bias[c];
      if (residual_in_out) {
        for (int64_t i = 0; i < nc; ++i) row[i] += b;
      } else {
        std::fill(row, row + nc, b);
      }
    }
    using Strided = Eigen::OuterStride<>;
    Eigen::Map<MatrixRM, 0, Strided> om(out + static_cast<size_t>(c0) * n + n0, c1 - c0, nc,
                                        Strided(n));
    om.noalias() += ConstMatrixMapRM(conv.weight + static_cast<size_t>(c0) * kk, c1 - c0, kk) *
                    Eigen::Map<const MatrixRM, 0, Strided>(rhs + n0, kk, nc, Strided(n));
    if (relu) {
      for (int c = c0; c < c1; ++c) {
        float* row = out + static_cast<size_t>(c) * n + n0;
        for (int64_t i = 0; i < nc; ++i) row[i] = std::max(row[i], 0.0f);
      }
    }
  };

  if (threads == 1) {
    if (!direct) im2col(0, kk, 0, n);
    gemm(0, conv.cout, 0, n);
    return o;
  }
  // Each task packs its own copy of the operand it shares with the others: split the columns
  // (sharing the weights) when the weights are the smaller operand, else the output channels
  // (sharing the im2col matrix, which is then built first, split by rows).
  if (conv.cout <= n) {
    int64_t per_task = (n + threads - 1) / threads;
    per_task = (per_task + 15) / 16 * 16;
    const int tasks = static_cast<int>((n + per_task - 1) / per_task);
    RunTasks(parallel, tasks, [&](int t) {
      const int64_t n0 = t * per_task, n1 = std::min(n, n0 + per_task);
      if (!direct) im2col(0, kk, n0, n1);
      gemm(0, conv.cout, n0, n1);
    });
  } else {
    if (!direct) {
      const int64_t per_task = (kk + threads - 1) / threads;
      RunTasks(parallel, static_cast<int>((kk + per_task - 1) / per_task),
               [&](int t) { im2col(t * per_task, std::min(kk, (t + 1) * per_task), 0, n); });
    }
    int per_task = (conv.cout + threads - 1) / threads;
    per_task = (per_task + 15) / 16 * 16;
    RunTasks(parallel, (conv.cout + per_task - 1) / per_task,
             [&](int t) { gemm(t * per_task, std::min(conv.cout, (t + 1) * per_task), 0, n); });
  }
  return o;
}

void ResNetEncoder::Forward(const float* images, int batch, int height, int width, float* features,
                            Workspace* workspace, const ParallelFor* parallel) const {
  if (batch <= 0 || height <= 0 || width <= 0) return;
  // Without a caller's workspace, each thread keeps its own: a fresh one is tens of MB of
  // allocation and page faults per call.
  static thread_local Workspace local;
  Workspace& ws = workspace != nullptr ? *workspace : local;
  FeatureMap fmap;
  if (!ForwardDnnl(images, batch, height, width, ws, NumThreads(parallel), &fmap)) {
    ForwardEigen(images, batch, height, width, ws, parallel, &fmap);
  }
  if (spatial_softmax_) {
    SpatialSoftmax(fmap, features, ws, parallel);
    return;
  }
  float* pooled =
      has_head_ ? Ensure(ws.pooled, static_cast<size_t>(batch) * feature_dim_) : features;
  AveragePool(fmap, pooled);
  if (has_head_) Head(pooled, batch, features, ws);
}

void ResNetEncoder::AveragePool(const FeatureMap& f, float* pooled) {
  const size_t hw = static_cast<size_t>(f.h) * f.w;
  for (int c = 0; c < f.c; ++c) {
    for (int b = 0; b < f.b; ++b) {
      const float* p = f.data + c * f.cstride + b * f.bstride;
      double sum = 0;
      for (size_t i = 0; i < hw; ++i) sum += p[i];
      pooled[static_cast<size_t>(b) * f.c + c] = static_cast<float>(sum / double(hw));
    }
  }
}

namespace {
// torch.linspace(-1, 1, n) in float32, as PyTorch's CPU kernel computes it: from the start
// for the first half, from the end for the second; [-1] when n == 1.
std::vector<float> Linspace(int n) {
  std::vector<float> v(n, -1.0f);
  if (n <= 1) return v;
  const float step = 2.0f / static_cast<float>(n - 1);
  const int halfway = n / 2;
  for (int i = 0; i < n; ++i) {
    v[i] = i < halfway ? -1.0f + step * static_cast<float>(i)
                       : 1.0f - step * static_cast<float>(n - i - 1);
  }
  return v;
}
}  // namespace

void ResNetEncoder::SpatialSoftmax(const FeatureMap& f, float* features, Workspace& ws,
                                   const ParallelFor* parallel) const {
  const int k = keypoints_.out;
  const int64_t hw = int64_t{f.h} * f.w;
  const std::vector<float> pos_x = Linspace(f.w), pos_y = Linspace(f.h);
  float* logits = Ensure(ws.logits, static_cast<size_t>(f.b) * k * hw);
  RunTasks(parallel, f.b, [&](int b) {
    // logits [K, H*W] = W [K, C] * F_b [C, H*W] + bias.
    MatrixMapRM l(logits + static_cast<size_t>(b) * k * hw, k, hw);
    using Strided = Eigen::OuterStride<>;
    l.noalias() =
        ConstMatrixMapRM(keypoints_.weight, k, keypoints_.in) *
        Eigen::Map<const MatrixRM, 0, Strided>(f.data + b * f.bstride, f.c, hw, Strided(f.cstride));
    float* out = features + static_cast<size_t>(b) * 2 * k;
    for (int j = 0; j < k; ++j) {
      float* row = l.data() + j * hw;
      const float bias = keypoints_.bias[j];
      float m = -std::numeric_limits<float>::infinity();
      for (int64_t p = 0; p < hw; ++p) {
        row[p] += bias;
        m = std::max(m, row[p]);
      }
      // Softmax with the maximum subtracted (no overflow), then the expected coordinates.
      double sum = 0, sx = 0, sy = 0;
      for (int y = 0; y < f.h; ++y) {
        for (int x = 0; x < f.w; ++x) {
          const double e = std::exp(row[int64_t{y} * f.w + x] - m);
          sum += e;
          sx += e * pos_x[x];
          sy += e * pos_y[y];
        }
      }
      out[2 * j] = static_cast<float>(sx / sum);
      out[2 * j + 1] = static_cast<float>(sy / sum);
    }
  });
}

void ResNetEncoder::ForwardEigen(const float* images, int batch, int height, int width,
                                 Workspace& ws, const ParallelFor* parallel,
                                 FeatureMap* out) const {
  // Stem: conv1 7x7/2 + ReLU from the [B, 3, H, W] input.
  const Act in{3, batch, height, width};
  const size_t hw = static_cast<size_t>(height) * width;
  Act g{stem_.cout, batch, ConvOutSize(height, 7, 2, 3), ConvOutSize(width, 7, 2, 3)};
  RunConv(stem_, images, in, hw, 3 * hw, Ensure(ws.t1, g.size()), false, true, ws, parallel);

  // Max pool 3x3/2, padding 1 (padding never wins: the window always holds a real pixel).
  {
    Act pg{g.c, g.b, ConvOutSize(g.h, 3, 2, 1), ConvOutSize(g.w, 3, 2, 1)};
    const float* src = ws.t1.data();
    float* dst = Ensure(ws.x, pg.size());
    const int planes = g.c * g.b;
    const int threads = NumThreads(parallel);
    const int per_task = (planes + threads - 1) / threads;
    RunTasks(parallel, (planes + per_task - 1) / per_task, [&](int t) {
      for (int pl = t * per_task; pl < std::min(planes, (t + 1) * per_task); ++pl) {
        const float* sp = src + static_cast<size_t>(pl) * g.h * g.w;
        float* dp = dst + static_cast<size_t>(pl) * pg.h * pg.w;
        for (int oh = 0; oh < pg.h; ++oh) {
          const int h0 = std::max(0, oh * 2 - 1), h1 = std::min(g.h, oh * 2 + 2);
          for (int ow = 0; ow < pg.w; ++ow) {
            const int w0 = std::max(0, ow * 2 - 1), w1 = std::min(g.w, ow * 2 + 2);
            float m = -std::numeric_limits<float>::infinity();
            for (int y = h0; y < h1; ++y) {
              for (int x = w0; x < w1; ++x) m = std::max(m, sp[y * g.w + x]);
            }
            dp[oh * pg.w + ow] = m;
          }
        }
      }
    });
    g = pg;
  }

  // Residual stages; the current activation lives in ws.x.
  for (const Block& blk : blocks_) {
    const size_t cs = static_cast<size_t>(g.b) * g.h * g.w;
    const size_t bs = static_cast<size_t>(g.h) * g.w;
    auto out_geom = [&](const Conv& c, const Act& a) {
      return Act{c.cout, a.b, ConvOutSize(a.h, c.k, c.stride, c.pad),
                 ConvOutSize(a.w, c.k, c.stride, c.pad)};
    };
    // The residual: the input itself, or the downsample conv's output in ws.d.
    Act rg = g;
    if (blk.has_downsample) {
      rg = out_geom(blk.downsample, g);
      RunConv(blk.downsample, ws.x.data(), g, cs, bs, Ensure(ws.d, rg.size()), false, false, ws,
              parallel);
    }
    float* residual = blk.has_downsample ? ws.d.data() : ws.x.data();
    const Act g1 = out_geom(blk.conv1, g);
    RunConv(blk.conv1, ws.x.data(), g, cs, bs, Ensure(ws.t1, g1.size()), false, true, ws, parallel);
    const size_t cs1 = static_cast<size_t>(g1.b) * g1.h * g1.w;
    const size_t bs1 = static_cast<size_t>(g1.h) * g1.w;
    if (bottleneck_) {
      const Act g2 = out_geom(blk.conv2, g1);
      RunConv(blk.conv2, ws.t1.data(), g1, cs1, bs1, Ensure(ws.t2, g2.size()), false, true, ws,
              parallel);
      const size_t cs2 = static_cast<size_t>(g2.b) * g2.h * g2.w;
      const size_t bs2 = static_cast<size_t>(g2.h) * g2.w;
      RunConv(blk.conv3, ws.t2.data(), g2, cs2, bs2, residual, true, true, ws, parallel);
    } else {
      RunConv(blk.conv2, ws.t1.data(), g1, cs1, bs1, residual, true, true, ws, parallel);
    }
    if (blk.has_downsample) std::swap(ws.x, ws.d);
    g = rg;
  }

  // [C][B][H][W] in ws.x.
  out->data = ws.x.data();
  out->c = g.c;
  out->b = g.b;
  out->h = g.h;
  out->w = g.w;
  out->bstride = static_cast<size_t>(g.h) * g.w;
  out->cstride = out->bstride * g.b;
}

void ResNetEncoder::Head(const float* pooled, int batch, float* features, Workspace& ws) const {
  // Deltas head: ReLU(fc2(ReLU(fc0(x)))).
  auto linear_relu = [&](const Linear& l, const float* x, float* y) {
    MatrixMapRM ym(y, batch, l.out);
    ym.noalias() =
        ConstMatrixMapRM(x, batch, l.in) * ConstMatrixMapRM(l.weight, l.out, l.in).transpose();
    const Eigen::Map<const Eigen::RowVectorXf> bias(l.bias, l.out);
    ym.rowwise() += bias;
    ym = ym.cwiseMax(0.0f);
  };
  float* hidden = Ensure(ws.hidden, static_cast<size_t>(batch) * fc0_.out);
  linear_relu(fc0_, pooled, hidden);
  linear_relu(fc2_, hidden, features);
}

}  // namespace diffclone
