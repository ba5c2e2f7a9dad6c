#include "model/unet.h"

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <string>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
namespace {

// Precondition failures of the hot path: programming errors, not request errors (requests are
// validated with CheckShape before they get here).
[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "ConditionalUnet1D: %s\n", what.c_str());
  std::abort();
}

absl::Status ValidateConfig(const UnetConfig& c) {
  auto bad = [](auto... parts) { return absl::InvalidArgumentError(absl::StrCat(parts...)); };
  if (c.input_dim < 1) return bad("unet.input_dim must be >= 1, got ", c.input_dim);
  if (c.global_cond_dim < 0) {
    return bad("unet.global_cond_dim must be >= 0, got ", c.global_cond_dim);
  }
  if (c.diffusion_step_embed_dim < 4 || c.diffusion_step_embed_dim % 2 != 0) {
    return bad("unet.diffusion_step_embed_dim must be even and >= 4, got ",
               c.diffusion_step_embed_dim);
  }
  if (c.down_dims.empty()) return bad("unet.down_dims must not be empty");
  if (c.down_dims.size() > 16) return bad("unet.down_dims has too many levels");
  if (c.kernel_size < 1 || c.kernel_size % 2 == 0) {
    return bad("unet.kernel_size must be odd and >= 1, got ", c.kernel_size);
  }
  if (c.n_groups < 1) return bad("unet.n_groups must be >= 1, got ", c.n_groups);
  for (int d : c.down_dims) {
    if (d < 1 || d % c.n_groups != 0) {
      return bad("unet.down_dims entry ", d,
                 " must be >= 1 and divisible by unet.n_groups = ", c.n_groups);
    }
  }
  return absl::OkStatus();
}

}  // namespace

ConditionalUnet1D::ConditionalUnet1D(const UnetConfig& config)
    : config_(config), pos_emb_(config.diffusion_step_embed_dim) {}

