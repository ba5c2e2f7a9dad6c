// ConditionalUnet1D: against a naive double-precision re-implementation of Diffusion Policy's
// module on random weights for several configurations (no fixtures needed), and against the
// PyTorch references of the parity fixtures (tests/fixtures.md). Tests that load the full-size
// model have "Full" in their names so sanitizer runs can filter them out.
#include "model/unet.h"

#include <unistd.h>
#include <zlib.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <random>
#include <thread>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "model/model_config.h"
#include "model/weights_file.h"
#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::HasSubstr;

std::vector<float> RandomVector(size_t n, uint32_t seed, float scale = 1.0f) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> d(0.0f, scale);
  std::vector<float> v(n);
  for (float& x : v) x = d(rng);
  return v;
}

// --- Layer primitives ---------------------------------------------------------------------------

TEST(LayersTest, GemmMatchesNaive) {
  // Covers the small-N kernel (tile and K remainders) and Eigen's path, plain and transposed.
  for (bool trans_a : {false, true}) {
    for (int m : {1, 2, 3, 5, 7}) {
      for (int k : {1, 7, 8, 9, 35}) {
        for (int n : {1, 2, 3, 4, 5, 7, 8, 9, 17}) {
          const std::vector<float> a = RandomVector(size_t(m) * k, m * 100 + k);
          const std::vector<float> b = RandomVector(size_t(k) * n, n * 7 + k);
          for (bool accumulate : {false, true}) {
            std::vector<float> out = RandomVector(size_t(m) * n, 5);
            std::vector<double> expect(out.begin(), out.end());
            for (int i = 0; i < m; ++i)
              for (int j = 0; j < n; ++j) {
                double s = accumulate ? expect[i * n + j] : 0.0;
                for (int l = 0; l < k; ++l) {
                  const float av = trans_a ? a[size_t(l) * m + i] : a[size_t(i) * k + l];
                  s += double(av) * b[size_t(l) * n + j];
                }
                expect[i * n + j] = s;
              }
            Gemm(a.data(), trans_a, m, k, b.data(), n, out.data(), accumulate);
            for (size_t i = 0; i < out.size(); ++i) {
              ASSERT_NEAR(out[i], expect[i], 1e-4 * (1 + std::abs(expect[i])))
                  << "m=" << m << " k=" << k << " n=" << n << " trans_a=" << trans_a
                  << " accumulate=" << accumulate << " i=" << i;
            }
          }
        }
      }
    }
  }
}

TEST(LayersTest, MishIsSafeForLargeInputs) {
  auto ref = [](double x) { return x * std::tanh(std::log1p(std::exp(x))); };
  std::vector<float> xs = {-1000.f, -100.f, -20.f, -5.f, -1.f, -1e-3f, 0.f,  1e-3f, 0.5f,
                           1.f,     3.f,    19.f,  20.f, 21.f, 50.f,   1e4f, 1e30f};
  std::vector<float> vec = xs;
  MishInPlace(vec.data(), int64_t(vec.size()));
  for (size_t i = 0; i < xs.size(); ++i) {
    const double x = xs[i];
    const double expect = x > 700 ? x : ref(x);
    EXPECT_NEAR(Mish(xs[i]), expect, 1e-6 * (1 + std::abs(expect))) << x;
    EXPECT_NEAR(vec[i], expect, 1e-6 * (1 + std::abs(expect))) << x;
    EXPECT_TRUE(std::isfinite(vec[i])) << x;
  }
  EXPECT_FLOAT_EQ(Mish(1.0f), 0.86509836f);
}

// --- A synthetic weights file -----------------------------------------------------------------

struct Param {
  Shape shape;
  std::vector<float> v;
};
using Params = std::map<std::string, Param>;

