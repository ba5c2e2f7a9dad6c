// DDPM / DDIM against the spec's check values (diffusers 0.21.4) and against the reference
// cases the Python fixture generator writes (tests/fixtures.md, ref/scheduler_cases.json).
#include "model/scheduler.h"

#include <cmath>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "tests/test_util.h"

namespace diffclone {
namespace {

using ::testing::ElementsAreArray;
using ::testing::HasSubstr;

Scheduler MakeScheduler(const SchedulerConfig& config) {
  absl::StatusOr<Scheduler> s = Scheduler::Create(config);
  EXPECT_TRUE(s.ok()) << s.status();
  return *std::move(s);
}

std::vector<int> Range(int from, int to_inclusive, int step) {
  std::vector<int> v;
  for (int t = from; step > 0 ? t <= to_inclusive : t >= to_inclusive; t += step) v.push_back(t);
  return v;
}

TEST(SchedulerTest, DiffCloneBetasAndAlphaBar) {
  const Scheduler s = MakeScheduler(SchedulerConfig{});
  ASSERT_EQ(s.betas().size(), 100u);
  ASSERT_EQ(s.alphas_cumprod().size(), 100u);
  EXPECT_NEAR(s.betas()[0], 6.3128e-4, 1e-8);
  EXPECT_FLOAT_EQ(s.betas()[99], 0.999f);
  EXPECT_NEAR(s.alphas_cumprod()[49], 0.49384, 5e-6);
  EXPECT_NEAR(s.alphas_cumprod()[98], 2.4286e-4, 5e-9);
  EXPECT_FLOAT_EQ(s.alphas()[10], 1.0f - s.betas()[10]);
  // Monotone decreasing alpha-bar, all positive.
  for (int i = 1; i < 100; ++i) {
    EXPECT_LT(s.alphas_cumprod()[i], s.alphas_cumprod()[i - 1]) << i;
    EXPECT_GT(s.alphas_cumprod()[i], 0.0f) << i;
  }
}

TEST(SchedulerTest, LinearBetas) {
  SchedulerConfig c;
  c.num_train_timesteps = 1000;
  c.beta_schedule = "linear";
  const Scheduler s = MakeScheduler(c);
  EXPECT_FLOAT_EQ(s.betas()[0], 1e-4f);
  EXPECT_FLOAT_EQ(s.betas()[999], 0.02f);
  EXPECT_NEAR(s.betas()[500], 1e-4 + 500 * (0.02 - 1e-4) / 999, 1e-8);
  c.beta_schedule = "scaled_linear";
  c.beta_start = 0.00085;
  c.beta_end = 0.012;
  const Scheduler s2 = MakeScheduler(c);
  EXPECT_NEAR(s2.betas()[0], 0.00085, 1e-9);
  EXPECT_NEAR(s2.betas()[999], 0.012, 1e-8);
  const double mid = std::sqrt(0.00085) + 400 * (std::sqrt(0.012) - std::sqrt(0.00085)) / 999;
  EXPECT_NEAR(s2.betas()[400], mid * mid, 1e-8);
}

TEST(SchedulerTest, Timesteps) {
  const Scheduler s = MakeScheduler(SchedulerConfig{});
  EXPECT_THAT(*s.Timesteps(50), ElementsAreArray(Range(98, 0, -2)));
  EXPECT_THAT(*s.Timesteps(10), ElementsAreArray(Range(90, 0, -10)));
  EXPECT_THAT(*s.Timesteps(16), ElementsAreArray(Range(90, 0, -6)));
  EXPECT_THAT(*s.Timesteps(100), ElementsAreArray(Range(99, 0, -1)));
  EXPECT_THAT(*s.Timesteps(1), ElementsAreArray({0}));
  EXPECT_EQ(s.PrevTimestep(98, 50), 96);
  EXPECT_EQ(s.PrevTimestep(0, 10), -10);

  SchedulerConfig trailing;
  trailing.timestep_spacing = "trailing";
  const Scheduler st = MakeScheduler(trailing);
  EXPECT_THAT(*st.Timesteps(10), ElementsAreArray(Range(99, 9, -10)));
  // 100/8 = 12.5: arange gives 100, 87.5, ..., 12.5; numpy rounds half to even.
  EXPECT_THAT(*st.Timesteps(8), ElementsAreArray({99, 87, 74, 61, 49, 37, 24, 11}));
  EXPECT_THAT(*st.Timesteps(3), ElementsAreArray({99, 66, 32}));

  SchedulerConfig linspace;
  linspace.timestep_spacing = "linspace";
  const Scheduler sl = MakeScheduler(linspace);
  // linspace(0, 99, 7) = 0, 16.5, 33, 49.5, 66, 82.5, 99 -> half to even.
  EXPECT_THAT(*sl.Timesteps(7), ElementsAreArray({99, 82, 66, 50, 33, 16, 0}));
  EXPECT_THAT(*sl.Timesteps(1), ElementsAreArray({0}));

  SchedulerConfig offset;
  offset.num_train_timesteps = 1000;
  offset.beta_schedule = "linear";
  offset.steps_offset = 1;
  const Scheduler so = MakeScheduler(offset);
  EXPECT_THAT(*so.Timesteps(20), ElementsAreArray(Range(951, 1, -50)));
}

TEST(SchedulerTest, DdpmCoefficientsCheckValues) {
  const Scheduler s = MakeScheduler(SchedulerConfig{});
  absl::StatusOr<Scheduler::DdpmCoefficients> c98 = s.Ddpm(98, 50);
  ASSERT_TRUE(c98.ok()) << c98.status();
  EXPECT_NEAR(c98->c_x0, 0.041550271, 2e-7);
  EXPECT_NEAR(c98->c_xt, 0.332793781, 2e-7);
  EXPECT_NEAR(c98->sigma, 0.94185503, 2e-7);
  absl::StatusOr<Scheduler::DdpmCoefficients> c2 = s.Ddpm(2, 50);
  ASSERT_TRUE(c2.ok()) << c2.status();
  EXPECT_NEAR(c2->c_x0, 0.81168, 1e-5);
  EXPECT_NEAR(c2->c_xt, 0.18832, 1e-5);
  EXPECT_NEAR(c2->sigma, 0.02264, 1e-5);
  // At t = 0 the previous alpha-bar is 1: the mean is the clipped x0.
  absl::StatusOr<Scheduler::DdpmCoefficients> c0 = s.Ddpm(0, 50);
  ASSERT_TRUE(c0.ok());
  EXPECT_FLOAT_EQ(c0->c_x0, 1.0f);
  EXPECT_FLOAT_EQ(c0->c_xt, 0.0f);
}

TEST(SchedulerTest, DdpmStepByHand) {
  const Scheduler s = MakeScheduler(SchedulerConfig{});
  const Scheduler::DdpmCoefficients c = *s.Ddpm(98, 50);
  const std::vector<float> x = {0.5f, -2.0f, 3.0f};
  const std::vector<float> eps = {0.1f, -0.3f, 2.0f};
  const std::vector<float> z = {1.0f, -0.5f, 0.25f};
  std::vector<float> prev(3);
  ASSERT_TRUE(
      s.Step(SchedulerKind::kDdpm, 98, 50, eps.data(), x.data(), z.data(), 0.0, 3, prev.data())
          .ok());
  const double abar = s.alphas_cumprod()[98];
  for (int i = 0; i < 3; ++i) {
    double x0 = (x[i] - std::sqrt(1 - abar) * eps[i]) / std::sqrt(abar);
    x0 = std::clamp(x0, -1.0, 1.0);
    const double expect = c.c_x0 * x0 + c.c_xt * x[i] + c.sigma * z[i];
    EXPECT_NEAR(prev[i], expect, 1e-5) << i;
  }
  // In place, and without noise at t = 0 (noise may then be null).
  std::vector<float> y = x;
  ASSERT_TRUE(
      s.Step(SchedulerKind::kDdpm, 0, 50, eps.data(), y.data(), nullptr, 0.0, 3, y.data()).ok());
  for (int i = 0; i < 3; ++i) {
    const double abar0 = s.alphas_cumprod()[0];
    const double x0 =
        std::clamp((x[i] - std::sqrt(1 - abar0) * eps[i]) / std::sqrt(abar0), -1.0, 1.0);
    EXPECT_NEAR(y[i], x0, 1e-6) << i;
  }
}

TEST(SchedulerTest, DdimStepByHand) {
  SchedulerConfig config;
  config.clip_sample = false;
  const Scheduler s = MakeScheduler(config);
  const std::vector<float> x = {0.5f, -2.0f, 3.0f};
  const std::vector<float> eps = {0.1f, -0.3f, 2.0f};
  const std::vector<float> z = {1.0f, -0.5f, 0.25f};
  std::vector<float> prev(3);
  // eta 0.5 at t = 50 with 10 steps: prev t = 40.
  ASSERT_TRUE(
      s.Step(SchedulerKind::kDdim, 50, 10, eps.data(), x.data(), z.data(), 0.5, 3, prev.data())
          .ok());
  const double a = s.alphas_cumprod()[50], ap = s.alphas_cumprod()[40];
  const double sigma = 0.5 * std::sqrt((1 - ap) / (1 - a) * (1 - a / ap));
  for (int i = 0; i < 3; ++i) {
    const double x0 = (x[i] - std::sqrt(1 - a) * eps[i]) / std::sqrt(a);
    const double expect =
        std::sqrt(ap) * x0 + std::sqrt(1 - ap - sigma * sigma) * eps[i] + sigma * z[i];
    EXPECT_NEAR(prev[i], expect, 2e-5) << i;
  }
  // The final DDIM step with set_alpha_to_one returns x0 itself.
  ASSERT_TRUE(
      s.Step(SchedulerKind::kDdim, 0, 10, eps.data(), x.data(), nullptr, 0.0, 3, prev.data()).ok());
  const double a0 = s.alphas_cumprod()[0];
  for (int i = 0; i < 3; ++i) {
    EXPECT_NEAR(prev[i], (x[i] - std::sqrt(1 - a0) * eps[i]) / std::sqrt(a0), 1e-5) << i;
  }
}

// StepTo is Step for a schedule of the caller's own (a deadline's shortened rest,
// DenoisingSample::Shorten): the same arithmetic to any earlier level, bit for bit Step's at
// PrevTimestep, and refused when it would not go down.
TEST(SchedulerTest, StepToGoesToAnyEarlierLevel) {
  SchedulerConfig config;
  config.clip_sample = false;
  const Scheduler s = MakeScheduler(config);
  const std::vector<float> x = {0.5f, -2.0f, 3.0f};
  const std::vector<float> eps = {0.1f, -0.3f, 2.0f};
  const std::vector<float> z = {1.0f, -0.5f, 0.25f};
  std::vector<float> step(3), step_to(3);
  for (SchedulerKind kind : {SchedulerKind::kDdpm, SchedulerKind::kDdim}) {
    ASSERT_TRUE(s.Step(kind, 50, 10, eps.data(), x.data(), z.data(), 0.5, 3, step.data()).ok());
    ASSERT_TRUE(s.StepTo(kind, 50, s.PrevTimestep(50, 10), eps.data(), x.data(), z.data(), 0.5, 3,
                         step_to.data())
                    .ok());
    EXPECT_EQ(step, step_to);
  }
  // DDIM from t = 70 straight to t = 35, as a shortened schedule takes it.
  ASSERT_TRUE(
      s.StepTo(SchedulerKind::kDdim, 70, 35, eps.data(), x.data(), nullptr, 0.0, 3, step_to.data())
          .ok());
  const double a = s.alphas_cumprod()[70], ap = s.alphas_cumprod()[35];
  for (int i = 0; i < 3; ++i) {
    const double x0 = (x[i] - std::sqrt(1 - a) * eps[i]) / std::sqrt(a);
    EXPECT_NEAR(step_to[i], std::sqrt(ap) * x0 + std::sqrt(1 - ap) * eps[i], 2e-5) << i;
  }
  // To the end of the chain (prev_t < 0): x0 itself, from any level.
  ASSERT_TRUE(
      s.StepTo(SchedulerKind::kDdim, 70, -1, eps.data(), x.data(), nullptr, 0.0, 3, step_to.data())
          .ok());
  for (int i = 0; i < 3; ++i) {
    EXPECT_NEAR(step_to[i], (x[i] - std::sqrt(1 - a) * eps[i]) / std::sqrt(a), 1e-5) << i;
  }
  // DDPM to a level of the caller's own: diffusers' posterior from t to prev_t.
  ASSERT_TRUE(
      s.StepTo(SchedulerKind::kDdpm, 70, 35, eps.data(), x.data(), z.data(), 0.0, 3, step_to.data())
          .ok());
  {
    const double beta_t = 1 - a / ap;  // current_beta_t
    const double c_x0 = std::sqrt(ap) * beta_t / (1 - a);
    const double c_xt = std::sqrt(a / ap) * (1 - ap) / (1 - a);
    const double sigma = std::sqrt((1 - ap) / (1 - a) * beta_t);
    for (int i = 0; i < 3; ++i) {
      const double x0 = (x[i] - std::sqrt(1 - a) * eps[i]) / std::sqrt(a);
      EXPECT_NEAR(step_to[i], c_x0 * x0 + c_xt * x[i] + sigma * z[i], 2e-5) << i;
    }
  }
  for (int prev : {70, 71}) {
    const absl::Status up = s.StepTo(SchedulerKind::kDdim, 70, prev, eps.data(), x.data(), nullptr,
                                     0.0, 3, step_to.data());
    EXPECT_EQ(up.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(up.message(), ::testing::HasSubstr("not below timestep 70"));
  }
  EXPECT_FALSE(
      s.StepTo(SchedulerKind::kDdim, 100, 50, eps.data(), x.data(), nullptr, 0.0, 3, step.data())
          .ok());
}

TEST(SchedulerTest, DdimClipDoesNotRecomputeEps) {
  const Scheduler s = MakeScheduler(SchedulerConfig{});  // clip_sample = true
  const float x = 3.0f, eps = -0.2f;
  float prev = 0;
  ASSERT_TRUE(s.Step(SchedulerKind::kDdim, 90, 10, &eps, &x, nullptr, 0.0, 1, &prev).ok());
  const double a = s.alphas_cumprod()[90], ap = s.alphas_cumprod()[80];
  const double x0 = (x - std::sqrt(1 - a) * eps) / std::sqrt(a);
  ASSERT_GT(x0, 1.0);  // The clamp is active.
  // diffusers 0.21.4: the direction term uses the model's eps, not one re-derived from clip(x0).
  EXPECT_NEAR(prev, std::sqrt(ap) * 1.0 + std::sqrt(1 - ap) * eps, 1e-5);
  const double eps_from_clipped = (x - std::sqrt(a) * 1.0) / std::sqrt(1 - a);
  EXPECT_GT(std::abs(prev - (std::sqrt(ap) + std::sqrt(1 - ap) * eps_from_clipped)), 1e-2);
}

TEST(SchedulerTest, ValidationErrorsNameTheField) {
  auto create_error = [](auto mutate) {
    SchedulerConfig c;
    mutate(c);
    absl::StatusOr<Scheduler> s = Scheduler::Create(c);
    EXPECT_FALSE(s.ok());
    return std::string(s.status().message());
  };
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.beta_schedule = "sigmoid"; }),
              HasSubstr("beta_schedule"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.timestep_spacing = "even"; }),
              HasSubstr("timestep_spacing"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.prediction_type = "v_pred"; }),
              HasSubstr("prediction_type"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.variance_type = "learned"; }),
              HasSubstr("variance_type"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.num_train_timesteps = 0; }),
              HasSubstr("num_train_timesteps"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.num_inference_steps = 101; }),
              HasSubstr("num_inference_steps"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.num_inference_steps = 0; }),
              HasSubstr("num_inference_steps"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) { c.steps_offset = -1; }),
              HasSubstr("steps_offset"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) {
                c.beta_schedule = "linear";
                c.beta_end = 1.5;
              }),
              HasSubstr("beta_end"));
  EXPECT_THAT(create_error([](SchedulerConfig& c) {
                c.num_inference_steps = 100;
                c.steps_offset = 1;  // leading: timesteps 1..100, and 100 is out of range.
              }),
              HasSubstr("outside"));

  const Scheduler s = MakeScheduler(SchedulerConfig{});
  EXPECT_THAT(std::string(s.Timesteps(101).status().message()), HasSubstr("num_train_timesteps"));
  EXPECT_THAT(std::string(s.Timesteps(0).status().message()), HasSubstr("num_inference_steps"));
  float v = 0, out = 0;
  EXPECT_THAT(std::string(s.Step(SchedulerKind::kDdpm, 100, 50, &v, &v, &v, 0, 1, &out).message()),
              HasSubstr("timestep 100"));
  EXPECT_THAT(std::string(s.Step(SchedulerKind::kDdpm, 98, 101, &v, &v, &v, 0, 1, &out).message()),
              HasSubstr("num_inference_steps"));
  EXPECT_THAT(
      std::string(s.Step(SchedulerKind::kDdpm, 98, 50, &v, &v, nullptr, 0, 1, &out).message()),
      HasSubstr("needs noise"));
  EXPECT_THAT(
      std::string(s.Step(SchedulerKind::kDdim, 90, 10, &v, &v, nullptr, 0.5, 1, &out).message()),
      HasSubstr("needs noise"));
  EXPECT_THAT(
      std::string(s.Step(SchedulerKind::kDdim, 90, 10, &v, &v, &v, -1.0, 1, &out).message()),
      HasSubstr("eta"));
}