absl::Status ConditionalUnet1D::LoadBlock(const WeightsFile& weights, const std::string& prefix,
                                          int cin, int cout, ResBlock* rb) {
  const int k = config_.kernel_size;
  const int g = config_.n_groups;
  rb->cin = cin;
  rb->cout = cout;
  DC_ASSIGN_OR_RETURN(rb->conv0, Conv1d::Load(weights, prefix + "blocks.0.block.0", cin, cout, k));
  DC_ASSIGN_OR_RETURN(rb->norm0, GroupNorm::Load(weights, prefix + "blocks.0.block.1", g, cout));
  DC_ASSIGN_OR_RETURN(rb->conv1, Conv1d::Load(weights, prefix + "blocks.1.block.0", cout, cout, k));
  DC_ASSIGN_OR_RETURN(rb->norm1, GroupNorm::Load(weights, prefix + "blocks.1.block.1", g, cout));

  rb->channels = config_.cond_predict_scale ? 2 * cout : cout;
  const int cond_dim = config_.diffusion_step_embed_dim + config_.global_cond_dim;
  DC_ASSIGN_OR_RETURN(rb->cond_weight, LoadWeightMatrix(weights, prefix + "cond_encoder.1.weight",
                                                        {rb->channels, cond_dim}));
  DC_ASSIGN_OR_RETURN(TensorRef b, weights.Get(prefix + "cond_encoder.1.bias", {rb->channels}));
  rb->cond_bias = std::move(b);

  rb->has_residual = cin != cout;
  if (rb->has_residual) {
    DC_ASSIGN_OR_RETURN(rb->residual,
                        Conv1d::Load(weights, prefix + "residual_conv", cin, cout, 1));
  }
  rb->offset = embed_size_;
  embed_size_ += rb->channels;
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<ConditionalUnet1D>> ConditionalUnet1D::Load(
    const WeightsFile& weights, const UnetConfig& config) {
  DC_RETURN_IF_ERROR(ValidateConfig(config));
  std::unique_ptr<ConditionalUnet1D> m(new ConditionalUnet1D(config));
  const std::string p = "unet.";
  const int dsed = config.diffusion_step_embed_dim;

  DC_ASSIGN_OR_RETURN(m->step_fc1_,
                      Linear::Load(weights, p + "diffusion_step_encoder.1", dsed, 4 * dsed));
  DC_ASSIGN_OR_RETURN(m->step_fc2_,
                      Linear::Load(weights, p + "diffusion_step_encoder.3", 4 * dsed, dsed));

  // all_dims = [input_dim] + down_dims; in_out = consecutive pairs.
  std::vector<int> dims = {config.input_dim};
  dims.insert(dims.end(), config.down_dims.begin(), config.down_dims.end());
  const int levels = static_cast<int>(config.down_dims.size());

  m->down_.resize(levels);
  for (int l = 0; l < levels; ++l) {
    const std::string dp = absl::StrCat(p, "down_modules.", l, ".");
    Level& level = m->down_[l];
    DC_RETURN_IF_ERROR(m->LoadBlock(weights, dp + "0.", dims[l], dims[l + 1], &level.block0));
    DC_RETURN_IF_ERROR(m->LoadBlock(weights, dp + "1.", dims[l + 1], dims[l + 1], &level.block1));
    level.has_down = l < levels - 1;
    if (level.has_down) {
      DC_ASSIGN_OR_RETURN(level.down,
                          Conv1d::Load(weights, dp + "2.conv", dims[l + 1], dims[l + 1], 3, 2, 1));
    }
  }

  const int mid = dims.back();
  for (int i = 0; i < 2; ++i) {
    DC_RETURN_IF_ERROR(
        m->LoadBlock(weights, absl::StrCat(p, "mid_modules.", i, "."), mid, mid, &m->mid_[i]));
  }

  // Up module j mirrors level l = levels-1-j: RB(2*d_l -> d_{l-1}), RB(d_{l-1}), Upsample.
  m->up_.resize(levels - 1);
  for (int j = 0; j < levels - 1; ++j) {
    const int l = levels - 1 - j;
    const int dim_out = dims[l + 1], dim_in = dims[l];
    const std::string up = absl::StrCat(p, "up_modules.", j, ".");
    UpLevel& u = m->up_[j];
    DC_RETURN_IF_ERROR(m->LoadBlock(weights, up + "0.", 2 * dim_out, dim_in, &u.block0));
    DC_RETURN_IF_ERROR(m->LoadBlock(weights, up + "1.", dim_in, dim_in, &u.block1));
    DC_ASSIGN_OR_RETURN(u.up,
                        ConvTranspose1d::Load(weights, up + "2.conv", dim_in, dim_in, 4, 2, 1));
  }

  const int start = config.down_dims[0];
  DC_ASSIGN_OR_RETURN(m->final_conv_, Conv1d::Load(weights, p + "final_conv.0.block.0", start,
                                                   start, config.kernel_size));
  DC_ASSIGN_OR_RETURN(m->final_norm_,
                      GroupNorm::Load(weights, p + "final_conv.0.block.1", config.n_groups, start));
  DC_ASSIGN_OR_RETURN(m->final_out_,
                      Conv1d::Load(weights, p + "final_conv.1", start, config.input_dim, 1));

  DC_RETURN_IF_ERROR(weights.CheckAllUsed(p));
  return m;
}

std::vector<const ConditionalUnet1D::ResBlock*> ConditionalUnet1D::Blocks() const {
  std::vector<const ResBlock*> blocks;
  for (const Level& l : down_) {
    blocks.push_back(&l.block0);
    blocks.push_back(&l.block1);
  }
  blocks.push_back(&mid_[0]);
  blocks.push_back(&mid_[1]);
  for (const UpLevel& u : up_) {
    blocks.push_back(&u.block0);
    blocks.push_back(&u.block1);
  }
  return blocks;
}

absl::Status ConditionalUnet1D::CheckShape(int batch, int horizon) const {
  if (batch < 1) return absl::InvalidArgumentError(absl::StrCat("batch must be >= 1, got ", batch));
  if (horizon < 1 || horizon % horizon_multiple() != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("horizon ", horizon, " must be a positive multiple of ", horizon_multiple(),
                     " for ", num_levels(), " U-Net levels"));
  }
  return absl::OkStatus();
}

// ---------------------------------------------------------------------------------------------
// Conditioning terms