// Writes `params` as a minimal valid .bin file (docs/weights-format.md): the reader needs only
// "format" and "tensors" from the metadata.
void WriteWeights(const std::string& path, const Params& params) {
  nlohmann::json tensors = nlohmann::json::array();
  std::string data;
  for (const auto& [name, p] : params) {
    data.resize((data.size() + 63) / 64 * 64, '\0');
    tensors.push_back({{"name", name},
                       {"dtype", "f32"},
                       {"shape", p.shape},
                       {"offset", data.size()},
                       {"nbytes", p.v.size() * 4}});
    data.append(reinterpret_cast<const char*>(p.v.data()), p.v.size() * 4);
  }
  const std::string meta =
      nlohmann::json{{"format", "diffclone-weights"}, {"tensors", tensors}}.dump();
  const uint64_t data_offset = (64 + meta.size() + 63) / 64 * 64;
  std::string out(data_offset, '\0');
  std::memcpy(out.data() + 64, meta.data(), meta.size());
  out += data;
  auto put32 = [&](size_t at, uint32_t v) { std::memcpy(out.data() + at, &v, 4); };
  auto put64 = [&](size_t at, uint64_t v) { std::memcpy(out.data() + at, &v, 8); };
  auto crc = [](const char* p, size_t n) {
    return static_cast<uint32_t>(crc32(0, reinterpret_cast<const Bytef*>(p), n));
  };
  std::memcpy(out.data(), "DIFFCLON", 8);
  put32(8, 1);
  put32(12, 64);
  put64(16, 64);
  put64(24, meta.size());
  put64(32, data_offset);
  put64(40, data.size());
  put32(48, crc(meta.data(), meta.size()));
  put32(52, crc(data.data(), data.size()));
  put32(56, 0);
  put32(60, crc(out.data(), 60));
  std::ofstream(path, std::ios::binary).write(out.data(), out.size());
}

// Random parameters with the state-dict names and shapes of ConditionalUnet1D(config).
Params MakeParams(const UnetConfig& c, uint32_t seed) {
  std::mt19937 rng(seed);
  Params params;
  auto add = [&](const std::string& name, Shape shape, double fan_in) {
    std::uniform_real_distribution<float> u(-1.0f, 1.0f);
    const float scale = static_cast<float>(1.0 / std::sqrt(std::max(fan_in, 1.0)));
    Param p{shape, std::vector<float>(NumElements(shape))};
    for (float& x : p.v) x = u(rng) * scale;
    params["unet." + name] = std::move(p);
  };
  auto add_affine = [&](const std::string& name, int ch) {
    std::uniform_real_distribution<float> u(0.5f, 1.5f), v(-0.5f, 0.5f);
    Param w{{ch}, std::vector<float>(ch)}, b{{ch}, std::vector<float>(ch)};
    for (float& x : w.v) x = u(rng);
    for (float& x : b.v) x = v(rng);
    params["unet." + name + ".weight"] = std::move(w);
    params["unet." + name + ".bias"] = std::move(b);
  };
  const int k = c.kernel_size;
  const int cond_dim = c.diffusion_step_embed_dim + c.global_cond_dim;
  auto conv = [&](const std::string& name, int cin, int cout, int kk) {
    add(name + ".weight", {cout, cin, kk}, cin * kk);
    add(name + ".bias", {cout}, 1);
  };
  auto block = [&](const std::string& p, int cin, int cout) {
    conv(p + "blocks.0.block.0", cin, cout, k);
    add_affine(p + "blocks.0.block.1", cout);
    conv(p + "blocks.1.block.0", cout, cout, k);
    add_affine(p + "blocks.1.block.1", cout);
    const int ch = c.cond_predict_scale ? 2 * cout : cout;
    add(p + "cond_encoder.1.weight", {ch, cond_dim}, cond_dim / 4.0);
    add(p + "cond_encoder.1.bias", {ch}, 1);
    if (cin != cout) conv(p + "residual_conv", cin, cout, 1);
  };
  const int dsed = c.diffusion_step_embed_dim;
  add("diffusion_step_encoder.1.weight", {4 * dsed, dsed}, dsed);
  add("diffusion_step_encoder.1.bias", {4 * dsed}, 1);
  add("diffusion_step_encoder.3.weight", {dsed, 4 * dsed}, 4 * dsed);
  add("diffusion_step_encoder.3.bias", {dsed}, 1);
  std::vector<int> dims = {c.input_dim};
  dims.insert(dims.end(), c.down_dims.begin(), c.down_dims.end());
  const int levels = static_cast<int>(c.down_dims.size());
  for (int l = 0; l < levels; ++l) {
    const std::string p = "down_modules." + std::to_string(l) + ".";
    block(p + "0.", dims[l], dims[l + 1]);
    block(p + "1.", dims[l + 1], dims[l + 1]);
    if (l < levels - 1) conv(p + "2.conv", dims[l + 1], dims[l + 1], 3);
  }
  block("mid_modules.0.", dims.back(), dims.back());
  block("mid_modules.1.", dims.back(), dims.back());
  for (int j = 0; j < levels - 1; ++j) {
    const int l = levels - 1 - j;
    const std::string p = "up_modules." + std::to_string(j) + ".";
    block(p + "0.", 2 * dims[l + 1], dims[l]);
    block(p + "1.", dims[l], dims[l]);
    add(p + "2.conv.weight", {dims[l], dims[l], 4}, dims[l] * 2);
    add(p + "2.conv.bias", {dims[l]}, 1);
  }
  conv("final_conv.0.block.0", c.down_dims[0], c.down_dims[0], k);
  add_affine("final_conv.0.block.1", c.down_dims[0]);
  conv("final_conv.1", c.down_dims[0], c.input_dim, 1);
  return params;
}

