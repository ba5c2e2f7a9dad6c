// The visual encoder: torchvision ResNet-18/34 (BasicBlock) and ResNet-50 (Bottleneck v1.5,
// stride in the 3x3 conv) in eval mode, of any base width w (torchvision's is 64: conv1 has w
// channels, the stages w, 2w, 4w, 8w planes, Bottlenecks output 4x), with every BatchNorm
// folded into the convolution before it at export (docs/weights-format.md). Then one of:
// global average pooling (head "none"); average pooling and the Deltas head (fc.0 Linear,
// ReLU, fc.2 Linear, ReLU); or the spatial softmax head on the last feature map F [C, H, W]:
// K keypoint logits (a 1x1 conv, the temperature folded in at export), a softmax over the
// H*W positions of each, and its expected coordinates x = sum p * linspace(-1, 1, W)[col],
// y = sum p * linspace(-1, 1, H)[row]: features [x_0, y_0, x_1, y_1, ...] (2K values).
//
// Two backends compute the same network. With oneDNN (built when libdnnl is found, the
// default): one oneDNN convolution primitive per layer, bias + ReLU and the residual sum fused
// as post-ops, activations in oneDNN's blocked layouts (nChw16c) between layers, weights
// reordered into the primitives' layouts once. Primitives are built per (batch, height, width,
// threads) at first use and cached. An int8 file (docs/weights-format.md, "int8") can run in
// int8 there: every convolution but the stem on u8 activations and s8 weights, the ranges of
// the activations static, from the file's calibrated `output_max` of each convolution. Without
// oneDNN (or when it cannot handle a shape): Eigen, activations kept as [C][B][H][W] (channel-major
// over the whole batch), so every convolution is one GEMM: W [Cout, Cin*k*k] times the im2col
// matrix [Cin*k*k, B*Ho*Wo] (1x1 stride-1 convolutions use the activation itself), with bias,
// residual and ReLU fused around it.
#ifndef DIFFCLONE_MODEL_RESNET_H_
#define DIFFCLONE_MODEL_RESNET_H_

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "model/model_config.h"
#include "model/parallel.h"
#include "model/tensor.h"
#include "model/weights_file.h"

namespace diffclone {

class ResNetEncoder {
 public:
  struct Options {
    // Speed mode: oneDNN convolutions on bf16 activations and weights (AVX512-BF16, f32
    // accumulation; bias, average pool and head in f32), about twice as fast. Features then
    // differ from PyTorch's fp32 by up to ~7e-2 of their largest value (tests/resnet_test.cc
    // reports it); fp32, the default, is the parity mode (~1e-5). Ignored without oneDNN.
    bool bf16 = false;
    // int8 mode (an int8 file, oneDNN builds): every convolution but the stem on oneDNN's
    // u8 x s8 kernels (int32 sums; bias, residual sum and ReLU fused, then requantized to the
    // next layer's u8 range), the stem in bf16 or f32 as `bf16` says, its max-pooled output
    // quantized once; the last feature map back in f32 for the head. Load fails without oneDNN
    // or on a file whose encoder is not int8. Off, an int8 file's convolutions run on their
    // dequantized weights (the parity mode of the quantization alone).
    bool int8 = false;
  };

  // Scratch memory for Forward. Reusing one per thread avoids reallocating (and page-faulting)
  // a few tens of MB per call; a Workspace must not be shared by concurrent calls.
  class Workspace {
   public:
    Workspace() = default;
    size_t bytes() const;

   private:
    friend class ResNetEncoder;
    std::vector<float> x, t1, t2, d;  // Activations.
    std::vector<float> col;           // im2col matrix.
    std::vector<float> pooled, hidden;
    std::vector<float> logits;  // Spatial softmax: [batch, keypoints, H*W].
    std::vector<float> dnnl;    // oneDNN activations and scratchpad, 64-byte aligned inside.
  };

  // Builds the encoder named by config.arch ("resnet18", "resnet34", "resnet50") and
  // config.width from the "encoder." tensors of `weights`, each checked for its exact shape;
  // with config.head == "deltas_mlp" also the head (fc.0 [output_dim, features],
  // fc.2 [output_dim, output_dim]); with "spatial_softmax" the keypoint conv
  // (spatial_softmax.keypoints.weight [output_dim / 2, features, 1, 1], .bias). Fails naming
  // the tensor when one is missing or misshapen, when config.output_dim disagrees with the
  // architecture, or when an "encoder." tensor is left unused. `weights` must outlive the
  // encoder.
  static absl::StatusOr<std::unique_ptr<ResNetEncoder>> Load(const WeightsFile& weights,
                                                             const EncoderConfig& config,
                                                             const Options& options);
  static absl::StatusOr<std::unique_ptr<ResNetEncoder>> Load(const WeightsFile& weights,
                                                             const EncoderConfig& config) {
    return Load(weights, config, Options());
  }

  // True when this build runs the encoder on oneDNN, so Options::bf16 and int8 take effect.
  static bool HasBf16Mode();
  static bool HasInt8Mode() { return HasBf16Mode(); }
  // True when the file stores the encoder's convolutions (but the stem) in int8, each with
  // its encoder.<conv>.output_max: what Options::int8 runs.
  static bool IsInt8File(const WeightsFile& weights);