ConditionalUnet1D::CondCache ConditionalUnet1D::PrecomputeCond(const float* global_cond, int batch,
                                                               const ParallelFor* parallel) const {
  if (batch < 1) Die(absl::StrCat("PrecomputeCond: batch must be >= 1, got ", batch));
  const int gcd = config_.global_cond_dim;
  const int dsed = config_.diffusion_step_embed_dim;
  if (gcd > 0 && global_cond == nullptr) Die("PrecomputeCond: global_cond is null");
  CondCache cache;
  cache.batch_ = batch;
  cache.embed_size_ = embed_size_;
  cache.data_.resize(size_t(batch) * embed_size_);
  // Mish(obs)^T [gcd, batch]: the GEMMs' right-hand side, so each block's W_o (its last gcd
  // columns, read in place in the stored dtype) is streamed once for the whole batch.
  std::vector<float> act_t(int64_t(gcd) * batch);
  for (int b = 0; b < batch; ++b) {
    for (int i = 0; i < gcd; ++i) act_t[int64_t(i) * batch + b] = global_cond[int64_t(b) * gcd + i];
  }
  MishInPlace(act_t.data(), int64_t(act_t.size()));
  std::vector<float> terms;  // [channels, batch]
  for (const ResBlock* rb : Blocks()) {
    terms.assign(size_t(rb->channels) * batch, 0.0f);
    if (gcd > 0) {
      GemmAccumulate(rb->cond_weight.Cols(dsed, gcd), act_t.data(), batch, terms.data(), parallel);
    }
    for (int b = 0; b < batch; ++b) {
      float* dst = cache.data_.data() + int64_t(b) * embed_size_ + rb->offset;
      for (int c = 0; c < rb->channels; ++c) dst[c] = rb->cond_bias.data[c] + terms[c * batch + b];
    }
  }
  return cache;
}

std::vector<float> ConditionalUnet1D::ComputeTimeTerms(int timestep) const {
  const int dsed = config_.diffusion_step_embed_dim;
  std::vector<float> pe(dsed), hidden(4 * dsed), temb(dsed);
  pos_emb_.Forward(static_cast<float>(timestep), pe.data());
  step_fc1_.Forward(pe.data(), 1, hidden.data());
  MishInPlace(hidden.data(), int64_t(hidden.size()));
  step_fc2_.Forward(hidden.data(), 1, temb.data());
  MishInPlace(temb.data(), dsed);  // The cond encoder's Mish on the temb part of the cond.
  std::vector<float> terms(embed_size_, 0.0f);
  for (const ResBlock* rb : Blocks()) {
    GemmAccumulate(rb->cond_weight.Cols(0, dsed), temb.data(), 1, terms.data() + rb->offset);
  }
  return terms;
}

std::shared_ptr<const std::vector<float>> ConditionalUnet1D::TimeTerms(int timestep) const {
  {
    std::lock_guard<std::mutex> lock(cache_mu_);
    auto it = time_cache_.find(timestep);
    if (it != time_cache_.end()) return it->second;
  }
  // Computed outside the lock; a racing thread may compute the same entry, which is harmless.
  auto terms = std::make_shared<const std::vector<float>>(ComputeTimeTerms(timestep));
  std::lock_guard<std::mutex> lock(cache_mu_);
  if (time_cache_.size() >= kMaxCachedTimesteps) return terms;
  return time_cache_.emplace(timestep, std::move(terms)).first->second;
}

void ConditionalUnet1D::WarmTimestepCache(int n) const {
  for (int t = 0; t < n; ++t) TimeTerms(t);
}

size_t ConditionalUnet1D::TimestepCacheSize() const {
  std::lock_guard<std::mutex> lock(cache_mu_);
  return time_cache_.size();
}

// ---------------------------------------------------------------------------------------------
// Forward

