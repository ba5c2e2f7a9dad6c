#include "model/normalizer.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

absl::StatusOr<std::vector<float>> Read(const WeightsFile& w, const std::string& name, int n) {
  // Finite: WeightsFile::Open checks every tensor.
  DC_ASSIGN_OR_RETURN(TensorRef t, w.Get(name, {n}));
  return std::vector<float>(t.data, t.data + n);
}

}  // namespace

absl::StatusOr<Normalizer> Normalizer::Load(const WeightsFile& w, const ModelConfig& config) {
  const LayoutConfig& l = config.layout;
  Normalizer n;
  n.obs_total_ = l.n_obs_steps * l.obs_dim();
  n.action_total_ = l.horizon * l.action_dim;
  n.action_dim_ = l.action_dim;
  if (LayoutConfig::RelativeToJoints(l.actions)) {
    n.latest_obs_ = (l.n_obs_steps - 1) * l.obs_dim();
  }
  n.increments_ = l.actions == LayoutConfig::Actions::kIncrements;
  const bool dct = LayoutConfig::Dct(l.actions);
  if (dct && config.normalizer.type != "mean_std") {
    return absl::InvalidArgumentError(
        absl::StrCat(w.path(), ": layout.actions '", LayoutConfig::Name(l.actions),
                     "' normalizes each coefficient on its own, which needs "
                     "normalizer.type 'mean_std' (statistics per chunk value), not '",
                     config.normalizer.type, "'"));
  }
  if (config.normalizer.type == "mean_std") {
    // DiffClone: obs_n = (obs - mean) / std; a = mean + std * x over the flat chunk.
    DC_ASSIGN_OR_RETURN(std::vector<float> mean, Read(w, "normalizer.inp_mean", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> std, Read(w, "normalizer.inp_std", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> out_mean,
                        Read(w, "normalizer.out_mean", n.action_total_));
    DC_ASSIGN_OR_RETURN(std::vector<float> out_std, Read(w, "normalizer.out_std", n.action_total_));
    n.obs_scale_.resize(l.obs_dim());
    n.obs_offset_.resize(l.obs_dim());
    for (int i = 0; i < l.obs_dim(); ++i) {
      if (std[i] == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat(w.path(), ": tensor 'normalizer.inp_std'[", i, "] is 0"));
      }
      // Kept as a division so fp32 results equal PyTorch's (x - m) / s bit for bit.
      n.obs_scale_[i] = std[i];
      n.obs_offset_[i] = mean[i];
    }
    n.action_scale_ = std::move(out_std);
    n.action_offset_ = std::move(out_mean);
    n.mean_std_ = true;
  } else {
    // LinearNormalizer: y = x * scale + offset per feature; actions invert it.
    DC_ASSIGN_OR_RETURN(std::vector<float> scale, Read(w, "normalizer.obs.scale", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> offset, Read(w, "normalizer.obs.offset", l.obs_dim()));
    DC_ASSIGN_OR_RETURN(std::vector<float> ascale,
                        Read(w, "normalizer.action.scale", l.action_dim));
    DC_ASSIGN_OR_RETURN(std::vector<float> aoffset,
                        Read(w, "normalizer.action.offset", l.action_dim));
    for (int i = 0; i < l.action_dim; ++i) {
      if (ascale[i] == 0) {
        return absl::InvalidArgumentError(
            absl::StrCat(w.path(), ": tensor 'normalizer.action.scale'[", i, "] is 0"));
      }
    }
    n.obs_scale_ = std::move(scale);
    n.obs_offset_ = std::move(offset);
    n.action_scale_ = std::move(ascale);
    n.action_offset_ = std::move(aoffset);
    n.mean_std_ = false;
  }
  if (dct) n.InitDct(l.horizon);
  return n;
}

void Normalizer::InitDct(int horizon) {
  dct_.resize(size_t(horizon) * horizon);
  for (int k = 0; k < horizon; ++k) {
    const double norm = std::sqrt((k == 0 ? 1.0 : 2.0) / horizon);
    for (int r = 0; r < horizon; ++r) {
      dct_[size_t(k) * horizon + r] =
          static_cast<float>(norm * std::cos(M_PI * k * (2 * r + 1) / (2.0 * horizon)));
    }
  }
  dct_offset_.assign(action_total_, 0.0f);
  FromCoefficients(action_offset_.data(), dct_offset_.data());
}

void Normalizer::FromCoefficients(const float* c, float* rows) const {
  const int horizon = action_total_ / action_dim_;
  for (int r = 0; r < horizon; ++r) {
    for (int j = 0; j < action_dim_; ++j) {
      double sum = 0;
      for (int k = 0; k < horizon; ++k) {
        sum += double(dct_[size_t(k) * horizon + r]) * c[k * action_dim_ + j];
      }
      rows[r * action_dim_ + j] = static_cast<float>(sum);
    }
  }
}

void Normalizer::RowsFromModel(const float* x, float* rows) const {
  std::vector<float> c(action_total_);
  for (int i = 0; i < action_total_; ++i) c[i] = action_scale_[i] * x[i];
  FromCoefficients(c.data(), rows);
}

namespace {

// The Cholesky factor of the symmetric positive definite p x p matrix g (row-major; its lower
// triangle is read and overwritten), with `ridge` added to the diagonal: a ridge far below any
// spread keeps it defined when a direction the rows need has none.
void CholeskyFactor(double* g, int p, double ridge) {
  for (int i = 0; i < p; ++i) {
    for (int m = 0; m <= i; ++m) {
      double sum = g[i * p + m] + (i == m ? ridge : 0.0);
      for (int q = 0; q < m; ++q) sum -= g[i * p + q] * g[m * p + q];
      g[i * p + m] = i == m ? std::sqrt(std::max(sum, ridge)) : sum / g[m * p + m];
    }
  }
}

// Solves L L^T y = r in place (l from CholeskyFactor, with stride `stride`).
void CholeskySolve(const double* l, int p, int stride, double* r) {
  for (int i = 0; i < p; ++i) {
    for (int q = 0; q < i; ++q) r[i] -= l[i * stride + q] * r[q];
    r[i] /= l[i * stride + i];
  }
  for (int i = p - 1; i >= 0; --i) {
    for (int q = i + 1; q < p; ++q) r[i] -= l[q * stride + i] * r[q];
    r[i] /= l[i * stride + i];
  }
}

}  // namespace

void Normalizer::MatchRows(const float* rows, const float* weights, int n, float* x) const {
  const int horizon = action_total_ / action_dim_;
  const int p = n / action_dim_;
  std::vector<float> now(action_total_);
  RowsFromModel(x, now.data());
  // Per action dimension: A[i][k] = D[k][i] * scale_k maps the model's values to row i < p,
  // C = A A^T is the rows' covariance, and the change is A^T (C + S)^-1 (rows - now), S the
  // soft rows' observation variances. In double: the spreads span 1e-3 to several rad.
  std::vector<double> a(size_t(p) * horizon), c(size_t(p) * p), g(size_t(p) * p), y(p), z(p),
      given_hard(p);
  for (int j = 0; j < action_dim_; ++j) {
    int hard = 0;  // The leading rows of weight 1.
    while (hard < p && weights[hard * action_dim_ + j] >= 1.0f) ++hard;
    for (int i = 0; i < p; ++i) {
      for (int k = 0; k < horizon; ++k) {
        a[size_t(i) * horizon + k] =
            double(dct_[size_t(k) * horizon + i]) * action_scale_[k * action_dim_ + j];
      }
    }
    double trace = 0;
    for (int i = 0; i < p; ++i) {
      for (int m = 0; m <= i; ++m) {
        double sum = 0;
        for (int k = 0; k < horizon; ++k) {
          sum += a[size_t(i) * horizon + k] * a[size_t(m) * horizon + k];
        }
        c[size_t(i) * p + m] = c[size_t(m) * p + i] = sum;
      }
      trace += c[size_t(i) * p + i];
    }
    const double ridge = 1e-12 * (trace / std::max(p, 1) + 1e-30);
    // A soft row of weight w is an observation whose variance is (1 - w) / w times the row's
    // own given the hard rows (most of a row's spread is the chunk's offset, which the hard
    // rows fix): so it pulls the chunk's shape, w of the way for one row alone.
    for (int i = hard; i < p; ++i) given_hard[i] = c[size_t(i) * p + i];
    if (hard > 0 && hard < p) {
      g = c;
      CholeskyFactor(g.data(), hard, ridge);  // C_hh, stride p.
      for (int i = hard; i < p; ++i) {
        for (int q = 0; q < hard; ++q) z[q] = c[size_t(q) * p + i];
        CholeskySolve(g.data(), hard, p, z.data());
        for (int q = 0; q < hard; ++q) given_hard[i] -= c[size_t(i) * p + q] * z[q];
        given_hard[i] = std::max(given_hard[i], 0.0);
      }
    }
    g = c;
    for (int i = hard; i < p; ++i) {
      const double w = std::clamp(double(weights[i * action_dim_ + j]), 1e-9, 1.0);
      g[size_t(i) * p + i] += (1 - w) / w * given_hard[i];
    }
    CholeskyFactor(g.data(), p, ridge);
    for (int i = 0; i < p; ++i) y[i] = double(rows[i * action_dim_ + j]) - now[i * action_dim_ + j];
    CholeskySolve(g.data(), p, p, y.data());
    for (int k = 0; k < horizon; ++k) {
      double change = 0;
      for (int i = 0; i < p; ++i) change += a[size_t(i) * horizon + k] * y[i];
      x[k * action_dim_ + j] += static_cast<float>(change);
    }
  }
}

void Normalizer::MeetRows(const float* rows, int n, float* x) const {
  if (n <= 0) return;
  const int horizon = action_total_ / action_dim_;
  const int p = n / action_dim_;
  std::vector<float> now(action_total_);
  RowsFromModel(x, now.data());
  std::vector<double> change(action_total_, 0.0);
  for (int j = 0; j < action_dim_; ++j) {
    auto diff = [&](int r) { return double(rows[r * action_dim_ + j]) - now[r * action_dim_ + j]; };
    // Past the prefix, the t-th row after it gets (d + v t) f(t): d the last prefix row's
    // difference, v the difference of the prefix's last slope from the chunk's there, f(t) =
    // 0.5 (1 + cos(pi t / F)) until F; the chunk then leaves the prefix at its position and
    // with its velocity.
    const double d = diff(p - 1), v = p >= 2 ? d - diff(p - 2) : 0.0;
    for (int r = 0; r < horizon; ++r) {
      const int t = r - p + 1;
      change[r * action_dim_ + j] =
          r < p                ? diff(r)
          : t >= kMeetFadeRows ? 0.0
                               : (d + v * t) * 0.5 * (1 + std::cos(M_PI * t / kMeetFadeRows));
    }
  }
  // Rows -> the model's values: D change, divided by each coefficient's scale.
  for (int k = 0; k < horizon; ++k) {
    for (int j = 0; j < action_dim_; ++j) {
      const int i = k * action_dim_ + j;
      if (action_scale_[i] == 0) continue;  // (A coefficient the data never moved.)
      double sum = 0;
      for (int r = 0; r < horizon; ++r) {
        sum += double(dct_[size_t(k) * horizon + r]) * change[r * action_dim_ + j];
      }
      x[i] += static_cast<float>(sum / action_scale_[i]);
    }
  }
}

void Normalizer::NormalizeObservation(const float* obs, int batch, float* out) const {
  const int period = static_cast<int>(obs_scale_.size());
  for (int i = 0; i < batch * obs_total_; ++i) {
    const int f = i % period;
    out[i] = mean_std_ ? (obs[i] - obs_offset_[f]) / obs_scale_[f]
                       : obs[i] * obs_scale_[f] + obs_offset_[f];
  }
}

std::vector<float> Normalizer::ActionOrigins(const float* obs, int batch) const {
  if (latest_obs_ < 0) return {};
  std::vector<float> origins(int64_t{batch} * action_dim_);
  for (int b = 0; b < batch; ++b) {
    std::copy_n(obs + int64_t{b} * obs_total_ + latest_obs_, action_dim_,
                origins.begin() + int64_t{b} * action_dim_);
  }
  return origins;
}

void Normalizer::UnnormalizeActions(const float* x, int batch, std::span<const float> origins,
                                    float* out) const {
  if (dct()) {
    for (int b = 0; b < batch; ++b) {
      const int64_t at = int64_t{b} * action_total_;
      RowsFromModel(x + at, out + at);
      for (int i = 0; i < action_total_; ++i) {
        out[at + i] += dct_offset_[i];
        if (!origins.empty()) out[at + i] += origins[int64_t{b} * action_dim_ + i % action_dim_];
      }
    }
    return;
  }
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < batch * action_total_; ++i) {
    const int f = i % period;
    out[i] = mean_std_ ? action_offset_[f] + action_scale_[f] * x[i]
                       : (x[i] - action_offset_[f]) / action_scale_[f];
    if (!origins.empty()) {
      out[i] += origins[int64_t{i / action_total_} * action_dim_ + i % action_dim_];
    }
    // Row r > 0 of a chunk adds to row r - 1, already a target.
    if (increments_ && i % action_total_ >= action_dim_) out[i] += out[i - action_dim_];
  }
}

void Normalizer::NormalizeActions(const float* actions, int n, std::span<const float> origin,
                                  float* out) const {
  if (dct()) {
    for (int i = 0; i < n; ++i) {
      out[i] = actions[i] - dct_offset_[i] - (origin.empty() ? 0.0f : origin[i % action_dim_]);
    }
    return;
  }
  const int period = static_cast<int>(action_scale_.size());
  for (int i = 0; i < n; ++i) {
    const int f = i % period;
    float a = origin.empty() ? actions[i] : actions[i] - origin[i % action_dim_];
    if (increments_ && i >= action_dim_) a = actions[i] - actions[i - action_dim_];
    if (!mean_std_) {
      out[i] = a * action_scale_[f] + action_offset_[f];
    } else {
      // A std of 0 (a dimension the data never moved): every sample gives the mean there.
      out[i] = action_scale_[f] == 0 ? 0.0f : (a - action_offset_[f]) / action_scale_[f];
    }
  }
}

}  // namespace diffclone