// --- Reference cases --------------------------------------------------------------------------

std::vector<float> Floats(const nlohmann::json& j) { return j.get<std::vector<float>>(); }

TEST(SchedulerTest, ReferenceCases) {
  const std::string path = testing::FixtureDir("tiny") + "/ref/scheduler_cases.json";
  if (!std::filesystem::exists(path)) GTEST_SKIP() << "fixture missing: " << path;
  std::ifstream in(path);
  const nlohmann::json cases = nlohmann::json::parse(in);
  ASSERT_TRUE(cases.is_array());
  ASSERT_GE(cases.size(), 10u);
  double worst_abar = 0, worst_prev = 0;
  for (size_t i = 0; i < cases.size(); ++i) {
    const nlohmann::json& c = cases[i];
    const nlohmann::json& cfg = c.at("config");
    SchedulerConfig sc;
    sc.num_train_timesteps = cfg.at("num_train_timesteps");
    sc.beta_schedule = cfg.at("beta_schedule");
    sc.beta_start = cfg.at("beta_start");
    sc.beta_end = cfg.at("beta_end");
    sc.clip_sample = cfg.at("clip_sample");
    sc.clip_sample_range = cfg.at("clip_sample_range");
    sc.prediction_type = cfg.at("prediction_type");
    sc.variance_type = cfg.at("variance_type");
    sc.timestep_spacing = cfg.at("timestep_spacing");
    sc.steps_offset = cfg.at("steps_offset");
    sc.set_alpha_to_one = cfg.at("set_alpha_to_one");
    sc.num_inference_steps = c.at("num_inference_steps");
    const std::string kind = c.at("kind");
    SCOPED_TRACE(::testing::Message() << "case " << i << ": " << kind << " " << cfg.dump());
    absl::StatusOr<Scheduler> s = Scheduler::Create(sc);
    ASSERT_TRUE(s.ok()) << s.status();

    const std::vector<float> abar = Floats(c.at("alphas_cumprod"));
    ASSERT_EQ(abar.size(), s->alphas_cumprod().size());
    // Relative per element: the tail of a schedule is tiny but matters to the steps.
    double abar_elem = 0;
    for (size_t k = 0; k < abar.size(); ++k) {
      abar_elem = std::max(abar_elem, std::abs(double(s->alphas_cumprod()[k]) - abar[k]) /
                                          std::abs(double(abar[k])));
    }
    EXPECT_LT(abar_elem, 1e-6) << "alphas_cumprod, relative per element";
    worst_abar = std::max(worst_abar, abar_elem);

    const int n = sc.num_inference_steps;
    absl::StatusOr<std::vector<int>> ts = s->Timesteps(n);
    ASSERT_TRUE(ts.ok()) << ts.status();
    EXPECT_EQ(*ts, c.at("timesteps").get<std::vector<int>>());

    const std::vector<float> x = Floats(c.at("x")), eps = Floats(c.at("eps")),
                             noise = Floats(c.at("noise")), expect = Floats(c.at("prev"));
    std::vector<float> prev(x.size());
    const absl::Status st =
        s->Step(kind == "ddim" ? SchedulerKind::kDdim : SchedulerKind::kDdpm, c.at("t"), n,
                eps.data(), x.data(), noise.data(), c.at("eta").get<double>(),
                static_cast<int64_t>(x.size()), prev.data());
    ASSERT_TRUE(st.ok()) << st;
    const double err = testing::MaxRelativeError(prev, expect);
    EXPECT_LT(err, 2e-6) << "prev sample";
    worst_prev = std::max(worst_prev, err);
  }
  std::cout << "scheduler reference cases: " << cases.size()
            << ", max per-element relative alphas_cumprod error " << worst_abar
            << ", max relative step error " << worst_prev << "\n";
}

}  // namespace
}  // namespace diffclone