void ConditionalUnet1D::RunBlock(const ResBlock& rb, const float* x, int batch, int t,
                                 const float* const* time_rows, const float* const* cond_rows,
                                 float* a, float* scratch, float* out,
                                 const ParallelFor* parallel) const {
  const int64_t n = int64_t(batch) * t;
  const int cout = rb.cout;
  rb.conv0.Forward(x, batch, t, scratch, a, /*accumulate=*/false, parallel);
  rb.norm0.Forward(a, batch, t, /*mish=*/true, parallel);
  // FiLM: embed = time term + cond term; scale = embed[:cout], bias = embed[cout:].
  const int64_t min_channels = kMinValuesPerThread / std::max<int64_t>(n, 1);
  ParallelRanges(parallel, cout, min_channels, [&](int64_t c0, int64_t c1) {
    for (int b = 0; b < batch; ++b) {
      const float* te = time_rows[b] + rb.offset;
      const float* ce = cond_rows[b] + rb.offset;
      for (int64_t c = c0; c < c1; ++c) {
        Eigen::Map<Eigen::ArrayXf> seg(a + c * n + int64_t(b) * t, t);
        if (config_.cond_predict_scale) {
          seg = seg * (te[c] + ce[c]) + (te[cout + c] + ce[cout + c]);
        } else {
          seg += te[c] + ce[c];
        }
      }
    }
  });
  rb.conv1.Forward(a, batch, t, scratch, out, /*accumulate=*/false, parallel);
  rb.norm1.Forward(out, batch, t, /*mish=*/true, parallel);
  if (rb.has_residual) {
    rb.residual.Forward(x, batch, t, scratch, out, /*accumulate=*/true, parallel);
  } else {
    ParallelRanges(parallel, cout, min_channels, [&](int64_t c0, int64_t c1) {
      Eigen::Map<Eigen::ArrayXf>(out + c0 * n, (c1 - c0) * n) +=
          Eigen::Map<const Eigen::ArrayXf>(x + c0 * n, (c1 - c0) * n);
    });
  }
}

void ConditionalUnet1D::Forward(const float* sample, int batch, int horizon, int timestep,
                                const CondCache& cond, float* out, Workspace* ws,
                                const ParallelFor* parallel) const {
  if (cond.batch_ != batch) {
    Die(absl::StrCat("CondCache made for batch ", cond.batch_, " used with batch ", batch));
  }
  const std::vector<int> timesteps(std::max(batch, 0), timestep);
  std::vector<const float*> cond_rows(timesteps.size());
  for (int b = 0; b < batch; ++b) cond_rows[b] = cond.row(b);
  ForwardRows(sample, batch, horizon, timesteps, cond_rows, out, ws, parallel);
}