// --- The naive reference: PyTorch's module, literally, in double ------------------------------

struct Act {  // (B, C, T)
  int b = 0, c = 0, t = 0;
  std::vector<double> v;
  Act(int b_, int c_, int t_) : b(b_), c(c_), t(t_), v(size_t(b_) * c_ * t_, 0.0) {}
  double& at(int i, int ch, int s) { return v[(size_t(i) * c + ch) * t + s]; }
  double at(int i, int ch, int s) const { return v[(size_t(i) * c + ch) * t + s]; }
};

class Reference {
 public:
  Reference(const Params& p, const UnetConfig& c) : p_(p), c_(c) {}

  std::vector<float> Forward(const std::vector<float>& sample, int batch, int horizon, int step,
                             const std::vector<float>& global_cond) const {
    const int cin = c_.input_dim;
    Act x(batch, cin, horizon);
    for (int i = 0; i < batch; ++i)
      for (int s = 0; s < horizon; ++s)
        for (int ch = 0; ch < cin; ++ch)
          x.at(i, ch, s) = sample[(size_t(i) * horizon + s) * cin + ch];
    // Time embedding.
    const int dsed = c_.diffusion_step_embed_dim, half = dsed / 2;
    std::vector<double> pe(dsed);
    const double f = std::log(10000.0) / (half - 1);
    for (int j = 0; j < half; ++j) {
      pe[j] = std::sin(step * std::exp(-j * f));
      pe[half + j] = std::cos(step * std::exp(-j * f));
    }
    std::vector<double> h = Mish(Linear("diffusion_step_encoder.1", pe));
    const std::vector<double> temb = Linear("diffusion_step_encoder.3", h);
    std::vector<std::vector<double>> cond(batch);
    for (int i = 0; i < batch; ++i) {
      cond[i] = temb;
      for (int k = 0; k < c_.global_cond_dim; ++k) {
        cond[i].push_back(global_cond[size_t(i) * c_.global_cond_dim + k]);
      }
    }
    std::vector<int> dims = {cin};
    dims.insert(dims.end(), c_.down_dims.begin(), c_.down_dims.end());
    const int levels = static_cast<int>(c_.down_dims.size());
    std::vector<Act> hs;
    for (int l = 0; l < levels; ++l) {
      const std::string p = "down_modules." + std::to_string(l) + ".";
      x = Block(p + "0.", x, cond);
      x = Block(p + "1.", x, cond);
      hs.push_back(x);
      if (l < levels - 1) x = Conv(p + "2.conv", x, 2, 1);
    }
    x = Block("mid_modules.0.", x, cond);
    x = Block("mid_modules.1.", x, cond);
    for (int j = 0; j < levels - 1; ++j) {
      const std::string p = "up_modules." + std::to_string(j) + ".";
      const Act skip = hs.back();
      hs.pop_back();
      Act cat(batch, x.c + skip.c, x.t);
      for (int i = 0; i < batch; ++i)
        for (int s = 0; s < x.t; ++s) {
          for (int ch = 0; ch < x.c; ++ch) cat.at(i, ch, s) = x.at(i, ch, s);
          for (int ch = 0; ch < skip.c; ++ch) cat.at(i, x.c + ch, s) = skip.at(i, ch, s);
        }
      x = Block(p + "0.", cat, cond);
      x = Block(p + "1.", x, cond);
      x = ConvTranspose(p + "2.conv", x);
    }
    x = Conv("final_conv.0.block.0", x, 1, c_.kernel_size / 2);
    GroupNormMish("final_conv.0.block.1", &x);
    x = Conv("final_conv.1", x, 1, 0);
    std::vector<float> out(size_t(batch) * horizon * cin);
    for (int i = 0; i < batch; ++i)
      for (int s = 0; s < horizon; ++s)
        for (int ch = 0; ch < cin; ++ch) out[(size_t(i) * horizon + s) * cin + ch] = x.at(i, ch, s);
    return out;
  }

