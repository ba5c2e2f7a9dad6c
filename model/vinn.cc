#include "model/vinn.h"

#include <algorithm>
#include <cfloat>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "common/status_macros.h"

namespace diffclone {
absl::StatusOr<std::unique_ptr<Vinn>> Vinn::Load(const WeightsFile& weights,
                                                 const ModelConfig& config) {
  std::unique_ptr<Vinn> v(new Vinn());
  v->num_keys_ = config.policy.num_keys;
  v->k_ = config.policy.k;
  v->dim_ = config.layout.embedding_dim;
  v->chunk_ = config.layout.horizon * config.layout.action_dim;
  DC_ASSIGN_OR_RETURN(TensorRef keys, weights.Get("vinn.keys", {v->num_keys_, v->dim_}));
  DC_ASSIGN_OR_RETURN(TensorRef values, weights.Get("vinn.values", {v->num_keys_, v->chunk_}));
  // Both finite: WeightsFile::Open checks every tensor.
  v->keys_ = keys.data;
  v->values_ = values.data;
  v->key_matrix_ = WeightMatrix{
      .data = v->keys_, .dtype = DType::kF32, .rows = v->num_keys_, .cols = v->dim_, .ld = v->dim_};
  v->key_norms_.resize(v->num_keys_);
  for (int i = 0; i < v->num_keys_; ++i) {
    double n = 0;
    for (int d = 0; d < v->dim_; ++d) {
      const double x = v->keys_[int64_t{i} * v->dim_ + d];
      n += x * x;
    }
    v->key_norms_[i] = static_cast<float>(n);
    v->max_key_norm_ = std::max(v->max_key_norm_, v->key_norms_[i]);
  }
  return v;
}

void Vinn::ApproxDistances(const float* embeddings, int64_t stride, int batch, float* dist,
                           const ParallelFor* parallel) const {
  // e . e_i for every key and query: one [N, E] x [E, batch] product over the stored keys.
  std::vector<float> queries(int64_t{dim_} * batch);
  std::vector<float> query_norms(batch);
  for (int b = 0; b < batch; ++b) {
    double n = 0;
    for (int d = 0; d < dim_; ++d) {
      const float x = embeddings[b * stride + d];
      queries[int64_t{d} * batch + b] = x;
      n += double{x} * x;
    }
    query_norms[b] = static_cast<float>(n);
  }
  std::vector<float> dots(int64_t{num_keys_} * batch, 0.0f);
  GemmAccumulate(key_matrix_, queries.data(), batch, dots.data(), parallel);
  // Query-major, so each query's selection reads one contiguous row.
  for (int64_t i = 0; i < num_keys_; ++i) {
    for (int b = 0; b < batch; ++b) {
      dist[b * int64_t{num_keys_} + i] =
          key_norms_[i] + query_norms[b] - 2.0f * dots[i * batch + b];
    }
  }
}

std::vector<Vinn::Neighbour> Vinn::Select(const float* embedding, const float* dist) const {
  // The k-th smallest approximate distance: a max-heap of the k smallest so far, which most
  // keys pass with one comparison...
  std::vector<float> heap(dist, dist + k_);
  std::make_heap(heap.begin(), heap.end());
  for (int i = k_; i < num_keys_; ++i) {
    if (dist[i] < heap.front()) {
      std::pop_heap(heap.begin(), heap.end());
      heap.back() = dist[i];
      std::push_heap(heap.begin(), heap.end());
    }
  }
  const float kth = heap.front();
  // ...bounds the true k-th distance: each approximate one is within `tol` of the exact one
  // (the norms and the GEMM's E-term dot product, each rounded in fp32), so every true
  // k-nearest key has an approximate distance within 2 tol of the approximate k-th.
  double query_norm = 0;
  for (int d = 0; d < dim_; ++d) query_norm += double{embedding[d]} * embedding[d];
  const double tol = 4.0 * (dim_ + 4) * FLT_EPSILON * (query_norm + max_key_norm_) + 1e-30;
  const double bound = double{kth} + 2 * tol;
  std::vector<Neighbour> candidates;
  for (int i = 0; i < num_keys_; ++i) {
    if (dist[i] > bound) continue;
    const float* key = keys_ + int64_t{i} * dim_;
    double d2 = 0;
    for (int d = 0; d < dim_; ++d) {
      const double diff = double{embedding[d]} - key[d];
      d2 += diff * diff;
    }
    candidates.push_back({i, d2, 0.0});
  }
  // Nearest first; ties to the lower index, so the choice never depends on the search order.
  std::partial_sort(candidates.begin(), candidates.begin() + k_, candidates.end(),
                    [](const Neighbour& a, const Neighbour& b) {
                      return a.distance2 < b.distance2 ||
                             (a.distance2 == b.distance2 && a.index < b.index);
                    });
  candidates.resize(k_);
  // w_i = exp(-d_i^2) normalized, computed as exp(-(d_i^2 - d_min^2)): the same ratios, and
  // the nearest weight is exp(0) = 1, so the sum never underflows.
  const double nearest = candidates.front().distance2;
  double total = 0;
  for (Neighbour& n : candidates) {
    n.weight = std::exp(-(n.distance2 - nearest));
    total += n.weight;
  }
  for (Neighbour& n : candidates) n.weight /= total;
  return candidates;
}

void Vinn::Predict(const float* embeddings, int64_t stride, int batch, float* actions,
                   const ParallelFor* parallel) const {
  std::vector<float> dist(int64_t{num_keys_} * batch);
  ApproxDistances(embeddings, stride, batch, dist.data(), parallel);
  auto one = [&](int b) {
    const std::vector<Neighbour> neighbours =
        Select(embeddings + b * stride, dist.data() + int64_t{b} * num_keys_);
    std::vector<double> sum(chunk_, 0.0);
    for (const Neighbour& n : neighbours) {
      const float* v = values_ + int64_t{n.index} * chunk_;
      for (int j = 0; j < chunk_; ++j) sum[j] += n.weight * v[j];
    }
    for (int j = 0; j < chunk_; ++j) actions[int64_t{b} * chunk_ + j] = static_cast<float>(sum[j]);
  };
  if (parallel != nullptr) {
    (*parallel)(batch, one);
  } else {
    for (int b = 0; b < batch; ++b) one(b);
  }
}

std::vector<Vinn::Neighbour> Vinn::Neighbours(const float* embedding,
                                              const ParallelFor* parallel) const {
  std::vector<float> dist(num_keys_);
  ApproxDistances(embedding, dim_, 1, dist.data(), parallel);
  return Select(embedding, dist.data());
}

}  // namespace diffclone