void ConditionalUnet1D::ForwardRows(const float* sample, int batch, int horizon,
                                    std::span<const int> timesteps,
                                    std::span<const float* const> cond_rows, float* out,
                                    Workspace* ws, const ParallelFor* parallel) const {
  if (absl::Status s = CheckShape(batch, horizon); !s.ok()) Die(std::string(s.message()));
  if (timesteps.size() != size_t(batch) || cond_rows.size() != size_t(batch)) {
    Die(absl::StrCat("ForwardRows: batch ", batch, " with ", timesteps.size(), " timesteps and ",
                     cond_rows.size(), " cond rows"));
  }
  static thread_local Workspace local_ws;
  if (ws == nullptr) ws = &local_ws;

  const int levels = num_levels();
  const std::vector<int>& d = config_.down_dims;
  const int in_dim = config_.input_dim;
  auto bt = [&](int l) { return int64_t(batch) * (horizon >> l); };

  // Buffer sizes: activations, skip/concat buffers, conv scratch.
  int64_t act = int64_t(std::max(in_dim, d[0])) * bt(0);
  int64_t scratch_size = 0;
  auto need = [&](int64_t s) { scratch_size = std::max(scratch_size, s); };
  auto need_block = [&](const ResBlock& rb, int l) {
    act = std::max(act, int64_t(rb.cout) * bt(l));
    need(rb.conv0.ScratchSize(batch, horizon >> l));
    need(rb.conv1.ScratchSize(batch, horizon >> l));
  };
  for (int l = 0; l < levels; ++l) {
    need_block(down_[l].block0, l);
    need_block(down_[l].block1, l);
    if (down_[l].has_down) need(down_[l].down.ScratchSize(batch, horizon >> l));
  }
  need_block(mid_[0], levels - 1);
  need_block(mid_[1], levels - 1);
  for (int j = 0; j < levels - 1; ++j) {
    const int l = levels - 1 - j;
    need_block(up_[j].block0, l);
    need_block(up_[j].block1, l);
    need(up_[j].up.ScratchSize(batch, horizon >> l));
  }
  need(final_conv_.ScratchSize(batch, horizon));
  std::vector<int64_t> skip_size(levels, 0), skip_off(levels, 0);
  int64_t total = in_dim * bt(0) + 4 * act + scratch_size;
  for (int l = 1; l < levels; ++l) {
    skip_size[l] = 2 * int64_t(d[l]) * bt(l);
    skip_off[l] = total;
    total += skip_size[l];
  }
  if (ws->buffer_.size() < size_t(total)) ws->buffer_.resize(total);
  float* base = ws->buffer_.data();
  float* x_io = base;  // [in_dim, B*T]: the input, later the output.
  float* p = x_io + in_dim * bt(0);
  float* q = p + act;
  float* r = q + act;
  float* a = r + act;
  float* scratch = a + act;
  auto skip = [&](int l) { return base + skip_off[l]; };

  // Each row's time terms: a gather from the per-timestep cache (the entries are held for the
  // pass; rows at the same timestep share one).
  std::vector<std::shared_ptr<const std::vector<float>>> held;
  std::vector<const float*> time_rows(batch);
  for (int b = 0; b < batch; ++b) {
    if (b > 0 && timesteps[b] == timesteps[b - 1]) {
      time_rows[b] = time_rows[b - 1];
      continue;
    }
    held.push_back(TimeTerms(timesteps[b]));
    time_rows[b] = held.back()->data();
  }
  const float* const* te = time_rows.data();
  const float* const* ce = cond_rows.data();

  MatrixMapRM(x_io, in_dim, bt(0)) = ConstMatrixMapRM(sample, bt(0), in_dim).transpose();

  // Down path. h_0 is kept in r (it is never used again: Diffusion Policy's up path pops only
  // h_{L-1}..h_1); h_l for l >= 1 goes to the bottom half of its concat buffer skip(l).
  const float* cur = x_io;
  for (int l = 0; l < levels; ++l) {
    const int t = horizon >> l;
    const Level& level = down_[l];
    RunBlock(level.block0, cur, batch, t, te, ce, a, scratch, p, parallel);
    float* h = l == 0 ? r : skip(l) + int64_t(d[l]) * bt(l);
    RunBlock(level.block1, p, batch, t, te, ce, a, scratch, h, parallel);
    if (level.has_down) {
      level.down.Forward(h, batch, t, scratch, q, /*accumulate=*/false, parallel);
      cur = q;
    } else {
      cur = h;
    }
  }

  // Mid: the result goes to the top half of the deepest concat buffer (x before h in the cat).
  const int t_mid = horizon >> (levels - 1);
  float* mid_out = levels > 1 ? skip(levels - 1) : q;
  RunBlock(mid_[0], cur, batch, t_mid, te, ce, a, scratch, p, parallel);
  RunBlock(mid_[1], p, batch, t_mid, te, ce, a, scratch, mid_out, parallel);

  // Up path: cat(x, h_l) is already contiguous in skip(l).
  for (int j = 0; j < levels - 1; ++j) {
    const int l = levels - 1 - j;
    const int t = horizon >> l;
    const UpLevel& u = up_[j];
    RunBlock(u.block0, skip(l), batch, t, te, ce, a, scratch, p, parallel);
    RunBlock(u.block1, p, batch, t, te, ce, a, scratch, q, parallel);
    u.up.Forward(q, batch, t, scratch, l - 1 >= 1 ? skip(l - 1) : r, parallel);
  }

  const float* final_in = levels > 1 ? r : mid_out;
  final_conv_.Forward(final_in, batch, horizon, scratch, p, /*accumulate=*/false, parallel);
  final_norm_.Forward(p, batch, horizon, /*mish=*/true, parallel);
  final_out_.Forward(p, batch, horizon, scratch, x_io, /*accumulate=*/false, parallel);
  MatrixMapRM(out, bt(0), in_dim) = ConstMatrixMapRM(x_io, in_dim, bt(0)).transpose();
}

void ConditionalUnet1D::Forward(const float* sample, int batch, int horizon, int timestep,
                                const float* global_cond, float* out) const {
  const CondCache cond = PrecomputeCond(global_cond, batch);
  Forward(sample, batch, horizon, timestep, cond, out);
}

}  // namespace diffclone