 private:
  const Param& P(const std::string& name) const { return p_.at("unet." + name); }

  static double Mish1(double x) { return x * std::tanh(std::log1p(std::exp(x))); }
  static std::vector<double> Mish(std::vector<double> v) {
    for (double& x : v) x = Mish1(x);
    return v;
  }

  std::vector<double> Linear(const std::string& name, const std::vector<double>& x) const {
    const Param& w = P(name + ".weight");
    const Param& b = P(name + ".bias");
    const int out = w.shape[0], in = w.shape[1];
    std::vector<double> y(out);
    for (int o = 0; o < out; ++o) {
      double s = b.v[o];
      for (int i = 0; i < in; ++i) s += double(w.v[size_t(o) * in + i]) * x[i];
      y[o] = s;
    }
    return y;
  }

  Act Conv(const std::string& name, const Act& x, int stride, int pad) const {
    const Param& w = P(name + ".weight");
    const Param& b = P(name + ".bias");
    const int cout = w.shape[0], cin = w.shape[1], k = w.shape[2];
    const int tout = (x.t + 2 * pad - k) / stride + 1;
    Act y(x.b, cout, tout);
    for (int i = 0; i < x.b; ++i)
      for (int o = 0; o < cout; ++o)
        for (int s = 0; s < tout; ++s) {
          double acc = b.v[o];
          for (int ci = 0; ci < cin; ++ci)
            for (int j = 0; j < k; ++j) {
              const int src = s * stride + j - pad;
              if (src >= 0 && src < x.t)
                acc += double(w.v[(size_t(o) * cin + ci) * k + j]) * x.at(i, ci, src);
            }
          y.at(i, o, s) = acc;
        }
    return y;
  }

  // ConvTranspose1d(d, d, 4, stride 2, padding 1) by its definition: y[o*2 - 1 + j] += w x[o].
  Act ConvTranspose(const std::string& name, const Act& x) const {
    const Param& w = P(name + ".weight");  // [in, out, 4]
    const Param& b = P(name + ".bias");
    const int cin = w.shape[0], cout = w.shape[1], k = w.shape[2];
    const int tout = (x.t - 1) * 2 - 2 + k;
    Act y(x.b, cout, tout);
    for (int i = 0; i < x.b; ++i) {
      for (int o = 0; o < cout; ++o)
        for (int s = 0; s < tout; ++s) y.at(i, o, s) = b.v[o];
      for (int ci = 0; ci < cin; ++ci)
        for (int s = 0; s < x.t; ++s)
          for (int o = 0; o < cout; ++o)
            for (int j = 0; j < k; ++j) {
              const int dst = s * 2 - 1 + j;
              if (dst >= 0 && dst < tout)
                y.at(i, o, dst) += double(w.v[(size_t(ci) * cout + o) * k + j]) * x.at(i, ci, s);
            }
    }
    return y;
  }

  void GroupNormMish(const std::string& name, Act* x) const {
    const Param& w = P(name + ".weight");
    const Param& b = P(name + ".bias");
    const int g = c_.n_groups, cpg = x->c / g;
    for (int i = 0; i < x->b; ++i)
      for (int gi = 0; gi < g; ++gi) {
        double mean = 0, var = 0;
        for (int ch = gi * cpg; ch < (gi + 1) * cpg; ++ch)
          for (int s = 0; s < x->t; ++s) mean += x->at(i, ch, s);
        mean /= cpg * x->t;
        for (int ch = gi * cpg; ch < (gi + 1) * cpg; ++ch)
          for (int s = 0; s < x->t; ++s) var += (x->at(i, ch, s) - mean) * (x->at(i, ch, s) - mean);
        var /= cpg * x->t;
        for (int ch = gi * cpg; ch < (gi + 1) * cpg; ++ch)
          for (int s = 0; s < x->t; ++s) {
            const double y = (x->at(i, ch, s) - mean) / std::sqrt(var + 1e-5) * w.v[ch] + b.v[ch];
            x->at(i, ch, s) = Mish1(y);
          }
      }
  }

