// VINN (docs/baselines.md): kernel-weighted k nearest neighbours in embedding space over the
// training set. For a query embedding e, with the k stored keys e_i nearest in Euclidean
// distance and their action chunks a_i,
//   chunk = sum_i w_i a_i / sum_i w_i,   w_i = exp(-(||e - e_i||^2 - min_j ||e - e_j||^2)),
// which is exp(-||e - e_i||^2) normalized (subtracting the smallest squared distance keeps the
// exponentials finite and leaves the normalized weights unchanged). Deterministic; ties in
// distance go to the lower key index.
//
// The search: one GEMM gives e . e_i for all keys ([N, E] x [E, batch]), and with the key norms
// precomputed at load, d_i^2 = ||e||^2 + ||e_i||^2 - 2 e . e_i. That form loses digits to
// cancellation, so it only selects candidates: every key within a bound of that rounding of the
// k-th smallest approximate distance has its distance recomputed exactly (double, from the
// differences), and the k nearest are chosen on those.
#ifndef DIFFCLONE_MODEL_VINN_H_
#define DIFFCLONE_MODEL_VINN_H_

#include <cstdint>
#include <memory>
#include <vector>

#include "absl/status/statusor.h"
#include "model/gemm.h"
#include "model/model_config.h"
#include "model/parallel.h"
#include "model/weights_file.h"

namespace diffclone {

class Vinn {
 public:
  // Reads vinn.keys [num_keys, embedding_dim] and vinn.values [num_keys, horizon * action_dim]
  // (both f32, finite).
  static absl::StatusOr<std::unique_ptr<Vinn>> Load(const WeightsFile& weights,
                                                    const ModelConfig& config);

  struct Neighbour {
    int index = 0;         // Row of vinn.keys.
    double distance2 = 0;  // ||e - e_i||^2, exact.
    double weight = 0;     // Normalized: the k weights sum to 1.
  };

  // Embeddings [batch, embedding_dim], row i at embeddings + i * stride -> chunks
  // [batch, chunk_size()] in the robot's units. `parallel` splits the distance GEMM.
  void Predict(const float* embeddings, int64_t stride, int batch, float* actions,
               const ParallelFor* parallel = nullptr) const;

  // The k neighbours of one embedding, nearest first (what Predict averages).
  std::vector<Neighbour> Neighbours(const float* embedding,
                                    const ParallelFor* parallel = nullptr) const;

  int num_keys() const { return num_keys_; }
  int k() const { return k_; }
  int embedding_dim() const { return dim_; }
  int chunk_size() const { return chunk_; }

 private:
  Vinn() = default;
  // Approximate squared distances dist[b * num_keys + i] of every key i to every embedding b.
  void ApproxDistances(const float* embeddings, int64_t stride, int batch, float* dist,
                       const ParallelFor* parallel) const;
  // The k nearest of one query, from its row of approximate distances.
  std::vector<Neighbour> Select(const float* embedding, const float* dist) const;

  int num_keys_ = 0, k_ = 0, dim_ = 0, chunk_ = 0;
  const float* keys_ = nullptr;    // [num_keys, dim], in the mapped file.
  const float* values_ = nullptr;  // [num_keys, chunk].
  WeightMatrix key_matrix_;
  std::vector<float> key_norms_;  // ||e_i||^2.
  float max_key_norm_ = 0;
};

}  // namespace diffclone

#endif  // DIFFCLONE_MODEL_VINN_H_