  ~ResNetEncoder();
  ResNetEncoder(const ResNetEncoder&) = delete;
  ResNetEncoder& operator=(const ResNetEncoder&) = delete;

  const std::string& arch() const { return arch_; }
  int width() const { return width_; }
  const std::string& head() const { return head_; }
  bool int8() const { return int8_; }
  // Size of one feature vector: the pooled width (8w or 32w: 512 or 2048 for w = 64), or
  // the head's output.
  int output_dim() const { return output_dim_; }
  // Multiply-adds of one image at the given size (for benchmarks).
  double MacsPerImage(int height, int width) const;

  // images: [batch, 3, height, width] normalized (Preprocess), C order. features:
  // [batch, output_dim]. Any height, width >= 1 works (the network is fully convolutional up
  // to the average pool or the spatial softmax); batch <= 0 does nothing. Thread-safe: const, all
  // scratch is in `workspace` (a thread-local one when null). `parallel` (may be null: one thread)
  // gives the thread count. oneDNN runs on its own OpenMP threads, that many per call (only
  // parallel->num_threads is used); the Eigen path splits im2col by rows and each
  // convolution's GEMM by output channels through parallel->run.
  void Forward(const float* images, int batch, int height, int width, float* features,
               Workspace* workspace = nullptr, const ParallelFor* parallel = nullptr) const;

 private:
  struct Conv {
    int cin = 0, cout = 0, k = 1, stride = 1, pad = 0;
    const float* weight = nullptr;  // [cout, cin * k * k]
    const float* bias = nullptr;    // [cout]
    // An int8 file's: weight = qweight * weight_scale[output channel]; out_max is the largest
    // value the convolution stores (after its ReLU, and the residual sum for a block's last
    // one; |value| for a downsample), from calibration.
    const int8_t* qweight = nullptr;      // [cout, cin * k * k]
    const float* weight_scale = nullptr;  // [cout]
    float out_max = 0;
  };
  struct Block {
    Conv conv1, conv2, conv3;  // conv3 only for bottlenecks.
    bool has_downsample = false;
    Conv downsample;
  };
  struct Linear {
    int in = 0, out = 0;
    const float* weight = nullptr;  // [out, in]
    const float* bias = nullptr;    // [out]
  };
  // Geometry of an activation [C][B][H][W].
  struct Act {
    int c = 0, b = 0, h = 0, w = 0;
    size_t size() const { return static_cast<size_t>(c) * b * h * w; }
  };

  // The last stage's output, inside the Workspace: element (channel c, image b, row y,
  // column x) at data[c * cstride + b * bstride + y * w + x].
  struct FeatureMap {
    const float* data = nullptr;
    int c = 0, b = 0, h = 0, w = 0;
    size_t cstride = 0, bstride = 0;
  };

  struct Dnnl;  // oneDNN engine, reordered weights and the per-shape primitive cache.

  ResNetEncoder();
  // The backbone up to layer4's final ReLU. The oneDNN path returns false when oneDNN is not
  // built in or cannot run this shape.
  bool ForwardDnnl(const float* images, int batch, int height, int width, Workspace& ws,
                   int threads, FeatureMap* out) const;
  void ForwardEigen(const float* images, int batch, int height, int width, Workspace& ws,
                    const ParallelFor* parallel, FeatureMap* out) const;
  // Global average pool into pooled [batch, feature_dim].
  static void AveragePool(const FeatureMap& f, float* pooled);
  // The Deltas head on pooled [batch, feature_dim] into features [batch, output_dim].
  void Head(const float* pooled, int batch, float* features, Workspace& ws) const;
  // The spatial softmax head into features [batch, 2 * keypoints].
  void SpatialSoftmax(const FeatureMap& f, float* features, Workspace& ws,
                      const ParallelFor* parallel) const;

  // out = act(conv(in) + bias [+ residual]). `in` has channel stride in_cstride and batch
  // stride in_bstride (the internal layout has in_cstride = B*H*W, in_bstride = H*W). When
  // `residual_in_out` is set, `out` already holds the residual and is added to. Returns the
  // output geometry.
  Act RunConv(const Conv& conv, const float* in, const Act& in_geom, size_t in_cstride,
              size_t in_bstride, float* out, bool residual_in_out, bool relu, Workspace& ws,
              const ParallelFor* parallel) const;

  std::string arch_;
  int width_ = 64;
  std::string head_;
  bool bottleneck_ = false;
  bool int8_ = false;  // Options::int8.
  Conv stem_;
  std::vector<Block> blocks_;
  int feature_dim_ = 0;
  bool has_head_ = false;  // Deltas.
  Linear fc0_, fc2_;
  bool spatial_softmax_ = false;
  Linear keypoints_;  // [keypoints, feature_dim]: the 1x1 conv over the last feature map.
  int output_dim_ = 0;
  std::unique_ptr<Dnnl> dnnl_;  // Null without oneDNN.
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_RESNET_H_