  Act Block(const std::string& p, const Act& x,
            const std::vector<std::vector<double>>& cond) const {
    const int k = c_.kernel_size;
    Act out = Conv(p + "blocks.0.block.0", x, 1, k / 2);
    GroupNormMish(p + "blocks.0.block.1", &out);
    for (int i = 0; i < x.b; ++i) {
      const std::vector<double> e = Linear(p + "cond_encoder.1", Mish(cond[i]));
      for (int ch = 0; ch < out.c; ++ch)
        for (int s = 0; s < out.t; ++s) {
          double& v = out.at(i, ch, s);
          v = c_.cond_predict_scale ? e[ch] * v + e[out.c + ch] : v + e[ch];
        }
    }
    Act y = Conv(p + "blocks.1.block.0", out, 1, k / 2);
    GroupNormMish(p + "blocks.1.block.1", &y);
    const Act res = x.c != y.c ? Conv(p + "residual_conv", x, 1, 0) : x;
    for (size_t n = 0; n < y.v.size(); ++n) y.v[n] += res.v[n];
    return y;
  }

  const Params& p_;
  UnetConfig c_;
};

using testing::TempDir;

struct SyntheticCase {
  const char* name;
  UnetConfig config;
  int batch, horizon;
};

void PrintTo(const SyntheticCase& c, std::ostream* os) { *os << c.name; }

class SyntheticTest : public ::testing::TestWithParam<SyntheticCase> {};

TEST_P(SyntheticTest, MatchesNaiveReference) {
  const SyntheticCase& tc = GetParam();
  const UnetConfig& c = tc.config;
  const Params params = MakeParams(c, 1234);
  TempDir dir;
  const std::string path = dir / "unet.bin";
  WriteWeights(path, params);
  absl::StatusOr<std::unique_ptr<WeightsFile>> wf = WeightsFile::Open(path);
  ASSERT_TRUE(wf.ok()) << wf.status();
  absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> unet = ConditionalUnet1D::Load(**wf, c);
  ASSERT_TRUE(unet.ok()) << unet.status();
  ASSERT_TRUE((*unet)->CheckShape(tc.batch, tc.horizon).ok());

  const Reference ref(params, c);
  const size_t n = size_t(tc.batch) * tc.horizon * c.input_dim;
  const std::vector<float> x = RandomVector(n, 7);
  const std::vector<float> gc = RandomVector(size_t(tc.batch) * c.global_cond_dim, 8);
  const ConditionalUnet1D::CondCache cond = (*unet)->PrecomputeCond(gc.data(), tc.batch);
  for (int t : {0, 1, 37, 99}) {
    std::vector<float> out(n);
    (*unet)->Forward(x.data(), tc.batch, tc.horizon, t, cond, out.data());
    const std::vector<float> expect = ref.Forward(x, tc.batch, tc.horizon, t, gc);
    const double err = testing::MaxRelativeError(out, expect);
    EXPECT_LT(err, 2e-5) << tc.name << " t=" << t;
    std::cout << tc.name << " t=" << t << ": max relative error " << err << "\n";
    // Also the one-shot overload, in place.
    std::vector<float> inplace = x;
    (*unet)->Forward(inplace.data(), tc.batch, tc.horizon, t, gc.data(), inplace.data());
    EXPECT_EQ(inplace, out) << tc.name << " t=" << t;
  }
}

UnetConfig Config(int input_dim, int gcd, int dsed, std::vector<int> dims, int k, int groups,
                  bool scale) {
  UnetConfig c;
  c.input_dim = input_dim;
  c.global_cond_dim = gcd;
  c.diffusion_step_embed_dim = dsed;
  c.down_dims = std::move(dims);
  c.kernel_size = k;
  c.n_groups = groups;
  c.cond_predict_scale = scale;
  return c;
}

