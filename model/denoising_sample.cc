#include "model/denoising_sample.h"

#include <algorithm>
#include <cmath>
#include <utility>

#include "absl/strings/str_cat.h"

namespace diffclone {

PrefixState::PrefixState(std::vector<float> target, int soft_values, int action_dim, uint64_t seed,
                         const Normalizer* dct)
    : target_(std::move(target)),
      weight_(target_.size(), 1.0f),
      rng_(seed ^ 0xD1B54A32D192ED03ull),  // Not the sample's own stream (SampleInputs).
      eps_(target_.size()),
      dct_(dct) {
  if (dct_ != nullptr) {
    chunk_eps_.resize(dct_->chunk_size());
    noised_.resize(target_.size());
  }
  // Real-time chunking's soft mask: c = (s - j) / (s + 1) for soft row j of s, weight
  // c (e^c - 1) / (e - 1): near 1 next to the hard rows, near 0 at the far end.
  const int soft_rows = soft_values / action_dim;
  const size_t hard = target_.size() - soft_values;
  hard_values_ = static_cast<int>(hard);
  for (int j = 0; j < soft_rows; ++j) {
    const double c = double(soft_rows - j) / (soft_rows + 1);
    const float w = static_cast<float>(c * std::expm1(c) / std::expm1(1.0));
    std::fill_n(weight_.begin() + hard + size_t(j) * action_dim, action_dim, w);
  }
  if (dct_ != nullptr) {
    // The hard rows only guide (a little more strongly than the soft row next to them, 0.74 of
    // 8), so the sample's offset can follow the observation; after the last step the chunk
    // meets them (MeetRows).
    guide_weight_ = weight_;
    std::fill_n(guide_weight_.begin(), hard, kDctHardGuide);
  }
}

void PrefixState::Impose(float alpha_bar, float* x) {
  const float a = std::sqrt(alpha_bar), b = std::sqrt(1.0f - alpha_bar);
  if (b > 0) {
    if (dct_ != nullptr) {  // White noise on the coefficients is colored on the rows.
      rng_.Fill(chunk_eps_.data(), static_cast<int64_t>(chunk_eps_.size()));
      dct_->RowsFromModel(chunk_eps_.data(), chunk_eps_.data());
      std::copy_n(chunk_eps_.begin(), eps_.size(), eps_.begin());
    } else {
      rng_.Fill(eps_.data(), static_cast<int64_t>(eps_.size()));
    }
  }
  if (dct_ != nullptr) {
    for (size_t i = 0; i < target_.size(); ++i) {
      noised_[i] = b > 0 ? a * target_[i] + b * eps_[i] : target_[i];
    }
    dct_->MatchRows(noised_.data(), guide_weight_.data(), static_cast<int>(target_.size()), x);
    if (b == 0) dct_->MeetRows(target_.data(), hard_values_, x);
    return;
  }
  for (size_t i = 0; i < target_.size(); ++i) {
    const float noised = b > 0 ? a * target_[i] + b * eps_[i] : target_[i];
    x[i] = weight_[i] == 1.0f ? noised : weight_[i] * noised + (1.0f - weight_[i]) * x[i];
  }
}

DenoiseOptions ShortenedOptions(const DenoiseOptions& asked, int steps) {
  if (steps >= asked.num_inference_steps) return asked;
  return DenoiseOptions{.kind = SchedulerKind::kDdim,
                        .num_inference_steps = steps,
                        .eta = asked.kind == SchedulerKind::kDdim ? asked.eta : 0.0};
}

int DenoisingSample::prev_timestep(const Scheduler& scheduler) const {
  if (done()) return -1;
  if (!shortened_) return scheduler.PrevTimestep(timesteps_[step_], options_.num_inference_steps);
  return step_ + 1 < static_cast<int>(timesteps_.size()) ? timesteps_[step_ + 1] : -1;
}

absl::Status DenoisingSample::Shorten(int steps_left) {
  const int left = this->steps_left();
  if (steps_left < 1 || steps_left > left) {
    return absl::InvalidArgumentError(
        absl::StrCat("a sample with ", left, " steps left cannot finish in ", steps_left));
  }
  if (steps_left == left) return absl::OkStatus();
  // Distinct timesteps: the rest spans at least left - 1 >= steps_left - 1 of them.
  const int first = timesteps_[step_], last = timesteps_.back();
  timesteps_.resize(step_ + steps_left);
  for (int j = 0; j < steps_left; ++j) {
    timesteps_[step_ + j] =
        steps_left == 1
            ? first
            : last + static_cast<int>(std::lround(double(first - last) * (steps_left - 1 - j) /
                                                  (steps_left - 1)));
  }
  options_ = ShortenedOptions(options_, step_ + steps_left);
  shortened_ = true;
  return absl::OkStatus();
}

}  // namespace diffclone