INSTANTIATE_TEST_SUITE_P(
    Configs, SyntheticTest,
    ::testing::Values(SyntheticCase{"two_levels", Config(3, 5, 8, {8, 16}, 3, 2, true), 2, 8},
                      SyntheticCase{"one_level_bias_only_no_obs", Config(2, 0, 4, {4}, 1, 1, false),
                                    1, 3},
                      SyntheticCase{"four_levels_identity_residuals",
                                    Config(7, 11, 16, {16, 16, 32, 32}, 5, 4, true), 3, 16},
                      SyntheticCase{"three_levels_long_horizon_bias_only",
                                    Config(4, 9, 6, {8, 12, 16}, 7, 4, false), 2, 12}),
    [](const ::testing::TestParamInfo<SyntheticCase>& info) {
      return std::string(info.param.name);
    });

TEST(UnetLoadTest, ErrorsNameTheTensorOrField) {
  const UnetConfig c = Config(3, 5, 8, {8, 16}, 3, 2, true);
  TempDir dir;
  auto load_error = [&](const Params& params, const UnetConfig& config) {
    const std::string path = dir / "case.bin";
    WriteWeights(path, params);
    absl::StatusOr<std::unique_ptr<WeightsFile>> wf = WeightsFile::Open(path);
    EXPECT_TRUE(wf.ok()) << wf.status();
    if (!wf.ok()) return std::string();
    absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> unet = ConditionalUnet1D::Load(**wf, config);
    EXPECT_FALSE(unet.ok());
    return unet.ok() ? std::string() : std::string(unet.status().message());
  };
  Params missing = MakeParams(c, 1);
  missing.erase("unet.final_conv.1.bias");
  EXPECT_THAT(load_error(missing, c), HasSubstr("unet.final_conv.1.bias"));

  Params extra = MakeParams(c, 1);
  extra["unet.extra.weight"] = Param{{2}, {1.0f, 2.0f}};
  EXPECT_THAT(load_error(extra, c), HasSubstr("unet.extra.weight"));

  // The weights of a config without FiLM scale do not fit a config with it.
  UnetConfig no_scale = c;
  no_scale.cond_predict_scale = false;
  EXPECT_THAT(load_error(MakeParams(no_scale, 1), c), HasSubstr("cond_encoder.1.weight"));

  UnetConfig even_kernel = c;
  even_kernel.kernel_size = 4;
  EXPECT_THAT(load_error(MakeParams(c, 1), even_kernel), HasSubstr("kernel_size"));
  UnetConfig bad_groups = c;
  bad_groups.n_groups = 3;
  EXPECT_THAT(load_error(MakeParams(c, 1), bad_groups), HasSubstr("n_groups"));
  UnetConfig no_levels = c;
  no_levels.down_dims.clear();
  EXPECT_THAT(load_error(MakeParams(c, 1), no_levels), HasSubstr("down_dims"));
}

TEST(UnetLoadTest, CheckShape) {
  const UnetConfig c = Config(3, 5, 8, {8, 16, 16}, 3, 2, true);
  TempDir dir;
  WriteWeights(dir / "u.bin", MakeParams(c, 2));
  absl::StatusOr<std::unique_ptr<WeightsFile>> wf = WeightsFile::Open(dir / "u.bin");
  ASSERT_TRUE(wf.ok()) << wf.status();
  absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> unet = ConditionalUnet1D::Load(**wf, c);
  ASSERT_TRUE(unet.ok()) << unet.status();
  EXPECT_EQ((*unet)->horizon_multiple(), 4);
  EXPECT_TRUE((*unet)->CheckShape(1, 16).ok());
  EXPECT_TRUE((*unet)->CheckShape(5, 4).ok());
  EXPECT_THAT(std::string((*unet)->CheckShape(1, 6).message()), HasSubstr("multiple of 4"));
  EXPECT_THAT(std::string((*unet)->CheckShape(0, 16).message()), HasSubstr("batch"));
}

// --- Parity with the PyTorch references --------------------------------------------------------

struct Fixture {
  std::unique_ptr<WeightsFile> weights;
  std::unique_ptr<ConditionalUnet1D> unet;
  NpyArray x, cond, t, out;
  int batch = 0, horizon = 0;
};

// Loads DIFFCLONE_TESTDATA/<size>/<file> and the U-Net references; skips when the fixture is
// absent (CTest generates it first), fails on anything malformed.
bool LoadFixture(const std::string& size, const std::string& file, Fixture* f) {
  const std::string dir = testing::FixtureDir(size);
  const std::string path = dir + "/" + file;
  if (!std::filesystem::exists(path)) return false;
  absl::StatusOr<std::unique_ptr<WeightsFile>> wf = WeightsFile::Open(path);
  EXPECT_TRUE(wf.ok()) << wf.status();
  if (!wf.ok()) return false;
  absl::StatusOr<ModelConfig> config = ParseModelConfig((*wf)->metadata());
  EXPECT_TRUE(config.ok()) << config.status();
  if (!config.ok()) return false;
  absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> unet =
      ConditionalUnet1D::Load(**wf, config->unet);
  EXPECT_TRUE(unet.ok()) << unet.status();
  if (!unet.ok()) return false;
  f->weights = *std::move(wf);
  f->unet = *std::move(unet);
  f->x = testing::LoadNpy(dir + "/ref/unet_x.npy");
  f->cond = testing::LoadNpy(dir + "/ref/unet_cond.npy");
  f->t = testing::LoadNpy(dir + "/ref/unet_t.npy");
  f->out = testing::LoadNpy(dir + "/ref/unet_out.npy");
  if (f->x.shape.size() != 3 || f->out.shape.size() != 4 || f->t.i64.empty()) {
    ADD_FAILURE() << "unexpected reference shapes in " << dir;
    return false;
  }
  f->batch = static_cast<int>(f->x.shape[0]);
  f->horizon = static_cast<int>(f->x.shape[1]);
  EXPECT_EQ(f->x.shape[2], config->unet.input_dim);
  EXPECT_EQ(f->cond.shape, (Shape{f->batch, config->unet.global_cond_dim}));
  EXPECT_EQ(f->out.shape, (Shape{int64_t(f->t.i64.size()), f->batch, f->horizon, f->x.shape[2]}));
  return !::testing::Test::HasFailure();
}

// Runs every reference timestep with one CondCache (as a request does) and returns the worst
// relative error; prints each.
double ParityError(const Fixture& f, const std::string& label) {
  const size_t n = f.x.f32.size();
  const ConditionalUnet1D::CondCache cond = f.unet->PrecomputeCond(f.cond.f32.data(), f.batch);
  double worst = 0;
  for (size_t k = 0; k < f.t.i64.size(); ++k) {
    std::vector<float> out(n);
    const auto start = std::chrono::steady_clock::now();
    f.unet->Forward(f.x.f32.data(), f.batch, f.horizon, static_cast<int>(f.t.i64[k]), cond,
                    out.data());
    const double ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
    const std::span<const float> expect(f.out.f32.data() + k * n, n);
    const double err = testing::MaxRelativeError(out, expect);
    std::cout << label << " t=" << f.t.i64[k] << ": max relative error " << err << " (" << ms
              << " ms for batch " << f.batch << ")\n";
    worst = std::max(worst, err);
  }
  return worst;
}

TEST(UnetParityTest, TinyFp32) {
  Fixture f;
  if (!LoadFixture("tiny", "model.bin", &f)) {
    if (!HasFailure()) GTEST_SKIP() << "tiny fixture missing";
    return;
  }
  EXPECT_LT(ParityError(f, "tiny f32"), 1e-4);
}

TEST(UnetParityTest, TinyHalfPrecisionAndInt8Files) {
  for (const auto& [file, bound] : {std::pair<std::string, double>{"model_f16.bin", 5e-3},
                                    {"model_bf16.bin", 3e-2},
                                    {"model_int8.bin", 8e-2}}) {
    Fixture f;
    if (!LoadFixture("tiny", file, &f)) {
      if (!HasFailure()) GTEST_SKIP() << "tiny fixture missing";
      return;
    }
    // The references are of the fp32 model: this measures the cost of the narrower weights.
    EXPECT_LT(ParityError(f, "tiny " + file), bound) << file;
  }
}

// The per-request CondCache: items alone, in another order, and several requests in one
// batch all give the batched result for each item.
TEST(UnetParityTest, TinyCondCachePerBatchItem) {
  Fixture f;
  if (!LoadFixture("tiny", "model.bin", &f)) {
    if (!HasFailure()) GTEST_SKIP() << "tiny fixture missing";
    return;
  }
  const int b = f.batch, gcd = f.unet->config().global_cond_dim;
  const size_t item = size_t(f.horizon) * f.unet->config().input_dim;
  ASSERT_GE(b, 2);
  const int t = static_cast<int>(f.t.i64.back());
  const size_t k = f.t.i64.size() - 1;
  // Each item alone.
  for (int i = 0; i < b; ++i) {
    const ConditionalUnet1D::CondCache cond = f.unet->PrecomputeCond(&f.cond.f32[i * gcd], 1);
    std::vector<float> out(item);
    f.unet->Forward(&f.x.f32[i * item], 1, f.horizon, t, cond, out.data());
    const std::span<const float> expect(f.out.f32.data() + (k * b + i) * item, item);
    EXPECT_LT(testing::MaxRelativeError(out, expect), 1e-4) << "item " << i;
  }
  // Reversed order: item i of the reversed batch is reference item b-1-i.
  std::vector<float> xr, cr;
  for (int i = b - 1; i >= 0; --i) {
    xr.insert(xr.end(), &f.x.f32[i * item], &f.x.f32[(i + 1) * item]);
    cr.insert(cr.end(), &f.cond.f32[size_t(i) * gcd], &f.cond.f32[size_t(i + 1) * gcd]);
  }
  const ConditionalUnet1D::CondCache cond = f.unet->PrecomputeCond(cr.data(), b);
  EXPECT_EQ(cond.batch(), b);
  std::vector<float> out(b * item);
  f.unet->Forward(xr.data(), b, f.horizon, t, cond, out.data());
  for (int i = 0; i < b; ++i) {
    const std::span<const float> got(out.data() + i * item, item);
    const std::span<const float> expect(f.out.f32.data() + (k * b + (b - 1 - i)) * item, item);
    EXPECT_LT(testing::MaxRelativeError(got, expect), 1e-4) << "reversed item " << i;
  }
  // The cache must carry the observation: the same x with swapped conds gives other outputs.
  std::vector<float> same_x;
  for (int i = 0; i < b; ++i) same_x.insert(same_x.end(), f.x.f32.begin(), f.x.f32.begin() + item);
  std::vector<float> out2(b * item);
  f.unet->Forward(same_x.data(), b, f.horizon, t, cond, out2.data());
  EXPECT_GT(testing::MaxAbsError(std::span<const float>(out2.data(), item),
                                 std::span<const float>(out2.data() + item, item)),
            1e-3);
}

TEST(UnetParityTest, TinyConcurrentForward) {
  Fixture f;
  if (!LoadFixture("tiny", "model.bin", &f)) {
    if (!HasFailure()) GTEST_SKIP() << "tiny fixture missing";
    return;
  }
  const size_t n = f.x.f32.size();
  const ConditionalUnet1D::CondCache cond = f.unet->PrecomputeCond(f.cond.f32.data(), f.batch);
  constexpr int kThreads = 4;
  std::vector<std::vector<float>> outs(kThreads, std::vector<float>(n * f.t.i64.size()));
  std::vector<std::thread> threads;
  for (int i = 0; i < kThreads; ++i) {
    threads.emplace_back([&, i] {
      ConditionalUnet1D::Workspace ws;
      for (int rep = 0; rep < 3; ++rep) {
        for (size_t k = 0; k < f.t.i64.size(); ++k) {
          f.unet->Forward(f.x.f32.data(), f.batch, f.horizon, static_cast<int>(f.t.i64[k]), cond,
                          outs[i].data() + k * n, i % 2 == 0 ? &ws : nullptr);
        }
      }
    });
  }
  for (std::thread& th : threads) th.join();
  EXPECT_LT(testing::MaxRelativeError(outs[0], f.out.f32), 1e-4);
  for (int i = 1; i < kThreads; ++i) EXPECT_EQ(outs[i], outs[0]) << "thread " << i;
  EXPECT_EQ(f.unet->TimestepCacheSize(), f.t.i64.size());
}

TEST(UnetParityFull, Fp32) {
  Fixture f;
  if (!LoadFixture("full", "model.bin", &f)) {
    if (!HasFailure()) GTEST_SKIP() << "full fixture missing";
    return;
  }
  EXPECT_LT(ParityError(f, "full f32"), 1e-4);
}

TEST(UnetParityFull, Bf16) {
  Fixture f;
  if (!LoadFixture("full", "model_bf16.bin", &f)) {
    if (!HasFailure()) GTEST_SKIP() << "full fixture missing";
    return;
  }
  EXPECT_LT(ParityError(f, "full bf16"), 3e-2);
}

}  // namespace
}  // namespace diffclone
